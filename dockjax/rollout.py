"""One scan of any policy through the env for a batch of episodes.

A policy is `(params, carry, env_state, key) -> (action, carry)`: a learned actor ignores
`carry`, the expert keeps its phase and integrals there. Each env in the batch plays one
episode; once it ends, its state is frozen and later steps are marked invalid, so the
trajectory holds every transition exactly once, with the terminal one kept (no auto-reset
that would drop it).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

Policy = Callable[[Any, Any, Any, jax.Array], tuple[jax.Array, Any]]

REWARD_TERMS = ("r_rot", "r_pos", "r_guide", "r_force", "penalty")


@struct.dataclass
class Trajectory:
    """Arrays shaped (T, B, ...) (time first, as `lax.scan` stacks them)."""

    obs: jax.Array  # (T, B, 42) what the policy saw (noisy when noise is on)
    clean_obs: jax.Array  # (T, B, 42)
    action: jax.Array  # (T, B, 8) as emitted by the policy (the env clips it)
    reward: jax.Array  # (T, B)
    terms: dict[str, jax.Array]  # each (T, B)
    next_obs: jax.Array  # (T, B, 42)
    next_clean_obs: jax.Array  # (T, B, 42)
    terminated: jax.Array  # (T, B) failure or success: no bootstrap past it
    truncated: jax.Array  # (T, B) time limit: bootstrap past it
    success: jax.Array  # (T, B)
    failure: jax.Array  # (T, B) int32 cause, see dockjax.sim.env.FAILURE_NAMES
    depth: jax.Array  # (T, B)
    lateral: jax.Array  # (T, B)
    contact_wrench: jax.Array  # (T, B, 6)
    valid: jax.Array  # (T, B) bool: this step belongs to the episode (up to its end)
    # (T, B, P) the env's true dynamics at the step and after it (info["privileged"]), for a
    # critic that sees them; recorded only when asked for (None otherwise).
    privileged: jax.Array | None = None
    next_privileged: jax.Array | None = None


def transition(s, action: jax.Array, s_next, valid: jax.Array,
               privileged: bool = False) -> Trajectory:
    """One step's record (batched): what the policy saw, did, and what followed; with
    `privileged`, the env's true dynamics too."""
    done = s_next.done > 0
    trunc = s_next.info["truncation"] > 0
    return Trajectory(
        obs=s.obs,
        clean_obs=s.info["clean_obs"],
        action=action,
        reward=s_next.reward,
        terms={t: s_next.metrics[t] for t in REWARD_TERMS},
        next_obs=s_next.obs,
        next_clean_obs=s_next.info["clean_obs"],
        terminated=(done & ~trunc).astype(jnp.float32),
        truncated=trunc.astype(jnp.float32),
        success=s_next.info["success"],
        failure=s_next.info["failure"],
        depth=s_next.info["depth"],
        lateral=s_next.info["lateral"],
        contact_wrench=s_next.info["contact_wrench"],
        valid=valid,
        privileged=s.info["privileged"] if privileged else None,
        next_privileged=s_next.info["privileged"] if privileged else None,
    )


def rollout(
    env,
    policy: Policy,
    params: Any,
    carry: Any,
    state: Any,
    key: jax.Array,
    num_steps: int,
    record: bool = True,
) -> tuple[Any, Any, Trajectory | None]:
    """Run `num_steps` steps of a batch (leading axis B of `state`, `carry`).

    Returns the final (state, carry) and the trajectory (None when `record` is False: an
    evaluation needs only the final states, which are frozen at each episode's end). Jit
    it with `num_steps` and `record` static, e.g.
    `jax.jit(functools.partial(rollout, env, policy), static_argnums=(4, 5))`.
    """
    batch = state.done.shape[0]

    def one_env_step(p, c, s, k):
        action, c_next = policy(p, c, s, k)
        s_next = env.step(s, action)
        return action, c_next, s_next

    step_batch = jax.vmap(one_env_step, in_axes=(None, 0, 0, 0))

    def body(loop, _):
        s, c, k, live = loop
        k, sub = jax.random.split(k)
        action, c_next, s_next = step_batch(params, c, s, jax.random.split(sub, batch))
        freeze = lambda new, old: jnp.where(
            live.reshape((-1,) + (1,) * (new.ndim - 1)), new, old
        )
        s_out = jax.tree.map(freeze, s_next, s)
        c_out = jax.tree.map(freeze, c_next, c)
        done = s_next.done > 0
        if not record:
            return (s_out, c_out, k, live & ~done), None
        return (s_out, c_out, k, live & ~done), transition(s, action, s_next, live)

    live0 = state.done == 0
    (state, carry, _, _), traj = jax.lax.scan(
        body, (state, carry, key, live0), None, length=num_steps
    )
    return state, carry, traj


def episode_lengths(traj: Trajectory) -> jax.Array:
    """(B,) number of valid steps of each episode."""
    return traj.valid.sum(0)


def rollout_autoreset(
    env,
    policy: Policy,
    params: Any,
    carry: Any,
    state: Any,
    key: jax.Array,
    num_steps: int,
    reset_carry: Callable[[Any, Any], Any],
    privileged: bool = False,
) -> tuple[Any, Any, jax.Array, Trajectory]:
    """`num_steps` steps of a batch for online RL: an env whose episode ends is reset at once
    (`env.reset` with a fresh key, its carry by `reset_carry(params, new_state)`).

    Unlike Playground's auto-reset, the recorded transition of an ending step keeps the
    terminal `next_obs`/`next_clean_obs` (a time-out must bootstrap from it) with
    `terminated`/`truncated` set; the next step starts from the reset state. Every step is
    valid. Returns (state, carry, key, trajectory) so that rounds chain: pass the returned
    state, carry and key to the next call. Jit it with `num_steps` static. `privileged`
    records the env's true dynamics (`Trajectory.privileged`).
    """
    batch = state.done.shape[0]

    def one_env_step(p, c, s, k):
        k_act, k_reset = jax.random.split(k)
        with jax.named_scope("policy"):
            action, c_next = policy(p, c, s, k_act)
        with jax.named_scope("env_step"):
            s_next = env.step(s, action)
        # Reset unconditionally and select: under vmap a cond would run both branches anyway.
        with jax.named_scope("auto_reset"):
            s_new = env.reset(k_reset)
            c_new = reset_carry(p, s_new)
            ended = s_next.done > 0
            pick = lambda new, cont: jnp.where(ended, new, cont)
            s_out = jax.tree.map(pick, s_new, s_next)
            c_out = jax.tree.map(pick, c_new, c_next)
        return action, s_next, s_out, c_out

    step_batch = jax.vmap(one_env_step, in_axes=(None, 0, 0, 0))

    def body(loop, _):
        s, c, k = loop
        k, sub = jax.random.split(k)
        action, s_next, s_out, c_out = step_batch(params, c, s, jax.random.split(sub, batch))
        return (s_out, c_out, k), transition(s, action, s_next, jnp.ones((batch,), bool),
                                             privileged)

    (state, carry, key), traj = jax.lax.scan(body, (state, carry, key), None, length=num_steps)
    return state, carry, key, traj
