"""DockingEnv: two quadrotors docking in MJX, on Brax's `Env` contract.

`reset(rng) -> State`, `reset_to(rng, b_position) -> State`, `step(state, action) -> State`;
all jit and vmap. Everything carried from step to step lives in `State.pipeline_state`
(a `SimState`), so Brax's `EpisodeWrapper` and `AutoResetWrapper` can drive the env as is.
"""

from __future__ import annotations

import copy
from typing import Any

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct
from mujoco import mjx

from dockjax.sim import config as env_config
from dockjax.sim import controller, geometry, model, reward
from dockjax.sim import dynamics as dynamics_lib
from dockjax.sim.dynamics import Dynamics

OBS_SIZE = 42
ACTION_SIZE = 8

# Failure causes reported in info["failure"] (0: none).
FAIL_NONE, FAIL_TILT, FAIL_CRASH, FAIL_COLLISION, FAIL_JAM, FAIL_NONFINITE = range(6)
FAILURE_NAMES = ("none", "tilt", "crash", "collision", "jam", "nonfinite")


@struct.dataclass
class State:
    """Brax's env state: the fields its wrappers and trainers read and write."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)


# mjx.Data fields that are state, not derived from it in mjx.step (qacc_warmstart seeds the
# solver; the other inputs, ctrl included, are set before each step).
_STATE_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "time")

# Folded into the reset key for the dynamics' own stream (the draw at reset, the gusts and
# the drift), so the sensor-noise stream, the reset key itself, is the same with or without
# randomization.
_DYNAMICS_STREAM = 0x5D1A


def _task_select(predock, if_predock, if_dock):
    """`if_predock()` or `if_dock()`: by Python branch for a Python bool (one task's program),
    else both, selected elementwise (runs of both tasks side by side)."""
    if isinstance(predock, bool):
        return if_predock() if predock else if_dock()
    return jnp.where(predock, if_predock(), if_dock())


@struct.dataclass
class SimState:
    data: mjx.Data
    ctrl: controller.ControllerState  # batch shape (2,): quadrotor A, then B
    step: jax.Array  # int32 control steps taken
    hold: jax.Array  # int32 consecutive steps inside the success region
    jam: jax.Array  # int32 consecutive steps with the tip in contact outside the barrel
    wrench: jax.Array  # (6,) contact wrench of the last step
    key: jax.Array  # PRNG key of the sensor noise
    dynamics: Dynamics  # this episode's true dynamics, fixed from reset on
    action_queue: jax.Array  # (max_latency_steps + 1, 8) the policy's actions, newest first
    gust: jax.Array  # (2, 3) gust velocity on A, B (m/s, world)
    drift: jax.Array  # (3,) offset of A's target from `a_target` (m, world)
    dynamics_key: jax.Array  # PRNG key of the gusts and the drift

    @property
    def noise_scale(self) -> jax.Array:
        """Multiplies the configured sensor noise (0: off)."""
        return self.dynamics.noise_scale

    @property
    def mass_scale(self) -> jax.Array:
        """(2,) true mass and inertia of A, B over the nominal ones the controller assumes."""
        return self.dynamics.mass_scale


def _hashable(value):
    """A config value as a cache key: a section as its sorted items."""
    if isinstance(value, ml_collections.ConfigDict):
        return tuple(sorted((k, _hashable(v)) for k, v in value.items()))
    return value


class DockingEnv:
    """The docking world: quadrotor A hovers with a barrel, quadrotor B docks its tip in it.

    Observation, 42 float32 (`OBS_SIZE`); positions in m, velocities in m/s, world frame
    unless marked; A's block first, then B's:

    ======  =====  =========================================================================
    index   size   value
    ======  =====  =========================================================================
    0-2     3      A's position minus its target `a_target`
    3-5     3      A's linear velocity
    6-14    9      A's rotation matrix (body to world), row-major
    15-17   3      A's body rates (rad/s, body frame)
    18-23   6      contact wrench on A's barrel from B's tip: force (N), then torque (N m)
                   about the barrel mouth
    24-26   3      B's position minus its docked pose (`a_target` - (0, docked_offset, 0))
    27-29   3      B's linear velocity
    30-38   9      B's rotation matrix, row-major
    39-41   3      B's body rates (rad/s, body frame)
    ======  =====  =========================================================================

    With noise on (`config.noise`, or `noise_scale` at reset), Gaussian noise is added to the
    positions (`noise_pos_std`) and linear velocities (`noise_vel_std`) of both blocks;
    `info["clean_obs"]` holds the observation without it.

    Action, 8 float32 (`ACTION_SIZE`): A's [a_z, w_x, w_y, w_z], then B's. a_z is the
    normalized collective acceleration (thrust gives g (a_z + 1); `az_min`..`az_max`, 0 is a
    hover), w the desired body rates in rad/s (|w| <= `omega_max`). Values out of range are
    clipped (`action_low`, `action_high`); a non-finite action ends the episode.

    `metrics` holds the reward terms (r_rot, r_pos, r_guide, r_force, penalty); `info` the
    clean observation, success, failure cause (`FAILURE_NAMES`), steps, truncation, the
    docking geometry (depth, lateral, tilts, contact wrench, penetration) and the true
    dynamics as one vector (`privileged`, `dynamics.PRIVILEGED_LAYOUT`), for a critic only.

    True dynamics (`dynamics.Dynamics`, one per episode, in `pipeline_state.dynamics`): the
    controller and the observation assume the nominal model; the physics flies the true one.
    Per body mass and inertia scales and a centre-of-mass offset (in the MJX model), per
    rotor thrust gains (scaling the actuator gear: thrust and yaw reaction torque alike, with
    no clamp at the nominal maximum thrust), per vehicle motor time-constant scales (the
    controller's lag), an action latency (the action applied is the one `latency` steps old,
    at most `max_latency_steps`; the queue starts full of hover actions, zeros), a
    sensor-noise scale, and wind: each body is pushed by `wind_drag` (wind + gust), wind
    steady, gust an OU process per body (`gust_tau`) from calm air at reset, A's and B's
    correlated by their distance (`gust_length_scale`). A's target drifts by an OU offset
    (`drift_tau`, zero at reset): A's observation, B's docked pose, the goals and the reward
    all move with it; the flight box and the ground do not.
    """

    def __init__(self, config: ml_collections.ConfigDict | None = None):
        cfg = env_config.default_config()
        if config is not None:
            cfg = env_config.merge(cfg, config)  # a partial nested section keeps its defaults
        env_config.validate(cfg)
        self.config = cfg
        self._variants: dict[tuple, DockingEnv] = {}
        self.mj_model = model.build_model(cfg)
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        self._data0 = mjx.make_data(self.mjx_model)
        self.layout = geometry.contact_layout(self.mj_model, self._data0)
        self.ctrl_params = controller.make_params(cfg)
        self.reward_params = reward.make_params(cfg)
        self._a_target = jnp.asarray(cfg.a_target, jnp.float32)
        self._b_target = self._a_target - jnp.array([0.0, cfg.docked_offset, 0.0], jnp.float32)
        # The task: a Python bool here; `with_task_flag` makes it a traced one.
        self._predock = cfg.task == "predock"
        self._b_goal = self._goal(self._predock)
        self._mouth = jnp.asarray(cfg.barrel_mouth, jnp.float32)
        self._tip_end = jnp.asarray(cfg.tip_end, jnp.float32)
        self._start_low = jnp.asarray(cfg.b_start_low, jnp.float32)
        self._start_high = jnp.asarray(cfg.b_start_high, jnp.float32)
        self._gust_ou = dynamics_lib.ou_coefficients(cfg.ctrl_dt, cfg.gust_tau)
        self._drift_ou = dynamics_lib.ou_coefficients(cfg.ctrl_dt, cfg.drift_tau)
        self._gust_inverse_scale = dynamics_lib.inverse_length_scales(cfg.gust_length_scale)
        # How far the drawn dynamics reach toward their ranges' ends: None (all the way) here;
        # `with_severity` makes it a traced number.
        self._severity = None

    def variant(self, **fields) -> DockingEnv:
        """This env with some config fields replaced (e.g. noise=True, task="predock"; a
        section by a partial mapping, randomization={"enabled": True}). Asking twice for the
        same variant returns the same object, so the two share their jitted programs (an env
        is a static argument of them)."""
        cfg = env_config.merge(self.config, fields)
        changed = tuple(sorted((k, _hashable(cfg[k])) for k in fields if cfg[k] != self.config[k]))
        if not changed:
            return self
        if changed not in self._variants:
            self._variants[changed] = DockingEnv(cfg)
        return self._variants[changed]

    def _goal(self, predock) -> jax.Array:
        # B's goal: the docked pose, or in the pre-dock task a hover behind it. Observations
        # stay relative to the docked pose in both, so a policy carries over between stages.
        standoff = jnp.where(predock, self.config.predock_standoff, 0.0)
        return self._b_target - jnp.array([0.0, 1.0, 0.0], jnp.float32) * standoff

    def with_task_flag(self, predock: jax.Array) -> DockingEnv:
        """This env with its task chosen by `predock`, a bool that may be traced: runs side
        by side in one vmapped program can then fly different tasks (ppo.train). Only
        `task` differs from the config's; for use inside a traced function, as the copy is
        not a static argument to jit (it would not hash like its original)."""
        env = copy.copy(self)
        env._predock = jnp.asarray(predock, bool)
        env._b_goal = self._goal(env._predock)
        return env

    def with_severity(self, severity: jax.Array) -> DockingEnv:
        """This env with its randomization ranges shrunk about their nominal points by
        `severity` in [0, 1] (`dynamics.toward_nominal`; traced or not): a curriculum widens
        them over a training. For use inside a traced function, as `with_task_flag`."""
        env = copy.copy(self)
        env._severity = jnp.asarray(severity, jnp.float32)
        return env

    # Brax's Env properties.
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self) -> DockingEnv:
        return self

    @property
    def dt(self) -> float:
        return float(self.config.ctrl_dt)

    @property
    def action_low(self) -> jax.Array:
        return jnp.tile(self.ctrl_params.action_low, 2)

    @property
    def action_high(self) -> jax.Array:
        return jnp.tile(self.ctrl_params.action_high, 2)

    def privileged_normalization(self) -> tuple[np.ndarray, np.ndarray]:
        """(center, scale) that put `info["privileged"]`'s drawn factors in [-1, 1] under this
        config's randomization ranges (`dynamics.privileged_normalization`)."""
        return dynamics_lib.privileged_normalization(self.config.randomization)

    def reset(self, rng: jax.Array) -> State:
        return self.reset_with(rng)

    def reset_with(
        self,
        rng: jax.Array,
        box_scale: jax.Array | float = 1.0,
        noise_scale: jax.Array | float | None = None,
        mass_scale: jax.Array | float = 1.0,
        dynamics: Dynamics | None = None,
    ) -> State:
        """Reset with B drawn from the start box scaled about its centre by `box_scale`;
        the scales are traced, so one jitted sweep can vary them across the batch. The
        other arguments as `reset_to`'s."""
        rng, key = jax.random.split(rng)
        centre = 0.5 * (self._start_low + self._start_high)
        half = 0.5 * (self._start_high - self._start_low) * box_scale
        b_pos = jax.random.uniform(key, (3,), minval=centre - half, maxval=centre + half)
        return self.reset_to(rng, b_pos, noise_scale, mass_scale, dynamics)

    def _reset_dynamics(
        self,
        rng: jax.Array,
        noise_scale: jax.Array | float | None = None,
        mass_scale: jax.Array | float = 1.0,
        dynamics: Dynamics | None = None,
    ) -> Dynamics:
        """The episode's true dynamics, as `reset_to` picks them from its arguments and the
        dynamics key `rng`."""
        if dynamics is not None:
            return dynamics_lib.check(dynamics)
        if not self.config.randomization.enabled:
            if noise_scale is None:
                noise_scale = 1.0 if self.config.noise else 0.0
            return dynamics_lib.nominal(noise_scale, mass_scale)
        drawn = dynamics_lib.sample(rng, self.config.randomization)
        if self._severity is not None:
            drawn = dynamics_lib.toward_nominal(drawn, self._severity)
        drawn = drawn.replace(mass_scale=drawn.mass_scale * jnp.asarray(mass_scale, jnp.float32))
        if noise_scale is not None:
            drawn = drawn.replace(noise_scale=jnp.asarray(noise_scale, jnp.float32))
        return drawn

    def reset_to(
        self,
        rng: jax.Array,
        b_position: jax.Array,
        noise_scale: jax.Array | float | None = None,
        mass_scale: jax.Array | float = 1.0,
        dynamics: Dynamics | None = None,
    ) -> State:
        """Start with B at `b_position` (world); `rng` seeds the sensor noise (and, folded,
        the dynamics' own stream). The true dynamics: `dynamics` as given, if given (both
        scales are then ignored); else, with `config.randomization.enabled`, drawn from its
        ranges, times `mass_scale` on both bodies, and with `noise_scale` in place of the
        drawn one if given; else the nominal model with `noise_scale` (default 1 when the
        config turns noise on, else 0) and `mass_scale` on both bodies' mass and inertia."""
        chex.assert_shape(b_position, (3,))
        draw_key, dyn_key = jax.random.split(jax.random.fold_in(rng, _DYNAMICS_STREAM))
        dyn = self._reset_dynamics(draw_key, noise_scale, mass_scale, dynamics)
        identity = jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32)
        qpos = jnp.concatenate(
            [self._a_target, identity, jnp.asarray(b_position, jnp.float32), identity]
        )
        data = self._data0.replace(qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel))
        ps = SimState(
            data=data,
            ctrl=controller.hover_state(self.ctrl_params, (2,)),
            step=jnp.zeros((), jnp.int32),
            hold=jnp.zeros((), jnp.int32),
            jam=jnp.zeros((), jnp.int32),
            wrench=jnp.zeros(6, jnp.float32),
            key=rng,
            dynamics=dyn,
            action_queue=jnp.zeros((self.config.max_latency_steps + 1, ACTION_SIZE), jnp.float32),
            # Calm air and no drift at the start (A on its target): both processes reach their
            # stationary spread within a few correlation times.
            gust=jnp.zeros((2, 3), jnp.float32),
            drift=jnp.zeros(3, jnp.float32),
            dynamics_key=dyn_key,
        )
        kin = self._kinematics(data.qpos, data.qvel)
        clean = self._observation(kin, ps.wrench, ps.drift)
        obs, key = self._noisy(clean, ps.key, ps.noise_scale)
        ps = ps.replace(key=key)
        zero = jnp.zeros((), jnp.float32)
        metrics = {k: zero for k in ("r_rot", "r_pos", "r_guide", "r_force", "penalty")}
        info = {
            "clean_obs": clean,
            "truncation": zero,
            "success": zero,
            "steps": zero,
            "depth": kin["depth"],
            "lateral": kin["lateral"],
            "contact_wrench": ps.wrench,
            "tilt_a": kin["tilt_a"],
            "tilt_b": kin["tilt_b"],
            "failure": jnp.zeros((), jnp.int32),
            "penetration": zero,
            "privileged": dynamics_lib.privileged(dyn, ps.gust, ps.drift),
        }
        return State(ps, obs, zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        """One 5 ms control step: the controller, `substeps` MJX physics steps, then the
        success and failure rules, the reward and the next observation.

        `action` is one env's (8,) action (vmap for a batch). The returned State has the
        same pytree structure and dtypes as `reset`'s, so a jitted loop over `step` compiles
        once; `metrics` and `info` keys this method does not set (a wrapper's) are carried
        over unchanged. `done` is 1.0 when the episode terminated or was truncated at
        `max_steps`; `info["truncation"]` tells the two apart.
        """
        chex.assert_shape(action, (ACTION_SIZE,))
        c = self.config
        ps: SimState = state.pipeline_state
        action = action.astype(jnp.float32)
        action_ok = jnp.all(jnp.isfinite(action))
        action = jnp.where(jnp.isfinite(action), action, 0.0)
        dyn = ps.dynamics
        with jax.named_scope("dynamics"):
            queue, gust, drift, dyn_key = self._advance_dynamics(ps, action)
            applied = queue[jnp.clip(dyn.latency, 0, c.max_latency_steps)].reshape(2, 4)

        qvel = ps.data.qvel
        rates = jnp.stack([qvel[3:6], qvel[9:12]])  # free-joint angular velocity is local
        # The named scopes label each part's kernels in a profile (bench/profile_ppo.py).
        with jax.named_scope("controller"):
            ctrl = jax.vmap(controller.step, in_axes=(None, 0, 0, 0, 0))(
                self.ctrl_params, ps.ctrl, rates, applied, dyn.motor_tau_scale
            )
        # The wind's push, at each body's centre of mass (MuJoCo's xfrc_applied, world frame),
        # on top of any force the caller keeps in the state's xfrc_applied, which stays as it was.
        push = c.wind_drag * (dyn.wind + gust)
        held = ps.data.xfrc_applied
        data = ps.data.replace(ctrl=ctrl.thrust.reshape(8), xfrc_applied=held.at[1:, :3].add(push))
        with jax.named_scope("physics"):
            mx = self._true_model(dyn)
            data = jax.lax.fori_loop(0, c.substeps, lambda _, d: mjx.step(mx, d), data)
        data = data.replace(xfrc_applied=held)

        state_ok = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        # A blown-up state never reaches an observation: keep the last good one, end there.
        # Only the fields that carry state are restored (the rest is recomputed from them by
        # the next mjx.step): selecting the whole mjx.Data cost 41 KB per env-step by XLA's count.
        data = data.replace(**{f: jnp.where(state_ok, getattr(data, f), getattr(ps.data, f))
                               for f in _STATE_FIELDS})
        ctrl = jax.tree.map(lambda new, old: jnp.where(state_ok, new, old), ctrl, ps.ctrl)

        with jax.named_scope("contact_geometry"):
            kin = self._kinematics(data.qpos, data.qvel)
            summary = geometry.contact_summary(self.layout, data, kin["mouth_world"])
            wrench = jnp.where(state_ok, summary.wrench, 0.0)
        if c.thrust_estimation_rate > 0:
            # Held while the vehicles touch, as a flight stack holds its hover-thrust estimate
            # on the ground: a contact force is not the airframe's to learn.
            free = state_ok & ~(summary.dock_contact | summary.frame_contact)
            ctrl = self._estimate_thrust(ctrl, applied, qvel, kin, free)

        steps = ps.step + 1
        tilt_a, tilt_b = kin["tilt_a"], kin["tilt_b"]
        upright = (tilt_a <= c.success_tilt_deg) & (tilt_b <= c.success_tilt_deg)
        predock = self._predock  # a Python bool (one task) or a traced one (both computed)

        b_goal = self._b_goal + drift  # the goals move with A's drifting target

        def in_predock_region():
            return ((jnp.linalg.norm(kin["pos_b"] - b_goal) <= c.predock_tolerance)
                    & (jnp.linalg.norm(kin["vel_b"]) <= c.predock_max_speed) & upright)

        def in_dock_region():
            return (kin["depth"] >= c.success_depth) & (kin["lateral"] <= c.success_lateral) & upright

        in_region = _task_select(predock, in_predock_region, in_dock_region)
        hold = jnp.where(in_region, ps.hold + 1, 0)
        jam = jnp.where(summary.dock_contact & (kin["depth"] < 0.0), ps.jam + 1, 0)

        pos = jnp.stack([kin["pos_a"], kin["pos_b"]])
        out_of_box = (
            jnp.any(jnp.abs(pos[:, :2]) > c.bounds_xy)
            | jnp.any(pos[:, 2] < c.bounds_z[0])
            | jnp.any(pos[:, 2] > c.bounds_z[1])
            | jnp.any(pos[:, 2] < c.fail_min_z)
        )
        causes = jnp.array(
            [
                (tilt_a > c.fail_tilt_deg) | (tilt_b > c.fail_tilt_deg),
                out_of_box,
                # The pre-dock stage is contact-free flight: any touch of A is a collision.
                summary.frame_contact | (summary.dock_contact & predock),
                jam > c.jam_steps,
                ~(action_ok & state_ok),
            ]
        )
        failed = jnp.any(causes)
        # The most specific cause wins: non-finite, then jam, collision, crash, tilt.
        failure = jnp.where(
            failed, jnp.max(jnp.where(causes, jnp.arange(1, 6), 0)), 0
        ).astype(jnp.int32)
        success = (hold >= c.success_hold_steps) & ~failed
        terminated = failed | success
        truncation = (steps >= c.max_steps) & ~terminated

        with jax.named_scope("reward"):
            terms = reward.terms(
                self.reward_params,
                kin["angle_a"],
                kin["angle_b"],
                kin["pos_a"] - (self._a_target + drift),
                kin["pos_b"] - b_goal,
                kin["depth"],
                kin["lateral"],
                wrench[1],
                summary.dock_contact,
            )
            # The pre-dock task has no barrel to guide into and no contact force to track.
            terms = {**terms, **{k: _task_select(predock, lambda v=terms[k]: jnp.zeros_like(v),
                                                 lambda v=terms[k]: v) for k in ("r_guide", "r_force")}}
            rew = reward.total(self.reward_params, terms, failed, success)

        with jax.named_scope("observation"):
            clean = self._observation(kin, wrench, drift)
            obs, key = self._noisy(clean, ps.key, dyn.noise_scale)
        ps = ps.replace(data=data, ctrl=ctrl, step=steps, hold=hold, jam=jam, wrench=wrench, key=key,
                        action_queue=queue, gust=gust, drift=drift, dynamics_key=dyn_key)
        f32 = lambda x: x.astype(jnp.float32)  # strongly typed, as reset's leaves are
        # Keys a wrapper added (Brax's EvalWrapper adds metrics['reward']) are carried through:
        # a scan over step needs its carry's structure unchanged.
        metrics = {**state.metrics, **terms}
        metrics["penalty"] = f32(jnp.where(failed, self.reward_params.fail_penalty, 0.0))
        info = dict(state.info)
        info.update(
            clean_obs=clean,
            truncation=f32(truncation),
            success=f32(success),
            steps=f32(steps),
            depth=kin["depth"],
            lateral=kin["lateral"],
            contact_wrench=wrench,
            tilt_a=tilt_a,
            tilt_b=tilt_b,
            failure=failure,
            penetration=summary.penetration,
            privileged=dynamics_lib.privileged(dyn, gust, drift),
        )
        return State(ps, obs, rew, f32(terminated | truncation), metrics, info)

    # Helpers.
    def _estimate_thrust(self, ctrl, applied, qvel_before, kin, update):
        """`ctrl` with each vehicle's thrust scale stepped (`controller.estimate_thrust_scale`)
        from the specific force along its body z axis over this step, which is what an
        accelerometer reads: the change of world velocity over dt, gravity added back."""
        dt, g = self.config.ctrl_dt, self.config.gravity
        vel = jnp.stack([kin["vel_a"], kin["vel_b"]])
        before = jnp.stack([qvel_before[0:3], qvel_before[6:9]])
        body_z = jnp.stack([kin["rot_a"][:, 2], kin["rot_b"][:, 2]])
        force = (vel - before) / dt + jnp.array([0.0, 0.0, g], jnp.float32)
        measured = jnp.sum(body_z * force, axis=-1)
        scale = jax.vmap(controller.estimate_thrust_scale, in_axes=(None, 0, 0, 0))(
            self.ctrl_params, ctrl.thrust_scale, applied, measured)
        return ctrl.replace(thrust_scale=jnp.where(update, scale, ctrl.thrust_scale))

    def _advance_dynamics(self, ps: SimState, action: jax.Array):
        """(action queue with `action` pushed in, next gusts, next drift, next dynamics key)."""
        queue = jnp.concatenate([action[None], ps.action_queue[:-1]])
        key, sub = jax.random.split(ps.dynamics_key)
        normal = jax.random.normal(sub, (9,), jnp.float32)  # one draw drives both processes
        kick = normal[:6].reshape(2, 3)
        if self._gust_inverse_scale is not None:
            separation = jnp.linalg.norm(ps.data.qpos[0:3] - ps.data.qpos[7:10])
            common = jax.random.normal(jax.random.fold_in(sub, 1), (3,), jnp.float32)
            kick = dynamics_lib.correlated_kicks(kick, common, separation, self._gust_inverse_scale)
        gust = dynamics_lib.ou_step(ps.gust, kick, ps.dynamics.gust_std, self._gust_ou)
        drift = dynamics_lib.ou_step(ps.drift, normal[6:], ps.dynamics.drift_std, self._drift_ou)
        return queue, gust, drift, key

    def _true_model(self, dyn: Dynamics):
        """The MJX model of this episode's airframes: bodies 1 and 2 are A and B, actuators
        A's four rotors then B's. Nominal factors multiply by 1 and add 0, exactly."""
        m = self.mjx_model
        scale = jnp.ones(m.nbody, jnp.float32).at[1:].set(dyn.mass_scale)
        return m.replace(
            body_mass=m.body_mass * scale,
            body_inertia=m.body_inertia * scale[:, None],
            body_ipos=jnp.asarray(m.body_ipos).at[1:].add(dyn.com_offset),
            actuator_gear=m.actuator_gear * dyn.motor_gain.reshape(-1, 1),
        )

    def _kinematics(self, qpos: jax.Array, qvel: jax.Array) -> dict[str, jax.Array]:
        rot_a = geometry.quat_to_mat(qpos[3:7])
        rot_b = geometry.quat_to_mat(qpos[10:14])
        pos_a, pos_b = qpos[0:3], qpos[7:10]
        tip = pos_b + rot_b @ self._tip_end
        depth, lateral = geometry.depth_and_lateral(pos_a, rot_a, tip, self._mouth)
        return {
            "pos_a": pos_a,
            "pos_b": pos_b,
            "vel_a": qvel[0:3],
            "vel_b": qvel[6:9],
            "rate_a": qvel[3:6],
            "rate_b": qvel[9:12],
            "rot_a": rot_a,
            "rot_b": rot_b,
            "angle_a": geometry.rotation_angle(rot_a),
            "angle_b": geometry.rotation_angle(rot_b),
            "tilt_a": geometry.tilt_deg(rot_a),
            "tilt_b": geometry.tilt_deg(rot_b),
            "tip_world": tip,
            "mouth_world": pos_a + rot_a @ self._mouth,
            "depth": depth,
            "lateral": lateral,
        }

    def _observation(self, kin: dict[str, jax.Array], wrench: jax.Array, drift: jax.Array) -> jax.Array:
        obs = jnp.concatenate(
            [
                kin["pos_a"] - (self._a_target + drift),
                kin["vel_a"],
                kin["rot_a"].reshape(9),
                kin["rate_a"],
                wrench,
                kin["pos_b"] - (self._b_target + drift),
                kin["vel_b"],
                kin["rot_b"].reshape(9),
                kin["rate_b"],
            ]
        ).astype(jnp.float32)
        chex.assert_shape(obs, (OBS_SIZE,))
        return obs

    def _noisy(
        self, clean: jax.Array, key: jax.Array, scale: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        key, sub = jax.random.split(key)
        std = np.zeros(OBS_SIZE, np.float32)
        for base in (0, 24):  # A's block starts at 0, B's at 24
            std[base : base + 3] = self.config.noise_pos_std
            std[base + 3 : base + 6] = self.config.noise_vel_std
        noise = scale * jnp.asarray(std) * jax.random.normal(sub, (OBS_SIZE,))
        return clean + noise, key
