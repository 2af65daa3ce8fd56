"""The normaliser's statistics and maps against NumPy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import normalization
from dockjax.normalization import Normalizer


def _data(n=500, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 5)) * [1.0, 10.0, 0.1, 3.0, 0.0] + [0.0, -4.0, 2.0, 100.0, 7.0]
    act = rng.uniform(-2.0, 3.0, size=(n, 2))
    return obs.astype(np.float32), act.astype(np.float32)


def test_statistics_and_maps_match_numpy():
    obs, act = _data()
    n = normalization.from_data(obs, act, eps=1e-3)
    assert (n.obs_dim, n.act_dim) == (5, 2)
    np.testing.assert_allclose(n.obs_mean, obs.astype(np.float64).mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(n.obs_std, obs.astype(np.float64).std(0), rtol=1e-5, atol=1e-7)
    on = np.asarray(n.normalize_obs(obs))
    np.testing.assert_allclose(on, (obs - obs.mean(0)) / (obs.std(0) + 1e-3), rtol=1e-4, atol=1e-4)
    # Each dimension comes out centred with spread std / (std + eps): ~1, and 0 where constant.
    np.testing.assert_allclose(on.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(on.std(0), obs.std(0) / (obs.std(0) + 1e-3), rtol=1e-4, atol=1e-6)
    assert on[:, 4].max() == 0.0 and np.isfinite(on).all()
    an = n.normalize_action(act)
    np.testing.assert_allclose(n.denormalize_action(an), act, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(an).std(0), 1.0, atol=1e-3)


def test_identity_leaves_data_untouched():
    n = normalization.identity(4, 3)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(7, 4)) * 1e3, jnp.float32)
    a = jnp.asarray(np.random.default_rng(3).normal(size=(7, 3)), jnp.float32)
    np.testing.assert_array_equal(n.normalize_obs(x), x)
    np.testing.assert_array_equal(n.normalize_action(a), a)
    np.testing.assert_array_equal(n.denormalize_action(a), a)


@pytest.mark.parametrize("obs,act", [
    (np.zeros((0, 3)), np.zeros((0, 2))),  # no samples
    (np.zeros((4, 3)), np.zeros((5, 2))),  # counts differ
    (np.zeros(4), np.zeros((4, 2))),  # not (N, dim)
])
def test_bad_shapes_are_refused(obs, act):
    with pytest.raises(ValueError, match="expected observations"):
        normalization.from_data(obs, act)


def test_eps_is_static_under_jit():
    """eps is no traced leaf: jit specialises on it, and a different eps is a different program."""
    obs, act = _data(n=50)
    a = normalization.from_data(obs, act, eps=1e-3)
    b = normalization.from_data(obs, act, eps=0.5)
    assert len(jax.tree.leaves(a)) == 4
    assert jax.tree.structure(a) != jax.tree.structure(b)
    f = jax.jit(lambda n, x: n.normalize_obs(x))
    np.testing.assert_allclose(f(b, obs), a.replace(eps=0.5).normalize_obs(obs), rtol=1e-6)
    np.testing.assert_allclose(f(a, obs), a.normalize_obs(obs), rtol=1e-6)
    assert isinstance(b, Normalizer)
