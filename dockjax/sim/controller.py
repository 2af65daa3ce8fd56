"""The thrust-omega controller of the paper (eqs. 5-7) with first-order motor lag.

Input per quadrotor: a = [a_z, w_x, w_y, w_z], a_z the normalized collective acceleration
(V_zd = g (a_z + 1)), w the desired body rates. A PI loop on the body-rate error gives the
desired angular acceleration; the control-efficiency matrix M of eq. (6) maps normalized
rotor thrusts to [collective acceleration; angular acceleration], so its inverse gives the
rotor commands, which the motors follow with a lag.

With `thrust_estimation_rate` > 0 [D] the controller also estimates each vehicle's thrust
scale: it integrates the gap between the collective acceleration asked for and the specific
force measured along the body z axis (an accelerometer's reading) into a factor on the
collective command, so that a vehicle heavier or weaker than the model it assumes flies the
acceleration asked of it, as a flight stack's hover-thrust estimator does. At 0 (the paper's
controller) the factor stays out of the computation.

With `mixer` "yaw_last" [D] the rotor commands give collective, roll and pitch first and
scale the yaw share down to the room the rotors have left (`yaw_last_mix`); "clip" is the
paper's inverse of eq. (6), each rotor clipped.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class ControllerParams:
    m_inv: jax.Array  # (4, 4) inverse of eq. (6)
    f_max: float
    g: float
    kp: float
    ki: float
    integral_limit: float
    dt: float
    alpha_up: float  # 1 - exp(-dt / tau_up): exact discretization of the lag
    alpha_down: float
    tau_up: float  # motor time constants (s), for a lag other than the nominal one
    tau_down: float
    action_low: jax.Array  # (4,)
    action_high: jax.Array  # (4,)
    # Static: the thrust-scale estimator's rate (1/s; 0: off) and the scale's bounds.
    thrust_rate: float = struct.field(pytree_node=False, default=0.0)
    thrust_scale_limits: tuple[float, float] = struct.field(pytree_node=False, default=(0.5, 2.0))
    yaw_last: bool = struct.field(pytree_node=False, default=False)  # the mixer (config.mixer)


@struct.dataclass
class ControllerState:
    rate_integral: jax.Array  # (..., 3) integral of e_Omega
    thrust: jax.Array  # (..., 4) rotor thrusts in N, after the motor lag
    # (...,) the estimated thrust scale multiplying the collective command (1: the model's)
    thrust_scale: jax.Array | float = 1.0


def efficiency_matrix(config) -> np.ndarray:
    """M of eq. (6): maps normalized rotor thrusts f_hat to [V_z; Omega_dot] (body frame)."""
    f_max = config.mass * config.gravity * config.thrust_to_weight / 4.0
    ixx, iyy, izz = config.inertia
    l_ = config.arm_length / math.sqrt(2.0)
    tt = config.torque_to_thrust
    return np.array(
        [
            [f_max / config.mass] * 4,
            [f_max * l_ / ixx * s for s in (1, 1, -1, -1)],
            [f_max * l_ / iyy * s for s in (1, -1, -1, 1)],
            [tt * f_max / izz * s for s in (-1, 1, -1, 1)],
        ]
    )


def make_params(config) -> ControllerParams:
    f_max = config.mass * config.gravity * config.thrust_to_weight / 4.0
    m_inv = np.linalg.inv(efficiency_matrix(config))
    w = config.omega_max
    return ControllerParams(
        m_inv=jnp.asarray(m_inv, jnp.float32),
        f_max=float(f_max),
        g=float(config.gravity),
        kp=float(config.rate_kp),
        ki=float(config.rate_ki),
        integral_limit=float(config.rate_integral_limit),
        dt=float(config.ctrl_dt),
        alpha_up=float(1.0 - math.exp(-config.ctrl_dt / config.motor_tau_up)),
        alpha_down=float(1.0 - math.exp(-config.ctrl_dt / config.motor_tau_down)),
        tau_up=float(config.motor_tau_up),
        tau_down=float(config.motor_tau_down),
        action_low=jnp.array([config.az_min, -w, -w, -w], jnp.float32),
        action_high=jnp.array([config.az_max, w, w, w], jnp.float32),
        thrust_rate=float(config.thrust_estimation_rate),
        thrust_scale_limits=tuple(float(x) for x in config.thrust_scale_limits),
        yaw_last=config.mixer == "yaw_last",
    )


def hover_state(params: ControllerParams, batch_shape=()) -> ControllerState:
    """Motors already at hover thrust, so a start at rest is in equilibrium."""
    # f_hat = M^-1 [g; 0] gives each rotor's share of m g.
    f_hat = params.m_inv @ jnp.array([params.g, 0.0, 0.0, 0.0], jnp.float32)
    return ControllerState(
        rate_integral=jnp.zeros((*batch_shape, 3), jnp.float32),
        thrust=jnp.broadcast_to(params.f_max * f_hat, (*batch_shape, 4)),
        thrust_scale=jnp.ones(batch_shape, jnp.float32),
    )


def clip_action(params: ControllerParams, action: jax.Array) -> jax.Array:
    return jnp.clip(action, params.action_low, params.action_high)


def normalized_command(
    params: ControllerParams, state: ControllerState, body_rates: jax.Array, action: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """f_hat (clipped to [0, 1]) and the updated rate integral for one quadrotor."""
    chex.assert_shape(action, (4,))
    chex.assert_shape(body_rates, (3,))
    a = clip_action(params, action)
    error = body_rates - a[1:]
    integral = jnp.clip(
        state.rate_integral + error * params.dt, -params.integral_limit, params.integral_limit
    )
    omega_dot = -params.kp * error - params.ki * integral
    v_z = params.g * (a[0] + 1.0)
    if params.thrust_rate > 0:
        v_z = v_z * state.thrust_scale
    if params.yaw_last:
        return yaw_last_mix(params.m_inv, v_z, omega_dot), integral
    f_hat = params.m_inv @ jnp.concatenate([v_z[None], omega_dot])
    return jnp.clip(f_hat, 0.0, 1.0), integral


def yaw_last_mix(m_inv: jax.Array, v_z: jax.Array, omega_dot: jax.Array) -> jax.Array:
    """Rotor commands in [0, 1] from the collective acceleration `v_z` and the angular
    accelerations `omega_dot` (3,): the collective, roll and pitch share clipped, then as much
    of the yaw share as fits every rotor (the same factor for all, so the yaw torque shrinks
    and adds no roll or pitch). Unsaturated, it is M^-1 [v_z; omega_dot]."""
    base = jnp.clip(m_inv[:, :3] @ jnp.concatenate([v_z[None], omega_dot[:2]]), 0.0, 1.0)
    yaw = m_inv[:, 3] * omega_dot[2]
    # Per rotor, the largest factor on its yaw share that keeps it in [0, 1].
    room = jnp.where(yaw > 0, (1.0 - base) / jnp.where(yaw > 0, yaw, 1.0),
                     jnp.where(yaw < 0, -base / jnp.where(yaw < 0, yaw, -1.0), jnp.inf))
    return jnp.clip(base + jnp.clip(jnp.min(room), 0.0, 1.0) * yaw, 0.0, 1.0)


def lag_alphas(params: ControllerParams, tau_scale: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(alpha_up, alpha_down) of motors whose time constants are `tau_scale` times the nominal
    ones: 1 - exp(-dt / (tau scale)). At a scale of exactly 1 the nominal constants are
    returned as they are, so a nominal motor does not pick up float32 rounding."""
    def alpha(nominal, tau):
        recomputed = -jnp.expm1(-params.dt / (tau * tau_scale))
        return jnp.where(tau_scale == 1.0, jnp.float32(nominal), recomputed.astype(jnp.float32))
    return alpha(params.alpha_up, params.tau_up), alpha(params.alpha_down, params.tau_down)


def step(
    params: ControllerParams,
    state: ControllerState,
    body_rates: jax.Array,
    action: jax.Array,
    tau_scale: jax.Array | None = None,
) -> ControllerState:
    """One 200 Hz controller step: new integral and rotor thrusts after the motor lag.
    `tau_scale` (scalar, may be traced): the motors' true time constants over the nominal
    ones (None: nominal)."""
    f_hat, integral = normalized_command(params, state, body_rates, action)
    target = params.f_max * f_hat
    if tau_scale is None:
        up, down = params.alpha_up, params.alpha_down
    else:
        chex.assert_shape(tau_scale, ())
        up, down = lag_alphas(params, jnp.asarray(tau_scale, jnp.float32))
    alpha = jnp.where(target > state.thrust, up, down)
    thrust = state.thrust + alpha * (target - state.thrust)
    return ControllerState(rate_integral=integral, thrust=thrust, thrust_scale=state.thrust_scale)


def estimate_thrust_scale(params: ControllerParams, scale: jax.Array, action: jax.Array,
                          specific_force_z: jax.Array) -> jax.Array:
    """The thrust scale after one control step of the estimator: `scale` plus `thrust_rate`
    dt times the relative gap between the collective acceleration `action` asked for and
    the specific force measured along the body z axis over the step, kept within
    `thrust_scale_limits` (which bound its wind-up while the rotors saturate). One vehicle's."""
    chex.assert_shape(action, (4,))
    wanted = params.g * (clip_action(params, action)[0] + 1.0)
    lo, hi = params.thrust_scale_limits
    new = scale + params.thrust_rate * params.dt * (wanted - specific_force_z) / params.g
    return jnp.clip(new, lo, hi)
