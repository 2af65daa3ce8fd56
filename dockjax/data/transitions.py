"""The flat transition table every offline learner trains on, and on-device minibatches."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
from flax import struct

from dockjax.normalization import Normalizer


@struct.dataclass
class Transitions:
    observations: jnp.ndarray  # (N, obs_dim)
    actions: jnp.ndarray  # (N, act_dim)
    rewards: jnp.ndarray  # (N,)
    next_observations: jnp.ndarray  # (N, obs_dim)
    # 1.0 only when the episode really ended (docked, crashed): the value of the next state is
    # zero. A time-out is `truncated` with terminated = 0, so the learner still bootstraps.
    terminated: jnp.ndarray  # (N,)
    truncated: jnp.ndarray  # (N,)
    # What the critics see, when it is not what the actor sees: the clean observation [P §3.2]
    # beside the actor's noisy one. None: the critics see `observations`.
    critic_observations: jnp.ndarray | None = None  # (N, obs_dim)
    next_critic_observations: jnp.ndarray | None = None  # (N, obs_dim)
    # The discounted return of the data from each row on (Monte-Carlo, with the learner's
    # gamma; a time-out's tail counts as zero), for the critics' calibration. None: not known.
    mc_returns: jnp.ndarray | None = None  # (N,)

    @property
    def size(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[-1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[-1])


def make(observations, actions, rewards, next_observations, terminated, truncated=None,
         critic_observations=None, next_critic_observations=None, mc_returns=None):
    """Build a float32 `Transitions`, checking that every field has the same length."""
    obs = jnp.asarray(observations, jnp.float32)
    act = jnp.asarray(actions, jnp.float32)
    n, obs_dim = obs.shape
    tr = Transitions(
        observations=obs,
        actions=act,
        rewards=jnp.asarray(rewards, jnp.float32),
        next_observations=jnp.asarray(next_observations, jnp.float32),
        terminated=jnp.asarray(terminated, jnp.float32),
        truncated=(
            jnp.zeros((n,), jnp.float32)
            if truncated is None
            else jnp.asarray(truncated, jnp.float32)
        ),
        critic_observations=_f32_or_none(critic_observations),
        next_critic_observations=_f32_or_none(next_critic_observations),
        mc_returns=_f32_or_none(mc_returns),
    )
    check(tr, obs_dim=obs_dim, act_dim=act.shape[-1])
    return tr


def _f32_or_none(x):
    return None if x is None else jnp.asarray(x, jnp.float32)


def check(tr: Transitions, obs_dim: int | None = None, act_dim: int | None = None) -> None:
    n = tr.rewards.shape[0]
    chex.assert_shape(tr.observations, (n, obs_dim))
    chex.assert_shape(tr.next_observations, (n, obs_dim))
    chex.assert_shape(tr.actions, (n, act_dim))
    chex.assert_shape([tr.rewards, tr.terminated, tr.truncated], (n,))
    if (tr.critic_observations is None) != (tr.next_critic_observations is None):
        raise ValueError("critic_observations and next_critic_observations: give both or neither")
    if tr.critic_observations is not None:
        chex.assert_shape([tr.critic_observations, tr.next_critic_observations], (n, None))
    if tr.mc_returns is not None:
        chex.assert_shape(tr.mc_returns, (n,))


def critic_inputs(tr: Transitions) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(observations, next observations) the critics see."""
    if tr.critic_observations is None:
        return tr.observations, tr.next_observations
    return tr.critic_observations, tr.next_critic_observations


# Jitted, so that a table's returns are one program, not the scan's dozens of eager ops
# (each a compile of its own).
@functools.partial(jax.jit, static_argnums=3)
def discounted_returns(rewards, terminated, truncated, gamma: float) -> jnp.ndarray:
    """G_t = r_t + gamma * G_{t+1} within an episode of a flat table whose episodes lie one
    after another, each ending on a terminated or truncated row (G = r there). One associative
    scan, so a table of millions of rows takes no sequential loop."""
    keep = gamma * (1.0 - jnp.maximum(terminated, truncated))

    def compose(later, earlier):
        # `reverse=True` hands (later element, earlier element): earlier's map after later's.
        a_l, b_l = later
        a_e, b_e = earlier
        return a_e * a_l, b_e + a_e * b_l

    _, g = jax.lax.associative_scan(compose, (keep, rewards), reverse=True)
    return g


@jax.jit  # one program for the whole table (eager, each array's ops would compile apart)
def normalize(tr: Transitions, normalizer: Normalizer,
              critic_normalizer: Normalizer | None = None) -> Transitions:
    """Map observations and actions into the learners' normalised space (rewards untouched);
    the critics' own observations, when there are, with `critic_normalizer` (their statistics;
    default the actor's)."""
    out = tr.replace(
        observations=normalizer.normalize_obs(tr.observations),
        next_observations=normalizer.normalize_obs(tr.next_observations),
        actions=normalizer.normalize_action(tr.actions),
    )
    if tr.critic_observations is None:
        return out
    critic_normalizer = normalizer if critic_normalizer is None else critic_normalizer
    return out.replace(
        critic_observations=critic_normalizer.normalize_obs(tr.critic_observations),
        next_critic_observations=critic_normalizer.normalize_obs(tr.next_critic_observations),
    )


def sample(transitions: Transitions, key: jax.Array, batch_size: int,
           rows: jax.Array | None = None) -> Transitions:
    """Uniform minibatch with replacement; `batch_size` must be static under jit. `rows` (may
    be traced): draw from the table's first `rows` rows only, the real ones of a table padded
    to another's length (`stack_padded`); the same draws as from the unpadded table."""
    n = transitions.rewards.shape[0] if rows is None else rows
    idx = jax.random.randint(key, (batch_size,), 0, n)
    return jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=0), transitions)


@functools.partial(jax.jit, donate_argnums=0)
def _put(stacked: Transitions, one: Transitions, i) -> Transitions:
    return jax.tree.map(
        lambda s, x: jax.lax.dynamic_update_slice(s, x[None], (i,) + (0,) * x.ndim), stacked, one)


def stack_padded(tables, rows) -> tuple[Transitions, jax.Array]:
    """Tables of one structure side by side, (K, max(rows), ...), each padded with zero rows
    to the longest, and their row counts (int32, (K,)); `tables` an iterable yielding them one
    at a time (each may be dropped once placed, so the device holds one beside the stack)."""
    rows = [int(r) for r in rows]
    stacked = None
    for i, one in enumerate(tables):
        chex.assert_equal(one.size, rows[i])
        if stacked is None:
            stacked = jax.tree.map(
                lambda x: jnp.zeros((len(rows), max(rows)) + x.shape[1:], x.dtype), one)
        stacked = _put(stacked, one, i)
    return stacked, jnp.asarray(rows, jnp.int32)
