"""The docking reward of eqs. (12)-(16) with Table 1's weights, term by term."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RewardParams:
    dt: float
    alpha_rot: float
    alpha_pos: float
    alpha_guide: float
    alpha_force: float
    r_max: float
    r_min: float
    guide_length: float
    barrel_depth: float
    barrel_radius: float
    force_target: float
    fail_penalty: float


def make_params(config) -> RewardParams:
    return RewardParams(
        dt=float(config.ctrl_dt),
        alpha_rot=float(config.alpha_rot),
        alpha_pos=float(config.alpha_pos),
        alpha_guide=float(config.alpha_guide),
        alpha_force=float(config.alpha_force),
        r_max=float(config.guide_r_max),
        r_min=float(config.guide_r_min),
        guide_length=float(config.guide_length),
        barrel_depth=float(config.barrel_depth),
        barrel_radius=float(config.barrel_radius),
        force_target=float(config.force_target),
        fail_penalty=float(config.fail_penalty),
    )


def terms(
    p: RewardParams,
    angle_a: jax.Array,
    angle_b: jax.Array,
    pos_err_a: jax.Array,
    pos_err_b: jax.Array,
    depth: jax.Array,
    lateral: jax.Array,
    force_y: jax.Array,
    in_contact: jax.Array,
) -> dict[str, jax.Array]:
    """The four unweighted terms r_R, r_P, r_E, r_F."""
    r_rot = -angle_a - angle_b
    r_pos = -(jnp.linalg.norm(pos_err_a) + jnp.linalg.norm(pos_err_b))
    in_guide = (depth >= -p.guide_length) & (lateral <= p.barrel_radius)
    progress = jnp.clip((depth + p.guide_length) / (p.barrel_depth + p.guide_length), 0.0, 1.0)
    r_guide = jnp.where(in_guide, p.r_min + (p.r_max - p.r_min) * progress, 0.0)
    r_force = jnp.where(in_contact, -jnp.abs(force_y - p.force_target), 0.0)
    return {"r_rot": r_rot, "r_pos": r_pos, "r_guide": r_guide, "r_force": r_force}


def total(p: RewardParams, t: dict[str, jax.Array], failed: jax.Array) -> jax.Array:
    """Eq. (16) plus the failure penalty, which is not scaled by dt."""
    shaped = (
        p.alpha_rot * t["r_rot"]
        + p.alpha_pos * t["r_pos"]
        + p.alpha_guide * t["r_guide"]
        + p.alpha_force * t["r_force"]
    ) * p.dt
    return shaped + jnp.where(failed, p.fail_penalty, 0.0)
