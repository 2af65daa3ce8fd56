"""The pre-dock task, the curriculum's first stage: hover at the pre-dock pose is a success,
any touch of A is a collision, and the docking terms of the reward stay off."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax.sim import DockingEnv
from dockjax.sim.env import FAIL_COLLISION

from .conftest import CONTRACT_ENV
from .scenarios import closed_loop

STEPS = 250


@pytest.fixture(scope="module")
def predock_run():
    env = DockingEnv({"task": "predock", "success_hold_steps": 60, "max_steps": 400})
    c = env.config
    a = jnp.asarray(c.a_target)
    docked = a - jnp.array([0.0, c.docked_offset, 0.0])
    predock = docked - jnp.array([0.0, c.predock_standoff, 0.0])
    off = predock + jnp.array([0.0, -0.1, 0.0])  # 10 cm behind the pre-dock pose
    starts = jnp.stack([predock, off, off])
    # Hold the pose; hold a pose 10 cm short of it; fly through it into the barrel.
    ends = jnp.stack([predock, off, docked + jnp.array([0.0, 0.05, 0.0])])
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states = jax.vmap(env.reset_to)(keys, starts)
    trace = closed_loop(env, STEPS)(states, jnp.tile(a, (3, 1)), ends, jnp.full(3, 0.5), jnp.zeros((3, 3)))
    return env, {k: np.asarray(v) for k, v in trace.items()}


def _first(mask):
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def test_holding_the_predock_pose_succeeds(predock_run):
    env, tr = predock_run
    t = _first(tr["done"][0] > 0)
    assert t is not None and tr["success"][0, t] == 1.0 and tr["failure"][0, t] == 0
    assert t + 1 >= env.config.success_hold_steps  # the hold timer had to fill first
    assert np.all(tr["hold"][0, : t + 1] == np.arange(1, t + 2))


def test_short_of_the_pose_is_no_success(predock_run):
    _, tr = predock_run
    assert not tr["success"][1].any() and not tr["done"][1].any()
    # r_pos measures B's distance to the pre-dock pose (plus A's to its target, ~0 here).
    np.testing.assert_allclose(tr["r_pos"][1, -50:], -0.1, atol=0.02)


def test_touching_a_fails_as_collision(predock_run):
    _, tr = predock_run
    t = _first(tr["done"][2] > 0)
    assert t is not None and tr["success"][2, t] == 0.0
    assert tr["failure"][2, t] == FAIL_COLLISION
    assert np.abs(tr["wrench"][2, t]).max() > 0  # it ended on a touch, not on a tilt


def test_docking_terms_are_off(predock_run):
    _, tr = predock_run
    assert np.all(tr["r_guide"] == 0.0) and np.all(tr["r_force"] == 0.0)


def test_bad_task_is_rejected():
    with pytest.raises(ValueError, match="config.task"):
        DockingEnv({"task": "land"})
    with pytest.raises(ValueError, match="predock_tolerance"):
        DockingEnv({"predock_tolerance": 0.0})


def test_variant_is_one_object_per_setting():
    env = DockingEnv()
    pre = env.variant(task="predock", noise=True)
    assert pre.config.task == "predock" and pre.config.noise and not env.config.noise
    assert env.variant(noise=True, task="predock") is pre  # shared, so are its compiled programs
    assert env.variant(task="dock") is env  # nothing changed
    with pytest.raises(ValueError, match="unknown env config"):
        env.variant(taks="predock")


def test_a_traced_task_flag_flies_either_task():
    """`with_task_flag` (runs of both tasks side by side, ppo.train): under a traced
    flag, a step is the docking env's step where the flag is off and the pre-dock env's where
    it is on, from the same states (B near the docked pose and at the pre-dock pose). In the
    contract tests' cheap world: the task logic does not depend on the physics settings, and
    the three steps compile in a fraction of the default world's time."""
    pre = DockingEnv({"task": "predock", **CONTRACT_ENV})
    dock = pre.variant(task="dock")
    c = pre.config
    docked = jnp.asarray(c.a_target) - jnp.array([0.0, c.docked_offset + 0.002, 0.0])
    starts = jnp.stack([docked, docked - jnp.array([0.0, c.predock_standoff, 0.0])] * 2)
    states = jax.vmap(pre.reset_to)(jax.random.split(jax.random.PRNGKey(1), 4), starts)
    actions = jnp.zeros((4, 8))
    flags = jnp.array([False, False, True, True])

    @jax.jit
    def steps(states, actions, flags):
        flagged = jax.vmap(lambda s, a, f: dock.with_task_flag(f).step(s, a))(states, actions, flags)
        return jax.vmap(dock.step)(states, actions), jax.vmap(pre.step)(states, actions), flagged

    as_dock, as_pre, flagged = jax.device_get(steps(states, actions, flags))
    pick = lambda tree, rows: jax.tree.map(lambda x: x[rows], tree)
    out = lambda s: (s.reward, s.done, s.obs, s.metrics, s.info["success"], s.info["failure"])
    for want, rows in ((as_dock, slice(0, 2)), (as_pre, slice(2, 4))):
        for x, y in zip(jax.tree.leaves(out(pick(flagged, rows))), jax.tree.leaves(out(pick(want, rows))),
                        strict=True):
            np.testing.assert_array_equal(x, y)
    # The two tasks do differ from these states (B's goal is 0.2 m apart), so the check can fail.
    assert not np.allclose(as_dock.metrics["r_pos"], as_pre.metrics["r_pos"])
