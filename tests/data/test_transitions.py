"""dockjax.data.transitions: the flat table's checks, normalisation and sampling."""


import jax
import numpy as np
import pytest

from dockjax import normalization
from dockjax.data import transitions
from tests.data.synthetic import ACT, OBS


def _table(n=40, seed=5):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    return transitions.make(f(n, OBS), f(n, ACT), f(n), f(n, OBS), np.zeros(n),
                            critic_observations=f(n, OBS), next_critic_observations=f(n, OBS))


def test_transitions_make_checks_and_casts():
    tr = _table()
    assert tr.size == 40 and tr.obs_dim == OBS and tr.act_dim == ACT
    assert tr.truncated.dtype == np.float32 and not np.asarray(tr.truncated).any()
    np.testing.assert_array_equal(np.asarray(transitions.critic_inputs(tr)[0]),
                                  np.asarray(tr.critic_observations))
    plain = tr.replace(critic_observations=None, next_critic_observations=None)
    assert transitions.critic_inputs(plain)[1] is plain.next_observations
    with pytest.raises(AssertionError):  # one field a row short
        transitions.make(tr.observations, tr.actions, tr.rewards[:-1], tr.next_observations,
                         tr.terminated)
    with pytest.raises(ValueError, match="give both or neither"):
        transitions.check(tr.replace(next_critic_observations=None))


def test_normalize_maps_inputs_and_leaves_rewards():
    tr = _table()
    actor_nz = normalization.from_data(np.asarray(tr.observations), np.asarray(tr.actions))
    critic_nz = normalization.from_data(np.asarray(tr.critic_observations), np.asarray(tr.actions))
    out = transitions.normalize(tr, actor_nz, critic_nz)
    np.testing.assert_allclose(np.asarray(out.observations).mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.critic_observations).mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.actions).std(0), 1.0, atol=1e-2)
    np.testing.assert_array_equal(np.asarray(out.rewards), np.asarray(tr.rewards))
    # Without their own statistics the critics' rows take the actor's.
    same = transitions.normalize(tr, actor_nz)
    np.testing.assert_array_equal(np.asarray(same.critic_observations),
                                  np.asarray(actor_nz.normalize_obs(tr.critic_observations)))


def test_sample_draws_whole_rows():
    tr = _table()
    batch = transitions.sample(tr, jax.random.PRNGKey(3), 64)
    assert batch.size == 64
    rows = np.asarray(tr.observations)
    idx = [int(np.flatnonzero((rows == o).all(1))[0]) for o in np.asarray(batch.observations)]
    for field in ("actions", "rewards", "next_observations", "critic_observations"):
        np.testing.assert_array_equal(np.asarray(getattr(batch, field)),
                                      np.asarray(getattr(tr, field))[idx], err_msg=field)
    again = transitions.sample(tr, jax.random.PRNGKey(3), 64)
    np.testing.assert_array_equal(np.asarray(again.actions), np.asarray(batch.actions))

