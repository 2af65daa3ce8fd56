import math

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dockjax.sim import config, controller, model

from .conftest import OPEN_STEPS, row


def test_efficiency_matrix_matches_the_applied_wrench(env):
    """Eq. (6): M f_hat equals [collective accel; angular accel] that the model produces from
    the same rotor thrusts through the rotor sites and actuator gears (bodies at rest, level).
    MuJoCo's C engine reads the env's own model here; that MJX steps that model as the C
    engine does is test_env's test_mjx_matches_mujoco_c_engine."""
    c = env.config
    m_eq6 = controller.efficiency_matrix(c)
    f_hat = np.random.default_rng(3).uniform(size=(6, 4))
    f_max = env.ctrl_params.f_max
    m = env.mj_model
    d = mujoco.MjData(m)
    qacc = []
    for fh in f_hat:
        d.ctrl[:] = np.concatenate([fh, fh]) * f_max
        mujoco.mj_forward(m, d)
        qacc.append(d.qacc.copy())
    qacc = np.array(qacc)
    expected = f_hat @ m_eq6.T
    for q in (0, 6):  # A's and B's free joints
        np.testing.assert_allclose(qacc[:, q + 2] + c.gravity, expected[:, 0], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(qacc[:, q + 3 : q + 6], expected[:, 1:], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(qacc[:, q : q + 2], 0.0, atol=1e-5)


def test_rotor_layout_signs():
    signs = model.ROTOR_XY_SIGNS
    # Roll row of eq. (6) is sign(y_i), pitch row is -sign(x_i), yaw row is (-1)^i.
    assert [s[1] for s in signs] == [1, 1, -1, -1]
    assert [-s[0] for s in signs] == [1, -1, -1, 1]
    assert model.rotor_yaw_signs() == (-1, 1, -1, 1)


def test_hover_command_and_clipping(env):
    p = env.ctrl_params
    st = controller.ControllerState(jnp.zeros(3), jnp.zeros(4))
    f_hat, _ = controller.normalized_command(p, st, jnp.zeros(3), jnp.zeros(4))
    np.testing.assert_allclose(f_hat, 1.0 / env.config.thrust_to_weight, rtol=1e-5)
    # Out-of-range actions are clipped to SPEC §2's ranges before use.
    big = jnp.array([5.0, 100.0, -100.0, 100.0])
    clipped = controller.clip_action(p, big)
    np.testing.assert_allclose(clipped, [env.config.az_max, 2 * math.pi, -2 * math.pi, 2 * math.pi],
                               rtol=1e-6)
    f_hat, _ = controller.normalized_command(p, st, jnp.zeros(3), big)
    assert np.all((np.asarray(f_hat) >= 0) & (np.asarray(f_hat) <= 1))


def test_yaw_last_mixer_gives_up_yaw_before_attitude():
    """The "yaw_last" mixer: unsaturated, the paper's M^-1 [V_z; Omega_dot]; asked for more yaw
    than the rotors have room for, it keeps the collective, roll and pitch asked for and
    shrinks the yaw (same sign), where the paper's clip loses roll or pitch as well."""
    c = config.default_config()
    m_eq6 = controller.efficiency_matrix(c)
    m_inv = jnp.asarray(np.linalg.inv(m_eq6), jnp.float32)
    hover = c.gravity
    small = jnp.array([2.0, -1.5, 0.3], jnp.float32)
    mixed = controller.yaw_last_mix(m_inv, jnp.float32(hover), small)
    plain = np.clip(np.asarray(m_inv) @ np.array([hover, *np.asarray(small)]), 0.0, 1.0)
    np.testing.assert_allclose(mixed, plain, rtol=1e-5, atol=1e-6)
    for yaw in (1e3, -1e3):  # far beyond the yaw authority, a roll and a pitch demand beside it
        want = np.array([hover, 8.0, -6.0, yaw], np.float32)
        f = np.asarray(controller.yaw_last_mix(m_inv, jnp.float32(want[0]), jnp.asarray(want[1:])))
        assert np.all((f >= 0.0) & (f <= 1.0))
        got = m_eq6 @ f
        np.testing.assert_allclose(got[:3], want[:3], rtol=1e-4, atol=1e-4)
        assert 0.0 < got[3] * np.sign(yaw) < abs(yaw)
        assert np.isclose(f.min(), 0.0, atol=1e-6) or np.isclose(f.max(), 1.0, atol=1e-6)
        clipped = m_eq6 @ np.clip(np.asarray(m_inv) @ want, 0.0, 1.0)
        assert np.abs(clipped[1:3] - want[1:3]).max() > 1.0  # the paper's mixer loses attitude


def test_mixer_field_reaches_the_controller_and_is_checked():
    c = config.default_config()
    assert not controller.make_params(c).yaw_last
    c.mixer = "yaw_last"
    assert controller.make_params(c).yaw_last
    c.mixer = "airmode"
    with pytest.raises(ValueError, match=r"config\.mixer = 'airmode': one of"):
        config.validate(c)


def test_motor_lag_time_constants(env):
    """First-order lag: after one time constant a step has covered 1 - 1/e of its way,
    rising with tau_up and falling with tau_down."""
    p, c = env.ctrl_params, env.config
    full = controller.ControllerState(jnp.zeros(3), jnp.full(4, p.f_max))
    empty = controller.ControllerState(jnp.zeros(3), jnp.zeros(4))
    up_action = jnp.array([c.az_max, 0.0, 0.0, 0.0])
    down_action = jnp.array([c.az_min, 0.0, 0.0, 0.0])
    f_up = controller.normalized_command(p, empty, jnp.zeros(3), up_action)[0] * p.f_max

    def run(state, action, n):
        for _ in range(n):
            state = controller.step(p, state, jnp.zeros(3), action)
        return np.asarray(state.thrust)

    for tau, start, action, end in ((c.motor_tau_up, empty, up_action, f_up),
                                    (c.motor_tau_down, full, down_action, 0.0)):
        n = max(1, round(tau / c.ctrl_dt))
        f0 = np.asarray(start.thrust)
        expected = end + (f0 - end) * math.exp(-n * c.ctrl_dt / tau)
        np.testing.assert_allclose(run(start, action, n), expected, rtol=1e-4)
    # Rising is slower than falling: one step covers less of the way up than down.
    assert p.alpha_up < p.alpha_down


def test_body_rate_steps_are_tracked(open_run):
    """Commanded body-rate steps on B are reached within 10 % (roll, pitch after 0.3 s), other axes stay
    near zero, and A (hovering) does not move."""
    # Yaw authority comes from the small rotor drag torque, so its step is given longer.
    for name, axis, target, seconds in (
        ("rate_x", 0, 1.0, 0.3), ("rate_y", 1, -1.0, 0.3), ("rate_z", 2, 0.5, 0.8)
    ):
        k = round(seconds / 0.005)
        tr = row(open_run, name)
        rates_b = tr["qvel"][:, 9:12]
        assert abs(rates_b[k, axis] - target) < 0.1 * abs(target), (name, rates_b[k])
        others = [i for i in range(3) if i != axis]
        assert np.all(np.abs(rates_b[: k + 1, others]) < 0.05 * abs(target) + 0.02), name
        np.testing.assert_allclose(tr["qvel"][: k + 1, 3:6], 0.0, atol=1e-3)
    assert OPEN_STEPS > k
