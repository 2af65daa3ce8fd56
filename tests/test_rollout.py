"""The rollout loops on the point-mass env: every transition once, ends frozen or reset."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax.rollout import episode_lengths, rollout, rollout_autoreset
from tests.agents.toy_env import PointMassEnv
from tests.numerics import assert_same_computation

MAX_STEPS, STEPS = 40, 45
ENV = PointMassEnv(max_steps=MAX_STEPS)
# Per env: toward the origin (success), still (time-out), away (leaves the box), and one
# whose episode has already ended before the rollout starts.
GAINS = np.array([1.0, 1.0, 0.0, 0.0, -1.0, -1.0, 1.0], np.float32)
ENDED = 6


def policy(params, carry, s, key):
    """Velocity toward (gain > 0) or away from the origin; counts its own calls in the carry."""
    del params, key
    action = -carry["gain"] * s.info["clean_obs"][:2] / ENV.dt
    return action, {"gain": carry["gain"], "count": carry["count"] + 1}


def _start():
    keys = jax.random.split(jax.random.PRNGKey(0), len(GAINS))
    state = jax.vmap(ENV.reset)(keys)
    # Away from the origin, so that nothing succeeds or fails on its first step.
    pos = state.pipeline_state.pos
    pos = 0.3 * pos / jnp.linalg.norm(pos, axis=1, keepdims=True) + pos * 0.5
    state = state.replace(pipeline_state=state.pipeline_state.replace(pos=pos),
                          done=state.done.at[ENDED].set(1.0))
    state = state.replace(info={**state.info, "clean_obs": jnp.concatenate(
        [pos, state.pipeline_state.vel], 1)})
    carry = {"gain": jnp.asarray(GAINS), "count": jnp.zeros(len(GAINS), jnp.int32)}
    return state, carry


@pytest.fixture(scope="module")
def frozen():
    state, carry = _start()
    run = jax.jit(functools.partial(rollout, ENV, policy), static_argnums=(4, 5))
    end, end_carry, traj = run(None, carry, state, jax.random.PRNGKey(1), STEPS, True)
    end2, end_carry2, none = run(None, carry, state, jax.random.PRNGKey(1), STEPS, False)
    return {"start": state, "end": end, "carry": end_carry, "traj": jax.tree.map(np.asarray, traj),
            "end2": end2, "carry2": end_carry2, "none": none}


def test_each_episode_is_one_valid_prefix_that_ends_once(frozen):
    tr = frozen["traj"]
    assert tr.obs.shape == (STEPS, len(GAINS), 4) and tr.action.shape == (STEPS, len(GAINS), 2)
    valid = tr.valid
    assert (valid[1:] <= valid[:-1]).all()  # once invalid, invalid for good
    ends = (tr.terminated + tr.truncated) * valid
    live = [i for i in range(len(GAINS)) if i != ENDED]
    np.testing.assert_array_equal(ends.sum(0)[live], 1.0)
    lengths = np.asarray(episode_lengths(frozen["traj"]))
    last = lengths - 1
    np.testing.assert_array_equal(ends[last[live], live], 1.0)
    assert lengths[ENDED] == 0 and not valid[:, ENDED].any()
    # Within an episode each step starts where the last one ended.
    both = valid[1:]
    np.testing.assert_array_equal(tr.obs[1:][both], tr.next_obs[:-1][both])
    np.testing.assert_array_equal(tr.clean_obs[1:][both], tr.next_clean_obs[:-1][both])


def test_outcomes_are_marked_by_cause(frozen):
    tr, lengths = frozen["traj"], np.asarray(episode_lengths(frozen["traj"]))
    at_end = {k: getattr(tr, k)[lengths - 1, np.arange(len(GAINS))]
              for k in ("terminated", "truncated", "success", "failure")}
    for i, gain in enumerate(GAINS[:ENDED]):
        if gain > 0:  # reached the origin: a success terminates
            assert at_end["success"][i] == 1 and at_end["terminated"][i] == 1
        elif gain == 0:  # a time-out is a truncation, not a termination
            assert lengths[i] == MAX_STEPS
            assert at_end["truncated"][i] == 1 and at_end["terminated"][i] == 0
        else:  # left the box
            assert at_end["failure"][i] == 1 and at_end["terminated"][i] == 1
            assert at_end["truncated"][i] == 0 and lengths[i] < MAX_STEPS


def test_ended_episodes_are_frozen(frozen):
    tr, end, carry = frozen["traj"], frozen["end"], frozen["carry"]
    lengths = np.asarray(episode_lengths(frozen["traj"]))
    live = np.arange(len(GAINS)) != ENDED
    idx = np.arange(len(GAINS))[live]
    # The final state is the terminal one, and the carry stopped counting there.
    np.testing.assert_array_equal(np.asarray(end.info["clean_obs"])[live],
                                  tr.next_clean_obs[lengths[live] - 1, idx])
    np.testing.assert_array_equal(np.asarray(carry["count"]), lengths)
    np.testing.assert_array_equal(np.asarray(end.pipeline_state.pos)[ENDED],
                                  np.asarray(frozen["start"].pipeline_state.pos)[ENDED])
    # Not recording changes nothing but the trajectory.
    assert frozen["none"] is None
    for a, b in zip(jax.tree.leaves((end, carry)), jax.tree.leaves((frozen["end2"], frozen["carry2"])),
                    strict=True):
        assert_same_computation(a, b)


def _reset_carry(params, s):
    del params, s
    return {"gain": jnp.ones(()), "count": jnp.zeros((), jnp.int32)}


def test_autoreset_keeps_terminal_observations_and_chains():
    state, carry = _start()
    state = state.replace(done=jnp.zeros_like(state.done))
    carry = {"gain": jnp.ones(len(GAINS)), "count": carry["count"]}
    run = jax.jit(functools.partial(rollout_autoreset, ENV, policy), static_argnums=(4, 5))
    key = jax.random.PRNGKey(2)
    s_end, c_end, k_end, traj = run(None, carry, state, key, 2 * STEPS, _reset_carry)
    tr = jax.tree.map(np.asarray, traj)
    assert tr.valid.all()
    ended = (tr.terminated + tr.truncated) > 0
    assert ended.sum() >= len(GAINS)  # every env went through at least one reset
    # After an end the next step starts from a fresh reset; otherwise where the last ended.
    same = (tr.clean_obs[1:] == tr.next_clean_obs[:-1]).all(-1)
    np.testing.assert_array_equal(same, ~ended[:-1])
    # The carry restarted at each reset: it counts the steps since the last end.
    last_end = np.array([np.nonzero(ended[:, i])[0].max() for i in range(len(GAINS))])
    np.testing.assert_array_equal(np.asarray(c_end["count"]), 2 * STEPS - 1 - last_end)
    # Two rounds chained through the returned state, carry and key are the one long round.
    s1, c1, k1, t1 = run(None, carry, state, key, STEPS, _reset_carry)
    s2, c2, k2, t2 = run(None, c1, s1, k1, STEPS, _reset_carry)
    np.testing.assert_array_equal(np.concatenate([t1.clean_obs, t2.clean_obs]), tr.clean_obs)
    np.testing.assert_array_equal(k2, k_end)
    for a, b in zip(jax.tree.leaves((s2, c2)), jax.tree.leaves((s_end, c_end)), strict=True):
        np.testing.assert_array_equal(a, b)
