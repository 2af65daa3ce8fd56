"""The docking world on the MuJoCo C engine, stepped from numpy: a second simulator for a
policy trained in MJX.

It mirrors `DockingEnv` on the same MJCF (`model.build_model`): the 200 Hz thrust-omega
controller with its integral clamp and motor lag, the physics substeps, the observation, the
sensor noise (the very stream the MJX env draws from the same reset key, so a comparison is
paired episode by episode), the contact wrench, and the success and failure rules. What
differs is the engine: MuJoCo's C collision and solver in float64, where MJX runs its JAX
port in float32. Episodes run side by side in lockstep so that a policy is called once per
control step on the whole batch; an episode that has ended is frozen.
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from flax import struct

from dockjax.sim import config as env_config
from dockjax.sim import controller, geometry, model
from dockjax.sim.env import ACTION_SIZE, OBS_SIZE

_STATE = ("qpos", "qvel", "act", "qacc_warmstart")


@struct.dataclass
class Outcomes:
    """Per-episode results, the fields of `dockjax.evaluate.outcomes` (numpy, (N,))."""

    success: np.ndarray
    steps: np.ndarray
    failure: np.ndarray
    timeout: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {"success": self.success, "steps": self.steps, "failure": self.failure,
                "timeout": self.timeout}


def unmirrored(config) -> str | None:
    """Why the host simulator cannot fly the env `config` (the field, what it mirrors, the
    remedy), or None when it can."""
    if config.task != "dock":
        return f"config.task = {config.task!r}: the host simulator mirrors the docking task only"
    if config.thrust_estimation_rate:
        return (f"config.thrust_estimation_rate = {config.thrust_estimation_rate!r}: the host "
                "simulator mirrors the paper's controller only; set it to 0")
    if config.mixer != env_config.PAPER_MIXER:
        return (f"config.mixer = {config.mixer!r}: the host simulator mirrors the paper's mixer "
                f"only; set it to {env_config.PAPER_MIXER!r}")
    return None


def make_config(overrides: dict | None = None) -> ml_collections.ConfigDict:
    cfg = env_config.default_config()
    cfg.update(overrides or {})
    env_config.validate(cfg)
    why = unmirrored(cfg)
    if why:
        raise ValueError(why)
    return cfg


def mjx_starts(config, seed: int, n: int, block: int = 0, blocks: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(B's start positions (n, 3), noise keys (n, 2)) of the episodes that
    `dockjax.evaluate.sweep(..., episodes=n, seed=seed)` plays under its condition number
    `block` of `blocks`: the same draws as `DockingEnv.reset_with` from its share of
    `jax.random.split(PRNGKey(seed), n * blocks)`."""
    low = jnp.asarray(config.b_start_low, jnp.float32)
    high = jnp.asarray(config.b_start_high, jnp.float32)

    def one(rng):
        rng, key = jax.random.split(rng)
        centre, half = 0.5 * (low + high), 0.5 * (high - low) * 1.0
        return jax.random.uniform(key, (3,), minval=centre - half, maxval=centre + half), rng

    if not 0 <= block < blocks:
        raise ValueError(f"block {block} of {blocks}: need 0 <= block < blocks")
    keys = jax.random.split(jax.random.PRNGKey(seed), n * blocks)[block * n:(block + 1) * n]
    b_pos, keys = jax.jit(jax.vmap(one))(keys)
    return np.asarray(b_pos), np.asarray(keys)


@functools.partial(jax.jit, static_argnums=(2,))
def _noise(keys, scale, std_tuple):
    """The env's `_noisy` draw for a batch of keys: (next keys, noise (n, 42))."""
    std = jnp.asarray(np.asarray(std_tuple, np.float32))

    def one(key):
        key, sub = jax.random.split(key)
        return key, scale * std * jax.random.normal(sub, (OBS_SIZE,))

    return jax.vmap(one)(keys)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3), normalised first as MJX's is."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def kinematics(config, qpos: np.ndarray, qvel: np.ndarray) -> dict[str, np.ndarray]:
    """`DockingEnv._kinematics` for a batch: (n, 14) qpos and (n, 12) qvel of the two free
    joints -> positions, rotations, tilts, insertion depth and lateral offset, per episode."""
    mouth = np.asarray(config.barrel_mouth, np.float64)
    rot_a, rot_b = quat_to_mat(qpos[:, 3:7]), quat_to_mat(qpos[:, 10:14])
    pos_a, pos_b = qpos[:, 0:3], qpos[:, 7:10]
    tip = pos_b + rot_b @ np.asarray(config.tip_end, np.float64)
    q = np.einsum("nji,nj->ni", rot_a, tip - pos_a) - mouth  # tip in A's frame, from the mouth
    tilt = lambda rot: np.degrees(np.arccos(np.clip(rot[:, 2, 2], -1.0, 1.0)))
    return {"pos_a": pos_a, "pos_b": pos_b, "vel_a": qvel[:, 0:3], "vel_b": qvel[:, 6:9],
            "rate_a": qvel[:, 3:6], "rate_b": qvel[:, 9:12], "rot_a": rot_a, "rot_b": rot_b,
            "tilt_a": tilt(rot_a), "tilt_b": tilt(rot_b), "mouth_world": pos_a + rot_a @ mouth,
            "depth": q[:, 1], "lateral": np.sqrt(q[:, 0] ** 2 + q[:, 2] ** 2 + 1e-12)}


def observation(config, kin: dict[str, np.ndarray], wrench: np.ndarray) -> np.ndarray:
    """The clean 42-d observation of each episode, float32, in `DockingEnv._observation`'s
    layout: positions relative to A's target and B's docked pose."""
    a_target = np.asarray(config.a_target, np.float64)
    b_target = a_target - np.array([0.0, config.docked_offset, 0.0])
    n = wrench.shape[0]
    obs = np.concatenate([kin["pos_a"] - a_target, kin["vel_a"], kin["rot_a"].reshape(n, 9),
                          kin["rate_a"], wrench, kin["pos_b"] - b_target, kin["vel_b"],
                          kin["rot_b"].reshape(n, 9), kin["rate_b"]], axis=1).astype(np.float32)
    chex.assert_shape(obs, (n, OBS_SIZE))
    return obs


def contact_summary(d: mujoco.MjData, role: np.ndarray, on_a: np.ndarray, mouth_world: np.ndarray):
    """(wrench (6,), dock contact, frame contact) of one MjData: `geometry.contact_summary`
    on the C engine's contact list, the pyramidal cone's four rows decoded the same way."""
    wrench = np.zeros(6)
    if d.ncon == 0:
        return wrench, False, False
    c = d.contact
    r, dim, active = role[c.geom], c.dim, c.dist < 0.0
    dock = (dim == 3) & (((r[:, 0] == geometry.ROLE_TIP) & (r[:, 1] == geometry.ROLE_DOCK))
                         | ((r[:, 1] == geometry.ROLE_TIP) & (r[:, 0] == geometry.ROLE_DOCK)))
    idx = np.nonzero(dock & (c.efc_address >= 0))[0]
    if idx.size:
        rows = d.efc_force[c.efc_address[idx, None] + np.arange(4)[None, :]]
        mu = c.friction[idx]
        f_local = np.stack([rows.sum(-1), (rows[:, 0] - rows[:, 1]) * mu[:, 0],
                            (rows[:, 2] - rows[:, 3]) * mu[:, 1]], -1)
        f_world = np.einsum("ck,ckj->cj", f_local, c.frame[idx].reshape(-1, 3, 3))  # on geom2
        f_on_a = f_world * np.where(on_a[c.geom[idx, 1]], 1.0, -1.0)[:, None]
        torque = np.cross(c.pos[idx] - mouth_world, f_on_a)
        wrench = np.concatenate([f_on_a.sum(0), torque.sum(0)])
    frame = (dim == 1) & ((r[:, 0] >= geometry.ROLE_FRAME_A) | (r[:, 1] >= geometry.ROLE_FRAME_A))
    return wrench, bool(np.any(dock & active)), bool(np.any(frame & active))


def rules(config, kin: dict, dock: np.ndarray, frame: np.ndarray, finite: np.ndarray,
          step: np.ndarray, hold: np.ndarray, jam: np.ndarray) -> dict[str, np.ndarray]:
    """`DockingEnv.step`'s success and failure rules for a batch, after one control step:
    the counters carried in (`step`, `hold`, `jam`) and the step's kinematics and contacts
    -> the counters carried out, `failed` with its `failure` code, `success`, `truncation`."""
    c = config
    steps = step + 1
    upright = (kin["tilt_a"] <= c.success_tilt_deg) & (kin["tilt_b"] <= c.success_tilt_deg)
    region = (kin["depth"] >= c.success_depth) & (kin["lateral"] <= c.success_lateral) & upright
    hold = np.where(region, hold + 1, 0)
    jam = np.where(dock & (kin["depth"] < 0.0), jam + 1, 0)
    pos = np.stack([kin["pos_a"], kin["pos_b"]], 1)
    out_of_box = (np.any(np.abs(pos[..., :2]) > c.bounds_xy, axis=(1, 2))
                  | np.any(pos[..., 2] < c.bounds_z[0], 1) | np.any(pos[..., 2] > c.bounds_z[1], 1)
                  | np.any(pos[..., 2] < c.fail_min_z, 1))
    causes = np.stack([(kin["tilt_a"] > c.fail_tilt_deg) | (kin["tilt_b"] > c.fail_tilt_deg),
                       out_of_box, frame, jam > c.jam_steps, ~finite], 1)
    failed = causes.any(1)
    # The most specific cause wins, as in the env: the highest code among those that hold.
    failure = np.where(failed, np.max(np.where(causes, np.arange(1, 6), 0), 1), 0)
    success = (hold >= c.success_hold_steps) & ~failed
    truncation = (steps >= c.max_steps) & ~(failed | success)
    return {"steps": steps, "hold": hold, "jam": jam, "failed": failed, "failure": failure,
            "success": success, "truncation": truncation}


class HostSim:
    """`n` docking episodes on the MuJoCo C engine. `reset` then `step` until `live` is all
    False; `outcomes()` then holds what `dockjax.evaluate.outcomes` reports for MJX."""

    def __init__(self, config, n: int):
        self.config, self.n = config, int(n)
        self.model = model.build_model(config)
        self.datas = [mujoco.MjData(self.model) for _ in range(self.n)]
        self.role, self.on_a = geometry.geom_roles(self.model)
        f_max = config.mass * config.gravity * config.thrust_to_weight / 4.0
        self._m_inv = np.linalg.inv(controller.efficiency_matrix(config))
        self._f_max = f_max
        self._alpha = (1.0 - math.exp(-config.ctrl_dt / config.motor_tau_up),
                       1.0 - math.exp(-config.ctrl_dt / config.motor_tau_down))
        w = config.omega_max
        self.action_low = np.array([config.az_min, -w, -w, -w], np.float64)
        self.action_high = np.array([config.az_max, w, w, w], np.float64)
        std = np.zeros(OBS_SIZE, np.float32)
        for base in (0, 24):  # A's block starts at 0, B's at 24
            std[base:base + 3], std[base + 3:base + 6] = config.noise_pos_std, config.noise_vel_std
        self._std = tuple(float(x) for x in std)

    def reset(self, b_positions: np.ndarray, noise_keys: np.ndarray, noise_scale: float) -> np.ndarray:
        """Start each episode with B at its row of `b_positions`, at rest, motors at hover;
        returns the first (noisy) observations (n, 42)."""
        chex.assert_shape(b_positions, (self.n, 3))
        ident = np.array([1.0, 0.0, 0.0, 0.0])
        a = np.asarray(self.config.a_target, np.float32).astype(np.float64)
        for d, b in zip(self.datas, np.asarray(b_positions, np.float32), strict=True):
            mujoco.mj_resetData(self.model, d)
            d.qpos[:] = np.concatenate([a, ident, b.astype(np.float64), ident])
            d.qvel[:] = 0.0
        self.qpos = np.stack([d.qpos.copy() for d in self.datas])
        self.qvel = np.zeros((self.n, self.model.nv))
        self.integral = np.zeros((self.n, 2, 3))
        hover = self._f_max * (self._m_inv @ np.array([self.config.gravity, 0.0, 0.0, 0.0]))
        self.thrust = np.broadcast_to(hover, (self.n, 2, 4)).copy()
        zeros_i = np.zeros(self.n, np.int64)
        self.step_count, self.hold, self.jam = zeros_i.copy(), zeros_i.copy(), zeros_i.copy()
        self.live = np.ones(self.n, bool)
        self._success, self._failure = np.zeros(self.n, bool), zeros_i.copy()
        self._timeout, self._steps = np.zeros(self.n, bool), zeros_i.copy()
        self.noise_scale = jnp.float32(noise_scale)
        clean = observation(self.config, kinematics(self.config, self.qpos, self.qvel),
                            np.zeros((self.n, 6)))
        keys, noise = _noise(jnp.asarray(noise_keys, jnp.uint32), self.noise_scale, self._std)
        self.keys, self.clean_obs = np.asarray(keys), clean
        self.obs = clean + np.asarray(noise)
        return self.obs

    def outcomes(self) -> Outcomes:
        """Per episode: success, steps at its end, failure cause, time-out (or still live)."""
        return Outcomes(success=self._success.copy(), steps=self._steps.copy(),
                        failure=self._failure.copy(), timeout=self._timeout | self.live)

    def _controller(self, rates: np.ndarray, action: np.ndarray):
        """Eqs. (5)-(7) and the motor lag for every quadrotor: (n, 2, 3) body rates and
        (n, 2, 4) actions -> the new rate integrals and rotor thrusts."""
        c = self.config
        a = np.clip(action, self.action_low, self.action_high)
        error = rates - a[..., 1:]
        integral = np.clip(self.integral + error * c.ctrl_dt, -c.rate_integral_limit,
                           c.rate_integral_limit)
        omega_dot = -c.rate_kp * error - c.rate_ki * integral
        v_z = c.gravity * (a[..., :1] + 1.0)
        f_hat = np.clip(np.concatenate([v_z, omega_dot], -1) @ self._m_inv.T, 0.0, 1.0)
        target = self._f_max * f_hat
        alpha = np.where(target > self.thrust, *self._alpha)
        return integral, self.thrust + alpha * (target - self.thrust)

    def _physics(self, thrust: np.ndarray, live: np.ndarray):
        """The substeps of each live episode; an episode whose state turns non-finite (or
        that the C engine would reset for a bad qacc) is put back as it was. -> (qpos, qvel,
        state_ok), the frozen episodes' unchanged."""
        qpos, qvel, ok = self.qpos.copy(), self.qvel.copy(), np.ones(self.n, bool)
        bad = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
               mujoco.mjtWarning.mjWARN_BADQVEL)
        for i in np.nonzero(live)[0]:
            d = self.datas[i]
            saved = {f: getattr(d, f).copy() for f in _STATE}
            time, warned = d.time, sum(d.warning[w].number for w in bad)
            d.ctrl[:] = thrust[i].reshape(-1)
            for _ in range(self.config.substeps):
                mujoco.mj_step(self.model, d)
            if (not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all())
                    or sum(d.warning[w].number for w in bad) > warned):
                ok[i] = False
                for f, v in saved.items():
                    getattr(d, f)[:] = v
                d.time = time
            qpos[i], qvel[i] = d.qpos, d.qvel
        return qpos, qvel, ok

    def step(self, action: np.ndarray) -> np.ndarray:
        """One 200 Hz control step of every live episode under `action` (n, 8), env units;
        returns the observations (n, 42), a frozen episode's unchanged."""
        chex.assert_shape(action, (self.n, ACTION_SIZE))
        c, live = self.config, self.live
        action = np.asarray(action, np.float64)
        action_ok = np.isfinite(action).all(1)
        action = np.where(np.isfinite(action), action, 0.0).reshape(self.n, 2, 4)
        rates = np.stack([self.qvel[:, 3:6], self.qvel[:, 9:12]], 1)
        integral, thrust = self._controller(rates, action)
        qpos, qvel, state_ok = self._physics(thrust, live)
        keep = state_ok[:, None, None]
        integral, thrust = np.where(keep, integral, self.integral), np.where(keep, thrust, self.thrust)
        kin = kinematics(c, qpos, qvel)
        wrench, dock, frame = np.zeros((self.n, 6)), np.zeros(self.n, bool), np.zeros(self.n, bool)
        for i in np.nonzero(live & state_ok)[0]:
            wrench[i], dock[i], frame[i] = contact_summary(self.datas[i], self.role, self.on_a,
                                                           kin["mouth_world"][i])
        r = rules(c, kin, dock, frame, action_ok & state_ok, self.step_count, self.hold, self.jam)
        steps, hold, jam, failed, failure, success, truncation = (
            r[k] for k in ("steps", "hold", "jam", "failed", "failure", "success", "truncation"))
        terminated = failed | success
        keys, noise = _noise(jnp.asarray(self.keys), self.noise_scale, self._std)
        clean = observation(c, kin, wrench)
        obs = clean + np.asarray(noise)
        ended = live & (terminated | truncation)
        self._success |= ended & success
        self._failure = np.where(ended & failed, failure, self._failure)
        self._timeout |= ended & truncation
        self._steps = np.where(ended, steps, self._steps)
        on = live[:, None]
        self.qpos, self.qvel = np.where(on, qpos, self.qpos), np.where(on, qvel, self.qvel)
        self.integral = np.where(on[..., None], integral, self.integral)
        self.thrust = np.where(on[..., None], thrust, self.thrust)
        self.step_count, self.hold = np.where(live, steps, self.step_count), np.where(live, hold, self.hold)
        self.jam, self.keys = np.where(live, jam, self.jam), np.where(on, np.asarray(keys), self.keys)
        self.clean_obs, self.obs = np.where(on, clean, self.clean_obs), np.where(on, obs, self.obs)
        self.wrench = wrench
        self.live = live & ~ended
        return self.obs


def run_episodes(config, policy, b_positions: np.ndarray, noise_keys: np.ndarray,
                 noise_scale: float, num_steps: int | None = None, record_obs: bool = False):
    """Closed loop: `policy` maps the batch's observations (n, 42) float32 to actions (n, 8)
    every control step (the frozen episodes' too, so that its input shape never changes).
    -> (Outcomes, the observations the live episodes' policy saw (M, 42) or None)."""
    sim = HostSim(config, len(b_positions))
    obs = sim.reset(b_positions, noise_keys, noise_scale)
    seen = []
    for _ in range(int(num_steps or config.max_steps)):
        if not sim.live.any():
            break
        if record_obs:
            seen.append(obs[sim.live])
        obs = sim.step(np.asarray(policy(obs)))
    return sim.outcomes(), (np.concatenate(seen) if record_obs else None)
