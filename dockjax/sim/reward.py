"""The docking reward of eqs. (12)-(16) with Table 1's weights, term by term."""

from __future__ import annotations

import math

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
    force_error_cap: float  # inf: uncapped, as eq. (15)
    success_bonus: float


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
        force_error_cap=math.inf if config.force_error_cap is None else float(config.force_error_cap),
        success_bonus=float(config.success_bonus),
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
    # Capped: one impact step can give |f_y - f_yd| above 1000 N, a single step's reward worth
    # a whole docked episode.
    force_error = jnp.minimum(jnp.abs(force_y - p.force_target), p.force_error_cap)
    r_force = jnp.where(in_contact, -force_error, 0.0)
    return {"r_rot": r_rot, "r_pos": r_pos, "r_guide": r_guide, "r_force": r_force}


def total(p: RewardParams, t: dict[str, jax.Array], failed: jax.Array,
          success: jax.Array | bool = False) -> jax.Array:
    """Eq. (16), plus the failure penalty and the success bonus, which are not scaled by dt."""
    shaped = (
        p.alpha_rot * t["r_rot"]
        + p.alpha_pos * t["r_pos"]
        + p.alpha_guide * t["r_guide"]
        + p.alpha_force * t["r_force"]
    ) * p.dt
    return shaped + jnp.where(failed, p.fail_penalty, 0.0) + jnp.where(success, p.success_bonus, 0.0)


def step_bounds(p: RewardParams, max_distance: float) -> tuple[float, float]:
    """Lowest and highest shaped reward of one step (eq. 16, no penalty or bonus), for bodies
    at most `max_distance` from their targets: tilts are at most pi, r_E at most r_max, r_F at
    least -force_error_cap (-inf when uncapped)."""
    low = -(2 * math.pi * p.alpha_rot + 2 * max_distance * p.alpha_pos
            + p.force_error_cap * p.alpha_force) + min(p.r_min, 0.0) * p.alpha_guide
    high = max(p.r_max, p.r_min, 0.0) * p.alpha_guide
    return low * p.dt, high * p.dt


def return_bounds(p: RewardParams, max_distance: float, gamma: float) -> tuple[float, float]:
    """Bounds of any discounted return sum_t gamma^t r_t of an episode, the failure penalty or
    the success bonus (at most one of them, at its last step) included.

    A return of T steps at the per-step bound r with an end term E is
    r (1 - gamma^T) / (1 - gamma) + gamma^(T-1) E = R + gamma^(T-1) (E - gamma R), R = r / (1 - gamma):
    its extreme lies at T -> inf (R) or at T = 1 (r + E), whichever is further out."""
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma = {gamma!r}: must be in [0, 1)")
    r_lo, r_hi = step_bounds(p, max_distance)
    lo = min(r_lo / (1 - gamma), r_lo + min(p.fail_penalty, 0.0))
    hi = max(r_hi / (1 - gamma), r_hi + max(p.success_bonus, 0.0))
    return float(lo), float(hi)
