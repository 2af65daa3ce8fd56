"""A tiny pure-JAX env on DockingEnv's contract, so PPO tests need no MJX compile.

A 2-D point must reach the origin. Observation: position and velocity (clean in
`info['clean_obs']`, with Gaussian sensor noise in `obs`). Action: the velocity, clipped to
[-1, 1] (first-order dynamics keep the task learnable in a test-sized budget). Reward: -|p|
per step; a bonus and termination on success (near the origin); a penalty and termination on
leaving the box; a time-out after `max_steps` steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from dockjax.rollout import REWARD_TERMS
from dockjax.sim.env import State  # the docking env's own state: the contract under test


@struct.dataclass
class Sim:
    pos: jax.Array
    vel: jax.Array
    step: jax.Array
    key: jax.Array
    # Like MJX's Data, which holds zero-size arrays (orbax cannot save those).
    empty: jax.Array = struct.field(default_factory=lambda: jnp.zeros((0, 3)))


class PointMassEnv:
    def __init__(self, max_steps=30, dt=0.1, box=2.0, start=1.0, noise_std=0.01,
                 success_radius=0.1, success_bonus=5.0, fail_penalty=5.0):
        self.max_steps, self.dt, self.box, self.start = max_steps, dt, box, start
        self.noise_std = noise_std
        self.success_radius = success_radius
        self.success_bonus, self.fail_penalty = success_bonus, fail_penalty

    observation_size = 4
    action_size = 2

    def _obs(self, sim: Sim):
        clean = jnp.concatenate([sim.pos, sim.vel])
        key, sub = jax.random.split(sim.key)
        return clean, clean + self.noise_std * jax.random.normal(sub, clean.shape), key

    def _state(self, sim, reward, done, truncation, success, failure, terms):
        clean, obs, key = self._obs(sim)
        sim = sim.replace(key=key)
        info = {
            "clean_obs": clean,
            "truncation": truncation,
            "success": success,
            "failure": failure,
            "depth": jnp.zeros(()),
            "lateral": jnp.linalg.norm(sim.pos),
            "contact_wrench": jnp.zeros(6),
        }
        return State(sim, obs, reward, done, terms, info)

    def reset(self, rng):
        k_pos, k_noise = jax.random.split(rng)
        pos = jax.random.uniform(k_pos, (2,), minval=-self.start, maxval=self.start)
        sim = Sim(pos, jnp.zeros(2), jnp.zeros((), jnp.int32), k_noise)
        zero = jnp.zeros(())
        terms = {t: zero for t in REWARD_TERMS}
        return self._state(sim, zero, zero, zero, zero, jnp.zeros((), jnp.int32), terms)

    def step(self, state: State, action):
        sim: Sim = state.pipeline_state
        vel = jnp.clip(action, -1.0, 1.0)
        pos = sim.pos + self.dt * vel
        steps = sim.step + 1
        dist = jnp.linalg.norm(pos)
        failed = jnp.any(jnp.abs(pos) > self.box)
        success = (dist < self.success_radius) & ~failed
        terminated = failed | success
        truncation = (steps >= self.max_steps) & ~terminated
        r_pos = -dist
        penalty = jnp.where(failed, -self.fail_penalty, 0.0)
        bonus = jnp.where(success, self.success_bonus, 0.0)
        terms = {t: jnp.zeros(()) for t in REWARD_TERMS}
        terms.update(r_pos=r_pos, r_guide=bonus, penalty=penalty)
        f32 = lambda x: x.astype(jnp.float32)
        return self._state(
            sim.replace(pos=pos, vel=vel, step=steps), r_pos + bonus + penalty, f32(terminated | truncation),
            f32(truncation), f32(success), failed.astype(jnp.int32), terms,
        )
