"""The host mirror of the env (MuJoCo C engine, numpy rules) against the MJX env, on the
flights the session fixtures already compiled: constant actions, and the scripted docking."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import flight
from dockjax.sim import config, host
from dockjax.sim.env import FAIL_NONE

from .conftest import CLOSED_STEPS, OPEN_STEPS, closed_scenarios, row


def _first_done(done: np.ndarray) -> int:
    return int(np.argmax(done)) + 1 if done.any() else len(done)


@pytest.fixture(scope="module")
def host_open(env, open_run):
    """The open-loop flights of `open_run` on the host: same starts, thrusts, step counters."""
    init = open_run["initial"]
    sim = host.HostSim(env.config, len(open_run["names"]))
    sim.reset(np.asarray(init.pipeline_state.data.qpos[:, 7:10]),
              np.asarray(init.pipeline_state.key), 0.0)
    sim.thrust[:] = np.asarray(init.pipeline_state.ctrl.thrust)  # motors off where the MJX run has
    sim.step_count[:] = np.asarray(init.pipeline_state.step)
    obs, live, thrust = [], [], []
    for _ in range(OPEN_STEPS):
        live.append(sim.live.copy())
        obs.append(sim.step(open_run["actions"]).copy())
        thrust.append(sim.thrust.copy())
    return {"obs": np.array(obs), "live": np.array(live), "thrust": np.array(thrust),
            "outcomes": sim.outcomes()}


def test_starts_and_first_observation_match_mjx_resets(env):
    """`mjx_starts` draws the starts that `evaluate.sweep` plays, and the host's first noisy
    observation is the MJX env's, noise included (the same stream from the same key)."""
    n, seed = 5, 3
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    ones = jnp.ones(n)
    states = jax.jit(jax.vmap(env.reset_with))(keys, ones, ones, ones)
    b_pos, noise_keys = host.mjx_starts(env.config, seed, n)
    np.testing.assert_array_equal(b_pos, np.asarray(states.pipeline_state.data.qpos[:, 7:10]))
    sim = host.HostSim(env.config, n)
    obs = sim.reset(b_pos, noise_keys, 1.0)
    np.testing.assert_allclose(obs, np.asarray(states.obs), atol=1e-6)
    np.testing.assert_array_equal(sim.keys, np.asarray(states.pipeline_state.key))
    assert np.abs(obs - sim.clean_obs).max() > 1e-3  # the noise is there


@pytest.mark.parametrize("name", ["hover", "rate_x", "rate_y", "rate_z", "mixed", "free_fall",
                                  "truncate", "nan_action"])
def test_open_loop_flights_match_mjx(open_run, host_open, name):
    """Until each flight ends, the host's observations track MJX's (positions within 1 mm,
    rotations within 1e-3, velocities within 1 cm/s), and it ends at the same step with the
    same cause."""
    i = open_run["names"].index(name)
    tr = row(open_run, name)
    n = _first_done(tr["done"])
    got = host_open["obs"][:n, i]
    want = tr["obs"][:n]
    for base in (0, 24):
        np.testing.assert_allclose(got[:, base:base + 3], want[:, base:base + 3], atol=1e-3)
        np.testing.assert_allclose(got[:, base + 3:base + 6], want[:, base + 3:base + 6], atol=1e-2)
        np.testing.assert_allclose(got[:, base + 6:base + 15], want[:, base + 6:base + 15], atol=1e-3)
    np.testing.assert_allclose(host_open["thrust"][:n, i], tr["thrust"][:n], rtol=1e-3, atol=1e-3)
    out = host_open["outcomes"]
    if tr["done"].any():
        assert out.steps[i] == tr["steps"][n - 1] and not host_open["live"][n:, i].any()
        assert out.failure[i] == tr["failure"][n - 1]
        assert bool(out.timeout[i]) == bool(tr["truncation"][n - 1])
    else:
        assert out.timeout[i] and out.failure[i] == FAIL_NONE


@pytest.fixture(scope="module")
def host_closed(env, closed_run):
    """`closed_run`'s scripted flights (the position/attitude cascade, B pushed into the
    barrel) on the host, the cascade fed the host's own state."""
    fp = flight.make_params(flight.default_config(), env.config)
    sc = closed_scenarios(env, closed_run["names"])
    dt = env.config.ctrl_dt

    @jax.jit
    def actions(q, v, rot_a, rot_b, t):
        def one(q, v, ra, rb, b_start, b_end, speed, push):
            delta = b_end - b_start
            dist = jnp.linalg.norm(delta) + 1e-9
            frac = jnp.minimum(1.0, speed * t * dt / dist)
            vel_b = jnp.where(frac < 1.0, speed * delta / dist, 0.0)
            a = flight.action(fp, q[0:3], v[0:3], ra, v[3:6], jnp.asarray(env.config.a_target),
                              jnp.zeros(3))
            b = flight.action(fp, q[7:10], v[6:9], rb, v[9:12], b_start + frac * delta, vel_b, push)
            return jnp.concatenate([a, b])

        return jax.vmap(one)(q, v, rot_a, rot_b, sc["starts"], sc["ends"], sc["speeds"], sc["push"])

    sim = host.HostSim(env.config, len(closed_run["names"]))
    sim.reset(np.asarray(sc["starts"]), np.zeros((len(sc["starts"]), 2), np.uint32), 0.0)
    trace = {"wrench": [], "depth": [], "live": []}
    for t in range(CLOSED_STEPS):
        trace["live"].append(sim.live.copy())
        co = sim.clean_obs
        sim.step(np.asarray(actions(sim.qpos, sim.qvel, co[:, 6:15].reshape(-1, 3, 3),
                                    co[:, 30:39].reshape(-1, 3, 3), t)))
        trace["wrench"].append(sim.wrench.copy())
        trace["depth"].append(kinematics_depth(env, sim))
    return {k: np.array(v) for k, v in trace.items()} | {"outcomes": sim.outcomes()}


def kinematics_depth(env, sim):
    return host.kinematics(env.config, sim.qpos, sim.qvel)["depth"]


@pytest.mark.parametrize("name", ["dock", "rim", "push1", "push5"])
def test_scripted_docking_matches_mjx(closed_run, host_closed, name):
    """Pushed into the barrel (or scraping its rim), the two engines agree on what matters to
    the rules: the tip's depth within 2 mm, the steps in contact, the impulse A receives along
    the docking axis within 20 % (single impacts differ more: the engines resolve them
    differently, and MJX's own impulse in the dock scenario, 108.5 against the host's 107.1,
    moves to 123.8 when its program is compiled at XLA's -O0 instead of -O1, a change in the
    last bits), and how and when the episode ends."""
    i = closed_run["names"].index(name)
    tr = row(closed_run, name)
    n = _first_done(tr["done"])
    assert host_closed["live"][:n - 1, i].all(), "the host episode ended before the MJX one"
    np.testing.assert_allclose(host_closed["depth"][:n, i], tr["depth"][:n], atol=2e-3)
    fy_host, fy_mjx = host_closed["wrench"][:n, i, 1], tr["wrench"][:n, 1]
    assert (fy_mjx != 0).sum() > 10  # the scenario touches
    assert np.mean((fy_host != 0) == (fy_mjx != 0)) >= 0.95
    assert abs(fy_host.sum() - fy_mjx.sum()) <= 0.2 * abs(fy_mjx.sum())
    out = host_closed["outcomes"]
    assert bool(out.success[i]) == bool(tr["success"][:n].any())
    assert out.failure[i] == tr["failure"][n - 1]
    assert abs(int(out.steps[i]) - n) <= 5


def test_host_refuses_what_it_does_not_mirror():
    """The C engine's flights mirror the docking task and the paper's controller: a config
    that asks for the pre-dock task or the thrust estimator is refused, naming the field."""
    with pytest.raises(ValueError, match=r"config\.task"):
        host.make_config({"task": "predock"})
    with pytest.raises(ValueError, match=r"config\.thrust_estimation_rate.*set it to 0"):
        host.make_config({"thrust_estimation_rate": 20.0})
    with pytest.raises(ValueError, match=r"config\.mixer.*set it to 'clip'"):
        host.make_config({"mixer": "yaw_last"})
    # What the report asks before its C-engine check: None for the paper's env, else the reason.
    c = config.default_config()
    assert host.unmirrored(c) is None
    c.thrust_estimation_rate = 20.0
    assert "thrust_estimation_rate" in host.unmirrored(c)
