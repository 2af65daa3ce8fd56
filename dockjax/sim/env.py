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
    noise_scale: jax.Array  # multiplies the configured sensor noise (0: off)
    mass_scale: jax.Array  # true mass and inertia over the nominal ones the controller assumes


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
    clean observation, success, failure cause (`FAILURE_NAMES`), steps, truncation and the
    docking geometry (depth, lateral, tilts, contact wrench, penetration).
    """

    def __init__(self, config: ml_collections.ConfigDict | None = None):
        cfg = env_config.default_config()
        if config is not None:
            unknown = sorted(set(config.keys()) - set(cfg.keys()))
            if unknown:
                raise ValueError(f"unknown env config field(s) {unknown}; known: {sorted(cfg)}")
            cfg.update(config)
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

    def variant(self, **fields) -> DockingEnv:
        """This env with some config fields replaced (e.g. noise=True, task="predock"). Asking
        twice for the same variant returns the same object, so the two share their jitted
        programs (an env is a static argument of them)."""
        unknown = sorted(set(fields) - set(self.config.keys()))
        if unknown:
            raise ValueError(f"unknown env config field(s) {unknown}; known: {sorted(self.config)}")
        changed = tuple(sorted((k, v) for k, v in fields.items() if self.config[k] != v))
        if not changed:
            return self
        if changed not in self._variants:
            cfg = self.config.copy_and_resolve_references()
            cfg.update(dict(changed))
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

    def reset(self, rng: jax.Array) -> State:
        return self.reset_with(rng)

    def reset_with(
        self,
        rng: jax.Array,
        box_scale: jax.Array | float = 1.0,
        noise_scale: jax.Array | float | None = None,
        mass_scale: jax.Array | float = 1.0,
    ) -> State:
        """Reset with B drawn from the start box scaled about its centre by `box_scale`;
        the scales are traced, so one jitted sweep can vary them across the batch."""
        rng, key = jax.random.split(rng)
        centre = 0.5 * (self._start_low + self._start_high)
        half = 0.5 * (self._start_high - self._start_low) * box_scale
        b_pos = jax.random.uniform(key, (3,), minval=centre - half, maxval=centre + half)
        return self.reset_to(rng, b_pos, noise_scale, mass_scale)

    def reset_to(
        self,
        rng: jax.Array,
        b_position: jax.Array,
        noise_scale: jax.Array | float | None = None,
        mass_scale: jax.Array | float = 1.0,
    ) -> State:
        """Start with B at `b_position` (world). `noise_scale` defaults to 1 when the config
        turns noise on, else 0; `mass_scale` scales both bodies' true mass and inertia."""
        chex.assert_shape(b_position, (3,))
        if noise_scale is None:
            noise_scale = 1.0 if self.config.noise else 0.0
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
            noise_scale=jnp.asarray(noise_scale, jnp.float32),
            mass_scale=jnp.asarray(mass_scale, jnp.float32),
        )
        kin = self._kinematics(data.qpos, data.qvel)
        clean = self._observation(kin, ps.wrench)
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
        action = jnp.where(jnp.isfinite(action), action, 0.0).reshape(2, 4)

        qvel = ps.data.qvel
        rates = jnp.stack([qvel[3:6], qvel[9:12]])  # free-joint angular velocity is local
        # The named scopes label each part's kernels in a profile (bench/profile_ppo.py).
        with jax.named_scope("controller"):
            ctrl = jax.vmap(controller.step, in_axes=(None, 0, 0, 0))(
                self.ctrl_params, ps.ctrl, rates, action
            )
        data = ps.data.replace(ctrl=ctrl.thrust.reshape(8))
        with jax.named_scope("physics"):
            mx = self._scaled_model(ps.mass_scale)
            data = jax.lax.fori_loop(0, c.substeps, lambda _, d: mjx.step(mx, d), data)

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

        steps = ps.step + 1
        tilt_a, tilt_b = kin["tilt_a"], kin["tilt_b"]
        upright = (tilt_a <= c.success_tilt_deg) & (tilt_b <= c.success_tilt_deg)
        predock = self._predock  # a Python bool (one task) or a traced one (both computed)

        def in_predock_region():
            return ((jnp.linalg.norm(kin["pos_b"] - self._b_goal) <= c.predock_tolerance)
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
                kin["pos_a"] - self._a_target,
                kin["pos_b"] - self._b_goal,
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
            clean = self._observation(kin, wrench)
            obs, key = self._noisy(clean, ps.key, ps.noise_scale)
        ps = ps.replace(data=data, ctrl=ctrl, step=steps, hold=hold, jam=jam, wrench=wrench, key=key)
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
        )
        return State(ps, obs, rew, f32(terminated | truncation), metrics, info)

    # Helpers.
    def _scaled_model(self, mass_scale: jax.Array):
        m = self.mjx_model
        scale = jnp.ones(m.nbody).at[1:].set(mass_scale)
        return m.replace(body_mass=m.body_mass * scale, body_inertia=m.body_inertia * scale[:, None])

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

    def _observation(self, kin: dict[str, jax.Array], wrench: jax.Array) -> jax.Array:
        obs = jnp.concatenate(
            [
                kin["pos_a"] - self._a_target,
                kin["vel_a"],
                kin["rot_a"].reshape(9),
                kin["rate_a"],
                wrench,
                kin["pos_b"] - self._b_target,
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
