import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
import pytest

from dockjax.sim import ACTION_SIZE, OBS_SIZE, DockingEnv, SimState, State, parse_overrides
from dockjax.sim.env import FAIL_CRASH, FAIL_NONFINITE

from .conftest import OPEN_STEPS, row


def test_contract(env):
    assert env.observation_size == OBS_SIZE == 42
    assert env.action_size == ACTION_SIZE == 8
    assert env.backend == "mjx"
    # One batched reset serves every check (a second, unbatched one would compile again).
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    states = jax.jit(jax.vmap(env.reset))(keys)
    s = jax.tree.map(lambda x: x[0], states)
    assert isinstance(s, State) and isinstance(s.pipeline_state, SimState)
    for key in ("clean_obs", "truncation", "success", "steps", "depth", "lateral",
                "contact_wrench", "tilt_a", "tilt_b"):
        assert key in s.info, key
    assert s.info["clean_obs"].shape == (42,) and s.info["contact_wrench"].shape == (6,)
    assert set(s.metrics) >= {"r_rot", "r_pos", "r_guide", "r_force"}
    # B's start is drawn inside SPEC §3's box.
    b = np.asarray(states.pipeline_state.data.qpos[:, 7:10])
    lo, hi = np.asarray(env.config.b_start_low), np.asarray(env.config.b_start_high)
    assert np.all(b >= lo) and np.all(b <= hi) and b.std(0).min() > 0.01


def test_observation_layout(open_run, env):
    tr = row(open_run, "mixed")
    q, v, obs = tr["qpos"][-1], tr["qvel"][-1], tr["obs"][-1]
    a_t = np.asarray(env.config.a_target)
    b_t = a_t - np.array([0, env.config.docked_offset, 0])
    np.testing.assert_allclose(obs[0:3], q[0:3] - a_t, atol=1e-5)
    np.testing.assert_allclose(obs[3:6], v[0:3], atol=1e-6)
    np.testing.assert_allclose(obs[15:18], v[3:6], atol=1e-6)
    np.testing.assert_allclose(obs[24:27], q[7:10] - b_t, atol=1e-5)
    np.testing.assert_allclose(obs[27:30], v[6:9], atol=1e-6)
    np.testing.assert_allclose(obs[39:42], v[9:12], atol=1e-6)
    rot_b = obs[30:39].reshape(3, 3)
    expected = np.zeros(9)
    mujoco.mju_quat2Mat(expected, q[10:14].astype(np.float64))
    np.testing.assert_allclose(rot_b, expected.reshape(3, 3), atol=1e-5)
    np.testing.assert_allclose(obs[18:24], 0.0)  # no contact in free flight


def test_hover_holds_altitude(open_run):
    tr = row(open_run, "hover")
    z = tr["qpos"][:, [2, 9]]
    assert np.abs(z - 5.0).max() < 1e-3
    assert not tr["done"].any()


def test_zero_thrust_falls_as_free_fall(open_run, env):
    """Motors off and a_z = -1: z(t) = z0 - g t^2 / 2 (MuJoCo's semi-implicit Euler gives
    the exact discrete form g dt^2 n (n + 1) / 2), then the episode ends as a crash."""
    c = env.config
    tr = row(open_run, "free_fall")
    h = c.ctrl_dt / c.substeps
    n_sub = (np.arange(OPEN_STEPS) + 1) * c.substeps
    expected = 5.0 - c.gravity * h * h * n_sub * (n_sub + 1) / 2
    done_at = int(np.argmax(tr["done"]))
    assert done_at > 0
    np.testing.assert_allclose(tr["qpos"][:done_at, 2], expected[:done_at], atol=2e-4)
    t = (done_at + 1) * c.ctrl_dt
    assert abs(tr["qpos"][done_at, 2] - (5.0 - c.gravity * t * t / 2)) < 0.02
    assert tr["failure"][done_at] == FAIL_CRASH and tr["truncation"][done_at] == 0
    assert tr["qpos"][done_at, 2] < c.fail_min_z <= tr["qpos"][done_at - 1, 2]
    assert tr["reward"][done_at] < c.fail_penalty + 1e-3  # the penalty is in the reward


def test_truncation_is_not_termination(open_run, env):
    tr = row(open_run, "truncate")
    done_at = int(np.argmax(tr["done"]))
    assert tr["steps"][done_at] == env.config.max_steps
    assert tr["truncation"][done_at] == 1 and tr["failure"][done_at] == 0
    assert tr["truncation"][:done_at].sum() == 0
    # A failure is never a truncation.
    assert row(open_run, "free_fall")["truncation"].sum() == 0


def test_nonfinite_action_ends_only_that_episode(open_run):
    tr = row(open_run, "nan_action")
    assert tr["done"][0] == 1 and tr["failure"][0] == FAIL_NONFINITE
    assert np.isfinite(tr["obs"]).all() and np.isfinite(tr["qpos"]).all()
    assert not row(open_run, "hover")["done"].any()


def test_mjx_matches_mujoco_c_engine(open_run, env):
    """One second of flight under varying rotor thrusts: MJX (float32) and mujoco.mj_step
    (float64) on the same model, fed the same thrusts, agree within 1 mm and 0.1 degree."""
    i = open_run["names"].index("mixed")
    tr = row(open_run, "mixed")
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = open_run["initial"].pipeline_state.data.qpos[i]
    d.qvel[:] = 0.0
    qpos_c = []
    for k in range(OPEN_STEPS):
        d.ctrl[:] = tr["thrust"][k].reshape(8)
        for _ in range(env.config.substeps):
            mujoco.mj_step(m, d)
        qpos_c.append(d.qpos.copy())
    qpos_c = np.array(qpos_c)
    assert np.abs(tr["qpos"][-1, 7:10] - qpos_c[0, 7:10]).max() > 0.01  # it did move
    np.testing.assert_allclose(tr["qpos"][:, [0, 1, 2, 7, 8, 9]], qpos_c[:, [0, 1, 2, 7, 8, 9]],
                               atol=1e-3)
    for s in (3, 10):
        dots = np.abs(np.sum(tr["qpos"][:, s : s + 4] * qpos_c[:, s : s + 4], axis=1))
        angle = np.degrees(2 * np.arccos(np.clip(dots, 0, 1)))
        assert angle.max() < 0.1


def test_sensor_noise_on_actor_obs_only():
    env = DockingEnv(ml_collections.ConfigDict({"noise": True}))
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    s = jax.jit(jax.vmap(env.reset_to, in_axes=(0, None)))(keys, jnp.array([0.0, -1.4, 5.0]))
    diff = np.asarray(s.obs - s.info["clean_obs"])
    for base in (0, 24):
        assert abs(diff[:, base : base + 3].std() - env.config.noise_pos_std) < 0.1 * 0.005
        assert abs(diff[:, base + 3 : base + 6].std() - env.config.noise_vel_std) < 0.1 * 0.01
        np.testing.assert_array_equal(diff[:, base + 6 : base + 18], 0.0)
    np.testing.assert_array_equal(diff[:, 18:24], 0.0)


@pytest.mark.parametrize(
    "field,value,needle",
    [
        ("mass", -1.0, "mass"),
        ("ctrl_dt", 0.0, "ctrl_dt"),
        ("noise_pos_std", -0.1, "noise_pos_std"),
        ("b_start_low", (0.2, -1.5, 4.85), "empty start box on x"),
        ("inertia", (0.1, 0.1, 0.5), "inertia"),
        ("substeps", 0, "substeps"),
        ("contact_solref", (0.001, 1.0), "contact_solref"),
        ("thrust_to_weight", 0.9, "thrust_to_weight"),
        ("tip_radius", 0.05, "tip_radius"),
        ("bogus_field", 1.0, "bogus_field"),
    ],
)
def test_bad_config_raises_before_compile(field, value, needle):
    with pytest.raises(ValueError, match=needle):
        DockingEnv(ml_collections.ConfigDict({field: value}))


def test_parse_overrides_casts_to_the_defaults_types():
    over = parse_overrides("substeps=1, funnel_angle_deg=30,noise=true,task=predock")
    assert over == {"substeps": 1, "funnel_angle_deg": 30.0, "noise": True, "task": "predock"}
    assert type(over["substeps"]) is int and type(over["funnel_angle_deg"]) is float
    assert parse_overrides("") == {}


@pytest.mark.parametrize(
    "spec,needle",
    [("substeps=1.5", "substeps"), ("bogus=1", "bogus"), ("substeps", "name=value"),
     ("a_target=1", "a_target")],
)
def test_parse_overrides_rejects_bad_items(spec, needle):
    with pytest.raises(ValueError, match=needle):
        parse_overrides(spec)


def test_blown_up_physics_keeps_the_last_good_state(open_run):
    """A step whose physics turns non-finite ends the episode as non-finite, restores the
    state fields from before the step and gives finite observations."""
    i = open_run["names"].index("blown_up")
    before = jax.tree.map(lambda x: x[i], open_run["initial"].pipeline_state.data)
    tr = row(open_run, "blown_up")
    assert np.abs(before.qvel).max() > 1e38
    assert int(tr["done"][0]) == 1 and int(tr["failure"][0]) == FAIL_NONFINITE
    for f in ("qpos", "qvel", "qacc_warmstart", "time"):
        np.testing.assert_array_equal(tr[f][0], np.asarray(getattr(before, f)), err_msg=f)
    assert np.isfinite(tr["obs"][0]).all() and np.isfinite(tr["reward"][0])
