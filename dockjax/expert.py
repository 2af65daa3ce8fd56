"""The rule-based docking expert (paper §3.1, Fig. 2; SPEC §6) as a vectorized policy.

A hovers at its target. B's goal slides along y toward the docked pose (fast, then slow
near the guide) with x and z held at the docked pose's. When the tip touches A's device:
inside the recess, y switches to hybrid force/position control (eq. 8) while x and z stay
position-controlled; outside it (rim, jam), B backs off until the contact is gone, then
approaches again. Phases switch with `jnp.where`, so thousands of experts run in one jit.
The expert sees what any policy sees: the (possibly noisy) observation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import struct

from dockjax import flight
from dockjax.sim import geometry

APPROACH, INSERT, BACK_OFF = 0, 1, 2


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.flight = flight.default_config()
    c.approach_speed = 0.25  # m/s, B's goal speed far from A [D]
    c.slow_speed = 0.05  # m/s near the guide [P]
    c.slow_margin = 0.05  # m short of the guide where the slow approach starts [D]
    c.force_target = 1.0  # f_d (N) [R]
    c.force_ki = 0.5  # K_fi [R]
    c.force_integral_limit = 10.0  # [D] clamp of the force integral (N s)
    c.backoff_speed = 0.3  # m/s [R]
    c.backoff_min_steps = 40  # [D] keep backing off this long after the contact is gone
    c.contact_threshold = 0.05  # N: a contact force above this counts as contact [D]
    return c


def validate(c: ml_collections.ConfigDict) -> None:
    for name in ("approach_speed", "slow_speed", "backoff_speed", "force_ki",
                 "force_integral_limit", "contact_threshold"):
        v = c[name]
        if not (isinstance(v, int | float) and v > 0):
            raise ValueError(f"expert.{name} = {v!r}: must be a number > 0")
    if not c.slow_speed <= c.approach_speed:
        raise ValueError(f"expert.slow_speed = {c.slow_speed!r}: must be <= expert.approach_speed "
                         f"= {c.approach_speed!r}")
    for name in ("slow_margin", "force_target"):
        if not (isinstance(c[name], int | float) and c[name] >= 0):
            raise ValueError(f"expert.{name} = {c[name]!r}: must be a number >= 0")
    if not (isinstance(c.backoff_min_steps, int) and c.backoff_min_steps >= 0):
        raise ValueError(f"expert.backoff_min_steps = {c.backoff_min_steps!r}: must be an int >= 0")


@struct.dataclass
class ExpertParams:
    flight: flight.FlightParams
    a_target: jax.Array
    b_target: jax.Array
    mouth: jax.Array
    tip_end: jax.Array
    barrel_radius: float
    guide_length: float
    dt: float
    approach_speed: float
    slow_speed: float
    slow_margin: float
    force_target: float
    force_ki: float
    force_integral_limit: float
    backoff_speed: float
    backoff_min_steps: int
    contact_threshold: float


@struct.dataclass
class ExpertCarry:
    phase: jax.Array  # int32
    goal_y: jax.Array  # B's goal on the docking axis (world y)
    force_integral: jax.Array  # integral of (f_c - f_d) dt
    clear_steps: jax.Array  # int32 steps without contact during a back-off
    backoffs: jax.Array  # int32 number of back-offs so far (for analysis)


def make_params(config: ml_collections.ConfigDict, env) -> ExpertParams:
    validate(config)
    ec = env.config
    a = jnp.asarray(ec.a_target, jnp.float32)
    return ExpertParams(
        flight=flight.make_params(config.flight, ec),
        a_target=a,
        b_target=a - jnp.array([0.0, ec.docked_offset, 0.0], jnp.float32),
        mouth=jnp.asarray(ec.barrel_mouth, jnp.float32),
        tip_end=jnp.asarray(ec.tip_end, jnp.float32),
        barrel_radius=float(ec.barrel_radius),
        guide_length=float(ec.guide_length),
        dt=float(ec.ctrl_dt),
        approach_speed=float(config.approach_speed),
        slow_speed=float(config.slow_speed),
        slow_margin=float(config.slow_margin),
        force_target=float(config.force_target),
        force_ki=float(config.force_ki),
        force_integral_limit=float(config.force_integral_limit),
        backoff_speed=float(config.backoff_speed),
        backoff_min_steps=int(config.backoff_min_steps),
        contact_threshold=float(config.contact_threshold),
    )


def init_carry(params: ExpertParams, env_state) -> ExpertCarry:
    """Carry for one env at its reset state: the goal starts where B is."""
    obs = env_state.obs
    return ExpertCarry(
        phase=jnp.zeros((), jnp.int32),
        goal_y=obs[25] + params.b_target[1],
        force_integral=jnp.zeros((), jnp.float32),
        clear_steps=jnp.zeros((), jnp.int32),
        backoffs=jnp.zeros((), jnp.int32),
    )


def policy(params: ExpertParams, carry: ExpertCarry, env_state, key: jax.Array):
    """DESIGN.md's policy shape: (params, carry, env_state, key) -> (action, carry)."""
    del key
    p = params
    obs = env_state.obs
    pos_a, vel_a = obs[0:3] + p.a_target, obs[3:6]
    rot_a, rate_a = obs[6:15].reshape(3, 3), obs[15:18]
    force = obs[18:21]
    pos_b, vel_b = obs[24:27] + p.b_target, obs[27:30]
    rot_b, rate_b = obs[30:39].reshape(3, 3), obs[39:42]
    tip = pos_b + rot_b @ p.tip_end
    depth, lateral = geometry.depth_and_lateral(pos_a, rot_a, tip, p.mouth)

    touching = jnp.linalg.norm(force) > p.contact_threshold
    in_recess = (depth > 0.0) & (lateral < p.barrel_radius)

    # Phase transitions, decided on this step's observation.
    phase = carry.phase
    start_insert = touching & in_recess & (phase != BACK_OFF)
    start_backoff = touching & ~in_recess & (phase != BACK_OFF)
    clear = jnp.where((phase == BACK_OFF) & ~touching, carry.clear_steps + 1, 0)
    end_backoff = (phase == BACK_OFF) & (clear > p.backoff_min_steps)
    # Leaving the recess during insertion (bounced out) returns to the approach.
    end_insert = (phase == INSERT) & (depth <= 0.0)
    phase = jnp.where(start_insert, INSERT, phase)
    phase = jnp.where(start_backoff, BACK_OFF, phase)
    phase = jnp.where(end_backoff | end_insert, APPROACH, phase)
    entered = (phase != carry.phase)

    # Goal along y. Approach: fast until the goal's tip would be slow_margin short of the
    # guide, then slow; capped at the docked pose. Back-off: retreat from where B is.
    goal_depth = depth + (carry.goal_y - pos_b[1])
    speed = jnp.where(goal_depth < -(p.guide_length + p.slow_margin), p.approach_speed,
                      p.slow_speed)
    goal_y = jnp.where(entered, pos_b[1], carry.goal_y)
    approach_y = jnp.minimum(goal_y + speed * p.dt, p.b_target[1])
    goal_y = jnp.where(phase == APPROACH, approach_y, goal_y)
    goal_y = jnp.where(phase == BACK_OFF, goal_y - p.backoff_speed * p.dt, goal_y)
    goal_vy = jnp.where(phase == APPROACH, jnp.where(approach_y < p.b_target[1], speed, 0.0),
                        jnp.where(phase == BACK_OFF, -p.backoff_speed, 0.0))

    # Eq. (8) on y while inserting: F_e = f_d - K_fi * integral(f_c - f_d).
    integral = jnp.where(phase == INSERT, carry.force_integral, 0.0)
    integral = jnp.clip(integral + jnp.where(phase == INSERT, (force[1] - p.force_target) * p.dt,
                                             0.0),
                        -p.force_integral_limit, p.force_integral_limit)
    push = jnp.where(phase == INSERT, p.force_target - p.force_ki * integral, 0.0)

    target_b = jnp.array([p.b_target[0], goal_y, p.b_target[2]])
    # In force control, y has no position term: its goal is B's own y, velocity damped.
    target_b = target_b.at[1].set(jnp.where(phase == INSERT, pos_b[1], goal_y))
    target_vb = jnp.array([0.0, goal_vy, 0.0])
    act_a = flight.action(p.flight, pos_a, vel_a, rot_a, rate_a, p.a_target, jnp.zeros(3))
    act_b = flight.action(p.flight, pos_b, vel_b, rot_b, rate_b, target_b, target_vb,
                          jnp.array([0.0, push, 0.0]))
    new = ExpertCarry(
        phase=phase.astype(jnp.int32),
        goal_y=goal_y,
        force_integral=integral,
        clear_steps=clear.astype(jnp.int32),
        backoffs=carry.backoffs + start_backoff.astype(jnp.int32),
    )
    return jnp.concatenate([act_a, act_b]), new
