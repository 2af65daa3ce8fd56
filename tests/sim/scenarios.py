"""Scripted flights shared by the sim tests: one jitted, vmapped scan serves them all, so
MJX compiles once per test session."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dockjax import flight


def closed_loop(env, steps: int):
    """A jitted fn(state, target_a, b_end, b_speed, push_b) -> per-step trace, batched.

    Both quadrotors fly the position/attitude cascade; B's goal moves from its start toward
    `b_end` at `b_speed` (m/s) and it adds the feed-forward world force `push_b` (N)."""
    fp = flight.make_params(flight.default_config(), env.config)
    dt = env.config.ctrl_dt

    def run(state, target_a, b_end, b_speed, push_b):
        b_start = state.pipeline_state.data.qpos[7:10]

        def body(s, t):
            q, v = s.pipeline_state.data.qpos, s.pipeline_state.data.qvel
            rot_a = s.info["clean_obs"][6:15].reshape(3, 3)
            rot_b = s.info["clean_obs"][30:39].reshape(3, 3)
            delta = b_end - b_start
            dist = jnp.linalg.norm(delta) + 1e-9
            frac = jnp.minimum(1.0, b_speed * t * dt / dist)
            goal_b = b_start + frac * delta
            vel_b = jnp.where(frac < 1.0, b_speed * delta / dist, 0.0)
            act_a = flight.action(fp, q[0:3], v[0:3], rot_a, v[3:6], target_a, jnp.zeros(3))
            act_b = flight.action(fp, q[7:10], v[6:9], rot_b, v[9:12], goal_b, vel_b, push_b)
            s = env.step(s, jnp.concatenate([act_a, act_b]))
            out = {
                "wrench": s.info["contact_wrench"],
                "penetration": s.info["penetration"],
                "depth": s.info["depth"],
                "lateral": s.info["lateral"],
                "done": s.done,
                "success": s.info["success"],
                "failure": s.info["failure"],
                "truncation": s.info["truncation"],
                "reward": s.reward,
                "hold": s.pipeline_state.hold,
                "tilt_b": s.info["tilt_b"],
                **{k: v for k, v in s.metrics.items()},
            }
            return s, out

        return jax.lax.scan(body, state, jnp.arange(steps))[1]

    return jax.jit(jax.vmap(run))


def open_loop(env, steps: int):
    """A jitted fn(state, action) -> trace: a constant action per env, batched."""

    def run(state, action):
        def body(s, _):
            s = env.step(s, action)
            ps = s.pipeline_state
            out = {
                "qpos": ps.data.qpos,
                "qvel": ps.data.qvel,
                "qacc_warmstart": ps.data.qacc_warmstart,
                "time": ps.data.time,
                "thrust": ps.ctrl.thrust,
                "obs": s.obs,
                "done": s.done,
                "truncation": s.info["truncation"],
                "failure": s.info["failure"],
                "reward": s.reward,
                "steps": s.info["steps"],
            }
            return s, out

        return jax.lax.scan(body, state, None, length=steps)[1]

    return jax.jit(jax.vmap(run))
