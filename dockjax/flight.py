"""Cascaded flight control: position PD -> desired tilt and thrust -> attitude PD -> body
rates, emitting the thrust-omega action [a_z, w_x, w_y, w_z] of SPEC §2 (gains SPEC §6).

The expert flies both quadrotors with it; tests use it to hold poses while they probe the
contact physics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import struct


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.pos_kp = (4.5, 3.5, 6.4)  # [R]
    c.pos_kd = (4.5, 3.5, 2.0)  # [R]
    c.att_kp = (2.5, 2.5, 6.0)  # [R]
    c.att_kd = (1.7, 0.7, 0.0)  # [R]
    c.max_tilt_deg = 25.0  # [D] cap on the commanded tilt, below the env's 30 degree failure
    c.min_collective_g = 0.2  # [D] floor of the commanded vertical acceleration, in g
    return c


@struct.dataclass
class FlightParams:
    pos_kp: jax.Array
    pos_kd: jax.Array
    att_kp: jax.Array
    att_kd: jax.Array
    gravity: float
    mass: float
    tan_max_tilt: float
    min_collective: float
    action_low: jax.Array
    action_high: jax.Array


def make_params(config: ml_collections.ConfigDict, env_config) -> FlightParams:
    w = env_config.omega_max
    return FlightParams(
        pos_kp=jnp.asarray(config.pos_kp, jnp.float32),
        pos_kd=jnp.asarray(config.pos_kd, jnp.float32),
        att_kp=jnp.asarray(config.att_kp, jnp.float32),
        att_kd=jnp.asarray(config.att_kd, jnp.float32),
        gravity=float(env_config.gravity),
        mass=float(env_config.mass),
        tan_max_tilt=float(jnp.tan(jnp.radians(config.max_tilt_deg))),
        min_collective=float(config.min_collective_g * env_config.gravity),
        action_low=jnp.array([env_config.az_min, -w, -w, -w], jnp.float32),
        action_high=jnp.array([env_config.az_max, w, w, w], jnp.float32),
    )


def _vee(m: jax.Array) -> jax.Array:
    return jnp.array([m[2, 1], m[0, 2], m[1, 0]])


def action(
    p: FlightParams,
    pos: jax.Array,
    vel: jax.Array,
    rot: jax.Array,
    rates: jax.Array,
    target_pos: jax.Array,
    target_vel: jax.Array,
    force: jax.Array | None = None,
) -> jax.Array:
    """Thrust-omega action for one quadrotor; `force` (N, world) is a feed-forward push."""
    acc = p.pos_kp * (target_pos - pos) + p.pos_kd * (target_vel - vel)
    if force is not None:
        acc = acc + force / p.mass
    # Cap the horizontal demand so the commanded tilt stays below max_tilt.
    # Never ask for less than a floor of upward thrust: the attitude loop needs some.
    acc_z = jnp.maximum(acc[2] + p.gravity, p.min_collective)
    horiz = acc[:2]
    limit = p.tan_max_tilt * acc_z
    horiz = horiz * jnp.minimum(1.0, limit / (jnp.linalg.norm(horiz) + 1e-9))
    acc_d = jnp.concatenate([horiz, acc_z[None]])
    z_d = acc_d / jnp.linalg.norm(acc_d)
    y_d = jnp.cross(z_d, jnp.array([1.0, 0.0, 0.0]))
    y_d = y_d / jnp.linalg.norm(y_d)
    x_d = jnp.cross(y_d, z_d)
    rot_d = jnp.stack([x_d, y_d, z_d], axis=1)
    e_rot = 0.5 * _vee(rot_d.T @ rot - rot.T @ rot_d)
    omega = -p.att_kp * e_rot - p.att_kd * rates
    a_z = jnp.dot(acc_d, rot[:, 2]) / p.gravity - 1.0
    out = jnp.concatenate([a_z[None], omega])
    return jnp.clip(out, p.action_low, p.action_high)
