"""Per-env true dynamics (`dockjax.sim.dynamics`): each factor changes what it should and
nothing else, zero ranges reproduce the nominal env bit for bit, draws follow the seed, and a
bad range fails at config time.

The flight checks share two compiled rollouts of the cheap contract world: one batch of
flights with a Dynamics each (the nominal env, also run from its own resets), and the same
batch in an env whose randomization ranges all sit at their nominal points."""

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from dockjax.sim import DockingEnv, config, controller, dynamics, parse_overrides
from tests.numerics import assert_same_computation

from .conftest import CONTRACT_ENV

STEPS = 60
LAG = 2
B_START = jnp.array([0.0, -1.4, 5.0])
DYN_ENV = {**CONTRACT_ENV, "noise": True}
ZERO_RANGES = {
    "enabled": True, "mass_a": (1.0, 1.0), "mass_b": (1.0, 1.0), "com_offset": (0.0, 0.0),
    "motor_gain": (1.0, 1.0), "motor_tau_scale": (1.0, 1.0), "latency_steps": (0, 0),
    "noise_scale": (1.0, 1.0), "wind_speed": (0.0, 0.0), "gust_std": (0.0, 0.0),
    "drift_std": (0.0, 0.0),
}
WIND = (0.6, -0.8, 0.0)


def _cases():
    """name -> (Dynamics, actions (STEPS, 8)); all but `noisy` without sensor noise."""
    base = dynamics.nominal(0.0)
    hover = jnp.zeros((STEPS, 8))
    wiggle = 0.3 * jax.random.normal(jax.random.PRNGKey(5), (STEPS, 8))
    shifted = jnp.concatenate([jnp.zeros((LAG, 8)), wiggle[:-LAG]])
    climb_b = hover.at[:, 4].set(0.3)
    ones = jnp.ones(2)
    return {
        "nominal": (base, hover),
        "heavy_b": (base.replace(mass_scale=jnp.array([1.0, 1.2])), hover),
        "weak_motors": (base.replace(motor_gain=jnp.ones((2, 4)).at[1].set(0.9)), hover),
        "wind": (base.replace(wind=jnp.array(WIND)), hover),
        "com_b": (base.replace(com_offset=jnp.zeros((2, 3)).at[1, 0].set(0.01)), hover),
        "slow_motors": (base.replace(motor_tau_scale=ones.at[1].set(2.0)), climb_b),
        "latency": (base.replace(latency=jnp.int32(LAG)), wiggle),
        "shifted": (base, shifted),
        "direct": (base, wiggle),
        "noisy": (base.replace(noise_scale=jnp.float32(2.0)), hover),
        "drift": (base.replace(drift_std=jnp.float32(0.05)), hover),
        "gust": (base.replace(gust_std=jnp.float32(0.4)), hover),
    }


def _rollout(env):
    def run(state, actions):
        def body(s, a):
            s = env.step(s, a)
            ps = s.pipeline_state
            return s, {"qpos": ps.data.qpos, "qvel": ps.data.qvel, "thrust": ps.ctrl.thrust,
                       "obs": s.obs, "clean": s.info["clean_obs"], "reward": s.reward,
                       "done": s.done, "r_pos": s.metrics["r_pos"], "drift": ps.drift,
                       "gust": ps.gust, "privileged": s.info["privileged"]}
        return jax.lax.scan(body, state, actions)[1]
    return jax.jit(jax.vmap(run))


def _np(tree):
    return jax.tree.map(np.asarray, tree)


@pytest.fixture(scope="module")
def dyn_env():
    return DockingEnv(ml_collections.ConfigDict(DYN_ENV))


@pytest.fixture(scope="module")
def flights(dyn_env):
    cases = _cases()
    names = list(cases)
    dyns = jax.tree.map(lambda *x: jnp.stack(x), *(cases[n][0] for n in names))
    actions = jnp.stack([cases[n][1] for n in names])
    keys = jax.random.split(jax.random.PRNGKey(7), len(names))
    zero_env = DockingEnv(ml_collections.ConfigDict({**DYN_ENV, "randomization": ZERO_RANGES}))

    @jax.jit
    def resets(keys, dyns):  # one compile for the three
        return (jax.vmap(lambda k, d: dyn_env.reset_to(k, B_START, dynamics=d))(keys, dyns),
                jax.vmap(lambda k: dyn_env.reset_to(k, B_START))(keys),
                jax.vmap(lambda k: zero_env.reset_to(k, B_START))(keys))

    given, own, zero = resets(keys, dyns)
    run = _rollout(dyn_env)
    return {"names": names, "actions": np.asarray(actions), "initial": _np(given),
            "trace": _np(run(given, actions)), "nominal_reset": _np(own),
            "nominal": _np(run(own, actions)), "zero_reset": _np(zero),
            "zero": _np(_rollout(zero_env)(zero, actions))}


def _row(flights, name):
    i = flights["names"].index(name)
    return {k: v[i] for k, v in flights["trace"].items()}


def _free_fall_drop(accel, env):
    """Displacement under a constant acceleration after each control step: MuJoCo's
    semi-implicit Euler gives accel h^2 n (n + 1) / 2 after n physics steps of h."""
    c = env.config
    h = c.ctrl_dt / c.substeps
    n = (np.arange(STEPS) + 1) * c.substeps
    return accel * h * h * n * (n + 1) / 2


def _assert_unmoved(tr, ref, body):
    """`body` ("A" or "B") flew as in the reference flight."""
    q, v = (slice(0, 7), slice(0, 6)) if body == "A" else (slice(7, 14), slice(6, 12))
    np.testing.assert_allclose(tr["qpos"][:, q], ref["qpos"][:, q], atol=1e-6)
    np.testing.assert_allclose(tr["qvel"][:, v], ref["qvel"][:, v], atol=1e-5)


@pytest.mark.parametrize("name,accel", [("heavy_b", 9.81 * (1 / 1.2 - 1)),
                                        ("weak_motors", 9.81 * (0.9 - 1))])
def test_heavier_b_or_weaker_motors_sink_b_at_hover_thrust(flights, dyn_env, name, accel):
    """Hover thrust on a B 1.2 times heavier accelerates it by g (1/1.2 - 1); rotors at 0.9
    of their commanded thrust by g (0.9 - 1). A and B's horizontal position are untouched."""
    tr, ref = _row(flights, name), _row(flights, "nominal")
    drop = tr["qpos"][:, 9] - ref["qpos"][:, 9]
    np.testing.assert_allclose(drop, _free_fall_drop(accel, dyn_env), rtol=2e-3, atol=2e-6)
    np.testing.assert_allclose(tr["qpos"][:, 7:9], ref["qpos"][:, 7:9], atol=1e-6)
    np.testing.assert_allclose(tr["qpos"][:, 10:14], ref["qpos"][:, 10:14], atol=1e-6)
    _assert_unmoved(tr, ref, "A")


def test_wind_pushes_both_bodies_along_it(flights, dyn_env):
    c = dyn_env.config
    tr, ref = _row(flights, "wind"), _row(flights, "nominal")
    accel = c.wind_drag * np.asarray(WIND) / c.mass
    for pos in (slice(0, 3), slice(7, 10)):
        moved = tr["qpos"][:, pos] - ref["qpos"][:, pos]
        np.testing.assert_allclose(moved, _free_fall_drop(1.0, dyn_env)[:, None] * accel,
                                   rtol=2e-3, atol=2e-6)
    np.testing.assert_allclose(tr["qpos"][:, [3, 4, 5, 6, 10, 11, 12, 13]],
                               ref["qpos"][:, [3, 4, 5, 6, 10, 11, 12, 13]], atol=1e-6)


def test_com_offset_tips_only_its_body(flights):
    """A centre of mass 1 cm forward (+x) on B: gravity acts off the rotors' centre and
    pitches B about +y; A flies on as in the nominal flight."""
    tr, ref = _row(flights, "com_b"), _row(flights, "nominal")
    assert tr["qvel"][3, 10] > 1e-3 and abs(tr["qvel"][3, 9]) < 1e-5
    assert np.abs(ref["qvel"][:, 9:12]).max() < 1e-5
    _assert_unmoved(tr, ref, "A")


def test_motor_time_constant_scale_slows_the_lag(flights, dyn_env):
    """B's motors twice as slow: after B's collective command steps up, the first control
    step closes 1 - exp(-dt / (2 tau_up)) of the gap to the new thrust; A's motors are as
    they were."""
    c = dyn_env.config
    tr, ref = _row(flights, "slow_motors"), _row(flights, "nominal")
    i = flights["names"].index("slow_motors")
    before = flights["initial"].pipeline_state.ctrl.thrust[i, 1]
    gap = 0.3 * before  # a_z = 0.3 asks for 1.3 times the hover thrust, rates being zero
    alpha = (tr["thrust"][0, 1] - before) / gap
    np.testing.assert_allclose(alpha, 1 - math.exp(-c.ctrl_dt / (2 * c.motor_tau_up)), rtol=1e-3)
    np.testing.assert_array_equal(tr["thrust"][:, 0], ref["thrust"][:, 0])


def test_latency_delays_the_applied_action_by_exactly_k_steps(flights):
    """A latency of k steps flies the action sequence exactly as the nominal env flies it
    shifted by k (hover actions first): same thrusts, poses and observations, bit for bit."""
    lat, shifted, direct = (_row(flights, n) for n in ("latency", "shifted", "direct"))
    for key in ("thrust", "qpos", "qvel", "clean", "reward"):
        np.testing.assert_array_equal(lat[key], shifted[key], err_msg=key)
    assert np.abs(lat["thrust"] - direct["thrust"]).max() > 0.1


def test_sensor_noise_follows_the_noise_scale(flights, dyn_env):
    c = dyn_env.config
    noisy, quiet = _row(flights, "noisy"), _row(flights, "nominal")
    diff = noisy["obs"] - noisy["clean"]
    for base in (0, 24):
        pos, vel = diff[:, base:base + 3], diff[:, base + 3:base + 6]
        assert abs(pos.std() / (2.0 * c.noise_pos_std) - 1) < 0.15
        assert abs(vel.std() / (2.0 * c.noise_vel_std) - 1) < 0.15
    np.testing.assert_array_equal(diff[:, 6:18], 0.0)
    np.testing.assert_array_equal(quiet["obs"], quiet["clean"])


def _ou_residuals(path, start, std, tau, dt):
    """The standard normal draws behind an OU path, recovered from its exact steps."""
    phi, kick = dynamics.ou_coefficients(dt, tau)
    prev = np.concatenate([start[None], path[:-1]])
    return (path - phi * prev) / (std * kick)


def test_drift_moves_a_target_and_observations_stay_relative(flights, dyn_env):
    """The drift of A's target follows its OU law (the draws behind its steps are standard
    normal), starts at zero, and A's and B's observation and position reward are taken from
    the drifted target."""
    c = dyn_env.config
    i = flights["names"].index("drift")
    tr = _row(flights, "drift")
    start = flights["initial"].pipeline_state.drift[i]
    np.testing.assert_array_equal(start, 0.0)
    eps = _ou_residuals(tr["drift"], start, 0.05, c.drift_tau, c.ctrl_dt)
    assert abs(eps.std() - 1) < 0.2 and abs(eps.mean()) < 0.25
    assert np.abs(tr["drift"][-1]).max() > 1e-3
    a_target = np.asarray(c.a_target) + tr["drift"]
    b_target = a_target - np.array([0.0, c.docked_offset, 0.0])
    np.testing.assert_allclose(tr["clean"][:, 0:3], tr["qpos"][:, 0:3] - a_target, atol=1e-6)
    np.testing.assert_allclose(tr["clean"][:, 24:27], tr["qpos"][:, 7:10] - b_target, atol=1e-6)
    r_pos = -(np.linalg.norm(tr["qpos"][:, 0:3] - a_target, axis=1)
              + np.linalg.norm(tr["qpos"][:, 7:10] - b_target, axis=1))
    np.testing.assert_allclose(tr["r_pos"], r_pos, atol=1e-5)
    _assert_unmoved(tr, _row(flights, "nominal"), "A")  # the drift is of the target only


def test_gusts_push_each_body_with_their_ou_velocity(flights, dyn_env):
    """The gusts start calm, follow their OU law, and each body's velocity is the integral of
    its push wind_drag * gust / m (they are level, so nothing else moves them sideways)."""
    c = dyn_env.config
    i = flights["names"].index("gust")
    tr, ref = _row(flights, "gust"), _row(flights, "nominal")
    start = flights["initial"].pipeline_state.gust[i]
    np.testing.assert_array_equal(start, 0.0)
    eps = _ou_residuals(tr["gust"], start, 0.4, c.gust_tau, c.ctrl_dt)
    assert abs(eps.std() - 1) < 0.15 and abs(eps.mean()) < 0.2
    h = c.ctrl_dt / c.substeps
    dv = np.cumsum(c.wind_drag * tr["gust"] / c.mass * c.ctrl_dt, axis=0)
    assert c.substeps * h == pytest.approx(c.ctrl_dt)
    for body, v in ((0, slice(0, 3)), (1, slice(6, 9))):
        np.testing.assert_allclose(tr["qvel"][:, v] - ref["qvel"][:, v], dv[:, body], atol=2e-5)


def test_a_and_b_feel_gusts_correlated_by_their_distance(flights, dyn_env):
    """A's and B's gust draws correlate per axis as exp(-d / L) at their 1.4 m: nearly one
    gust on the horizontal axes (L 36.6 m), less on the vertical one (L 5 m)."""
    c = dyn_env.config
    tr = _row(flights, "gust")
    start = flights["initial"].pipeline_state.gust[flights["names"].index("gust")]
    eps = _ou_residuals(tr["gust"], start, 0.4, c.gust_tau, c.ctrl_dt)
    d = np.linalg.norm(tr["qpos"][:, 0:3] - tr["qpos"][:, 7:10], axis=1)
    expected = np.exp(-d.mean() / np.asarray(c.gust_length_scale))
    r = [np.corrcoef(eps[:, 0, k], eps[:, 1, k])[0, 1] for k in range(3)]
    assert min(r[0], r[1]) > 0.9 and min(expected[:2]) > 0.95
    assert 0.4 < r[2] < min(r[0], r[1]) and expected[2] == pytest.approx(0.76, abs=0.01)


def test_correlated_kicks_keep_unit_variance_at_the_given_correlation():
    own = jax.random.normal(jax.random.PRNGKey(0), (20000, 2, 3))
    common = jax.random.normal(jax.random.PRNGKey(1), (20000, 3))
    inverse = dynamics.inverse_length_scales((10.0, 0.0, 2.0))
    kicks = np.asarray(jax.vmap(dynamics.correlated_kicks, in_axes=(0, 0, None, None))(
        own, common, jnp.float32(1.0), inverse))
    np.testing.assert_allclose(kicks.std(axis=0), 1.0, atol=0.02)
    r = [np.corrcoef(kicks[:, 0, k], kicks[:, 1, k])[0, 1] for k in range(3)]
    np.testing.assert_allclose(r, [math.exp(-0.1), 0.0, math.exp(-0.5)], atol=0.02)
    np.testing.assert_array_equal(kicks[:, :, 1], np.asarray(own)[:, :, 1])  # L = 0: its own draw
    assert dynamics.inverse_length_scales((0.0, 0.0, 0.0)) is None
    touching = dynamics.correlated_kicks(own[0], common[0], jnp.float32(0.0), inverse)
    np.testing.assert_array_equal(touching[:, 1], own[0][:, 1])  # finite at zero distance
    np.testing.assert_allclose(touching[:, 0], common[0][0], rtol=1e-6)


def test_privileged_vector_holds_the_true_dynamics(flights):
    tr = _row(flights, "gust")
    priv = tr["privileged"]
    assert priv.shape == (STEPS, dynamics.PRIVILEGED_SIZE) and priv.dtype == np.float32
    names = [n for n, _ in dynamics.PRIVILEGED_LAYOUT]
    at = np.cumsum([0] + [k for _, k in dynamics.PRIVILEGED_LAYOUT])
    field = {n: priv[:, at[j]:at[j + 1]] for j, n in enumerate(names)}
    np.testing.assert_array_equal(field["gust_std"], np.float32(0.4))
    np.testing.assert_array_equal(field["gust"], tr["gust"].reshape(STEPS, 6))
    np.testing.assert_array_equal(field["mass_scale"], 1.0)
    np.testing.assert_array_equal(_row(flights, "latency")["privileged"][:, at[4]], LAG)


def test_zero_ranges_reproduce_the_nominal_env_bit_for_bit(flights):
    """Randomization on, every range at its nominal point: the resets (the drawn dynamics
    included) and a 60-step flight of every row equal the nominal env's, bit for bit."""
    zero, nominal = flights["zero_reset"], flights["nominal_reset"]
    leaves = jax.tree_util.tree_flatten_with_path(nominal)[0]
    for (path, a), b in zip(leaves, jax.tree.leaves(zero), strict=True):
        np.testing.assert_array_equal(b, a, err_msg=jax.tree_util.keystr(path))
    for key in ("obs", "clean", "reward", "done", "qpos", "qvel", "thrust"):
        np.testing.assert_array_equal(flights["zero"][key], flights["nominal"][key], err_msg=key)
    assert np.abs(flights["nominal"]["obs"] - flights["nominal"]["clean"]).max() > 1e-3


def test_ou_process_keeps_its_stationary_std():
    std, tau, dt = 0.3, 0.5, 0.005
    coef = dynamics.ou_coefficients(dt, tau)
    key0, key = jax.random.split(jax.random.PRNGKey(0))
    x0 = std * jax.random.normal(key0, (20000,))  # its stationary law

    def body(x, k):
        x = dynamics.ou_step(x, jax.random.normal(k, x.shape), jnp.float32(std), coef)
        return x, x
    _, xs = jax.jit(lambda x, ks: jax.lax.scan(body, x, ks))(x0, jax.random.split(key, 400))
    xs = np.asarray(xs)
    assert abs(xs[-1].std() / std - 1) < 0.03
    lag = int(tau / dt)  # correlation exp(-1) one time constant apart
    corr = np.corrcoef(xs[-1 - lag], xs[-1])[0, 1]
    assert abs(corr - math.exp(-1)) < 0.03


@pytest.fixture(scope="module")
def rand_env():
    return DockingEnv(ml_collections.ConfigDict({**CONTRACT_ENV,
                                                 "randomization": {"enabled": True}}))


def test_draws_are_reproducible_and_inside_their_ranges(rand_env, dyn_env):
    """Resets of a randomizing env draw each factor inside its range from the episode's key
    alone (the same keys in reverse order give the same draws, reversed), and leave B's start
    and the sensor-noise key as the nominal env has them."""
    r = rand_env.config.randomization
    keys = jax.random.split(jax.random.PRNGKey(11), 512)
    resets = jax.jit(lambda k: (jax.vmap(rand_env.reset)(k), jax.vmap(rand_env.reset)(k[::-1]),
                                jax.vmap(dyn_env.reset)(k)))
    s, rev, nominal = _np(resets(keys))
    for (path, a), (_, b) in zip(jax.tree_util.tree_flatten_with_path(s)[0],
                                 jax.tree_util.tree_flatten_with_path(rev)[0], strict=True):
        assert_same_computation(a, b[::-1], err_msg=jax.tree_util.keystr(path))
    np.testing.assert_array_equal(s.pipeline_state.key, nominal.pipeline_state.key)
    np.testing.assert_array_equal(s.pipeline_state.data.qpos, nominal.pipeline_state.data.qpos)
    d = s.pipeline_state.dynamics
    ranges = {"mass_scale": [r.mass_a, r.mass_b], "motor_gain": [r.motor_gain],
              "motor_tau_scale": [r.motor_tau_scale], "com_offset": [r.com_offset],
              "noise_scale": [r.noise_scale], "gust_std": [r.gust_std], "drift_std": [r.drift_std]}
    for name, bounds in ranges.items():
        vals = getattr(d, name)
        for j, (low, high) in enumerate(bounds):
            v = vals[:, j] if len(bounds) > 1 else vals
            # Spread over the range (a uniform's std is (high - low) / sqrt(12)), not stuck.
            assert v.min() >= low and v.max() <= high and v.std() > 0.25 * (high - low), name
    assert set(np.unique(d.latency)) == set(range(r.latency_steps[0], r.latency_steps[1] + 1))
    speed = np.linalg.norm(d.wind, axis=1)
    assert np.all(d.wind[:, 2] == 0) and speed.max() <= r.wind_speed[1] + 1e-6
    assert speed.std() > 0.25 * r.wind_speed[1] and np.abs(d.wind[:, 0]).std() > 0.1
    # Each rotor and each vehicle draws its own factor.
    assert np.corrcoef(d.motor_gain[:, 0, 0], d.motor_gain[:, 1, 3])[0, 1] < 0.2


@pytest.mark.parametrize("field,value,needle", [
    ("mass_b", (1.2, 1.1), r"config\.randomization\.mass_b = \(1\.2, 1\.1\): need low <= high"),
    ("mass_a", (-0.1, 1.0), r"randomization\.mass_a.*low must be > 0"),
    ("motor_gain", (0.0, 1.0), r"randomization\.motor_gain.*> 0"),
    ("motor_tau_scale", (math.nan, 1.0), r"randomization\.motor_tau_scale.*finite"),
    ("noise_scale", (-0.5, 1.0), r"randomization\.noise_scale.*>= 0"),
    ("wind_speed", (1.0,), r"randomization\.wind_speed.*pair"),
    ("latency_steps", (0, 5), r"randomization\.latency_steps.*max_latency_steps \(4\)"),
    ("latency_steps", (0.5, 1.0), r"randomization\.latency_steps.*integers"),
    ("bogus", (0.0, 1.0), r"randomization\.bogus"),
])
def test_bad_ranges_fail_at_config_time(field, value, needle):
    with pytest.raises(ValueError, match=needle):
        DockingEnv(ml_collections.ConfigDict({"randomization": {field: value}}))


@pytest.mark.parametrize("field,value", [("max_latency_steps", -1), ("wind_drag", -0.1),
                                         ("gust_tau", 0.0), ("drift_tau", math.inf),
                                         ("gust_length_scale", (1.0, -1.0, 1.0)),
                                         ("gust_length_scale", (1.0, 1.0))])
def test_bad_world_fields_fail_at_config_time(field, value):
    c = config.default_config()
    c[field] = value
    with pytest.raises(ValueError, match=rf"config\.{field}"):
        config.validate(c)


def test_a_partial_randomization_section_keeps_the_other_defaults():
    base = config.default_config()
    merged = config.merge(base, {"randomization": {"mass_b": (1.1, 1.3)}})
    assert merged.randomization.mass_b == (1.1, 1.3) and base.randomization.mass_b == (0.85, 1.15)
    assert merged.randomization.mass_a == base.randomization.mass_a
    assert merged.randomization.enabled is False
    config.validate(merged)
    assert config.default_config().randomization.enabled is False  # off by default


def test_variant_takes_a_partial_section_and_caches_it(dyn_env):
    v = dyn_env.variant(randomization={"enabled": True})
    assert v.config.randomization.enabled and v.config.randomization.mass_b == (0.85, 1.15)
    assert dyn_env.variant(randomization={"enabled": True}) is v
    assert dyn_env.variant(randomization={"enabled": False}) is dyn_env


def test_parse_overrides_takes_dotted_fields_and_ranges():
    over = parse_overrides("randomization.enabled=true,randomization.mass_b=1.1:1.3,"
                           "randomization.latency_steps=1:3,max_latency_steps=6")
    assert over == {"randomization": {"enabled": True, "mass_b": (1.1, 1.3),
                                      "latency_steps": (1, 3)}, "max_latency_steps": 6}
    assert type(over["randomization"]["latency_steps"][0]) is int
    for spec, needle in (("randomization.bogus=1", "bogus"), ("bogus.enabled=1", "bogus"),
                         ("randomization.mass_b=1.1", "2 numbers"),
                         ("randomization.latency_steps=0:1.5", "latency_steps"),
                         ("randomization=1", "randomization")):
        with pytest.raises(ValueError, match=needle):
            parse_overrides(spec)


def test_controller_tau_scale_of_one_is_the_nominal_lag():
    """Scale 1 gives the nominal controller exactly; another scale the exact discretisation
    1 - exp(-dt / (tau scale)) of both time constants."""
    c = config.default_config()
    p = controller.make_params(c)
    state = controller.hover_state(p)
    rates = jnp.zeros(3)
    for az in (0.4, -0.4):  # rising, then falling thrust
        action = jnp.array([az, 0.0, 0.0, 0.0])
        nominal = controller.step(p, state, rates, action)
        one = controller.step(p, state, rates, action, jnp.float32(1.0))
        np.testing.assert_array_equal(one.thrust, nominal.thrust)
        slow = controller.step(p, state, rates, action, jnp.float32(1.5))
        tau = c.motor_tau_up if az > 0 else c.motor_tau_down
        target = p.f_max * controller.normalized_command(p, state, rates, action)[0]
        alpha = (slow.thrust - state.thrust) / (target - state.thrust)
        np.testing.assert_allclose(alpha, 1 - math.exp(-c.ctrl_dt / (1.5 * tau)), rtol=1e-4)


def test_privileged_normalization_puts_the_drawn_factors_in_unit_range():
    """Draws over the default ranges fill [-1, 1] in every drawn entry of the privileged
    vector; an empty range's entries (and the gusts and drift, zero here) stay at 0 with
    scale 1."""
    r = config.default_config().randomization
    center, scale = dynamics.privileged_normalization(r)
    assert center.shape == scale.shape == (dynamics.PRIVILEGED_SIZE,) and np.all(scale > 0)
    draws = jax.vmap(lambda k: dynamics.sample(k, r))(jax.random.split(jax.random.PRNGKey(3), 2000))
    priv = jax.vmap(lambda d: dynamics.privileged(d, jnp.zeros(6), jnp.zeros(3)))(draws)
    z = (np.asarray(priv) - center) / scale
    assert np.all(np.abs(z) <= 1.0 + 1e-6)
    names = [n for n, k in dynamics.PRIVILEGED_LAYOUT for _ in range(k)]
    drawn = np.array([n not in ("gust", "drift") for n in names]) & (z.std(0) > 0)
    assert drawn.sum() >= 20  # every factor but the wind's vertical part
    assert np.all(z[:, drawn].max(0) > 0.9) and np.all(z[:, drawn].min(0) < -0.9)
    fixed = config.merge(config.default_config(), {"randomization": ZERO_RANGES}).randomization
    center, scale = dynamics.privileged_normalization(fixed)
    nominal = dynamics.privileged(dynamics.nominal(1.0), jnp.zeros(6), jnp.zeros(3))
    np.testing.assert_array_equal(scale, 1.0)
    np.testing.assert_array_equal((np.asarray(nominal) - center) / scale, 0.0)


def test_severity_shrinks_the_draws_toward_nominal(dyn_env):
    """with_severity(1) draws what the env draws, with_severity(0) the nominal model, and
    between them every factor sits that far from nominal (latency rounded to whole steps)."""
    env = dyn_env.variant(randomization={"enabled": True})
    keys = jax.random.split(jax.random.PRNGKey(2), 64)
    full = jax.jit(jax.vmap(lambda k: env.reset(k).pipeline_state.dynamics))(keys)
    at = jax.jit(lambda s: jax.vmap(
        lambda k: env.with_severity(s).reset(k).pipeline_state.dynamics)(keys))
    for a, b in zip(jax.tree.leaves(at(1.0)), jax.tree.leaves(full), strict=True):
        np.testing.assert_array_equal(a, b)
    nominal = dynamics.nominal(1.0)
    for a, b in zip(jax.tree.leaves(at(0.0)), jax.tree.leaves(nominal), strict=True):
        np.testing.assert_array_equal(a, np.broadcast_to(b, a.shape))
    half = at(0.5)
    np.testing.assert_allclose(half.mass_scale, 1.0 + 0.5 * (full.mass_scale - 1.0), rtol=1e-6)
    np.testing.assert_allclose(half.wind, 0.5 * full.wind, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(half.latency, np.round(0.5 * np.asarray(full.latency)))
    assert np.abs(np.asarray(full.com_offset)).max() > 0.005  # the draws do spread


ESTIMATOR_ENV = {**CONTRACT_ENV, "thrust_estimation_rate": 20.0}
ESTIMATOR_STEPS = 120


@pytest.fixture(scope="module")
def estimated():
    """Hover flights of B heavier (1.2), B's rotors weaker (0.9) and the nominal airframe in a
    world whose controller estimates each vehicle's thrust scale."""
    env = DockingEnv(ml_collections.ConfigDict(ESTIMATOR_ENV))
    base = dynamics.nominal(0.0)
    cases = {"nominal": base, "heavy_b": base.replace(mass_scale=jnp.array([1.0, 1.2])),
             "weak_b": base.replace(motor_gain=jnp.ones((2, 4)).at[1].set(0.9))}
    dyns = jax.tree.map(lambda *x: jnp.stack(x), *cases.values())
    keys = jax.random.split(jax.random.PRNGKey(3), len(cases))

    def run(key, dyn):
        def body(s, _):
            s = env.step(s, jnp.zeros(8))
            ps = s.pipeline_state
            return s, {"scale": ps.ctrl.thrust_scale, "qvel": ps.data.qvel}
        return jax.lax.scan(body, env.reset_to(key, B_START, dynamics=dyn), None,
                            length=ESTIMATOR_STEPS)[1]

    trace = jax.jit(jax.vmap(run))(keys, dyns)
    return {n: {k: np.asarray(v[i]) for k, v in trace.items()} for i, n in enumerate(cases)}


@pytest.mark.parametrize("name,scale", [("heavy_b", 1.2), ("weak_b", 1 / 0.9), ("nominal", 1.0)])
def test_thrust_estimator_learns_the_airframe_and_stops_the_sink(estimated, name, scale):
    """At hover thrust a B 1.2 times heavier (or with rotors at 0.9) sinks; the estimator's
    scale settles at 1.2 (1 / 0.9) within a few of its time constants (1.2 / 20 s), B stops
    accelerating, and A, which is nominal, keeps a scale of 1. A nominal airframe keeps 1."""
    tr = estimated[name]
    np.testing.assert_allclose(tr["scale"][-1], [1.0, scale], atol=2e-3)
    np.testing.assert_allclose(tr["scale"][:, 0], 1.0, atol=1e-4)
    vz = tr["qvel"][:, 8]
    accel = (vz[-1] - vz[-11]) / (10 * config.default_config().ctrl_dt)
    assert abs(accel) < 0.02, accel
    if name != "nominal":
        assert vz[-1] < -0.05  # the sink before it settled is not undone: that is the policy's
        assert tr["scale"][10, 1] < tr["scale"][-1, 1]


def test_thrust_estimator_step_closes_the_gap_within_its_limits():
    """One step adds rate dt (asked - measured) / g to the scale, clipped to its limits; asked
    for is g (a_z + 1) of the clipped action."""
    c = config.default_config()
    c.thrust_estimation_rate = 20.0
    p = controller.make_params(c)
    g, dt = c.gravity, c.ctrl_dt
    hover = jnp.zeros(4)
    same = controller.estimate_thrust_scale(p, jnp.float32(1.1), hover, jnp.float32(g))
    np.testing.assert_allclose(same, 1.1, rtol=1e-6)
    low = controller.estimate_thrust_scale(p, jnp.float32(1.0), hover, jnp.float32(0.5 * g))
    np.testing.assert_allclose(low, 1.0 + 20.0 * dt * 0.5, rtol=1e-5)
    climb = jnp.array([9.0, 0.0, 0.0, 0.0])  # clipped to az_max
    asked = g * (c.az_max + 1.0)
    out = controller.estimate_thrust_scale(p, jnp.float32(1.0), climb, jnp.float32(asked))
    np.testing.assert_allclose(out, 1.0, rtol=1e-6)
    capped = controller.estimate_thrust_scale(p, jnp.float32(1.99), hover, jnp.float32(0.0))
    np.testing.assert_allclose(capped, c.thrust_scale_limits[1], rtol=1e-6)


@pytest.mark.parametrize("field,value,needle", [
    ("thrust_estimation_rate", -1.0, r"config\.thrust_estimation_rate.*>= 0"),
    ("thrust_scale_limits", (1.1, 2.0), r"config\.thrust_scale_limits.*low <= 1 <= high"),
    ("thrust_scale_limits", (0.0, 2.0), r"config\.thrust_scale_limits.*> 0"),
])
def test_bad_thrust_estimator_fields_fail_at_config_time(field, value, needle):
    c = config.default_config()
    c[field] = value
    with pytest.raises(ValueError, match=needle):
        config.validate(c)
