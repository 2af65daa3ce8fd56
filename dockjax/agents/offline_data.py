"""Flat transition tables for the offline learners and on-device minibatch sampling."""

from __future__ import annotations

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

    @property
    def size(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[-1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[-1])


def make(observations, actions, rewards, next_observations, terminated, truncated=None):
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
    )
    check(tr, obs_dim=obs_dim, act_dim=act.shape[-1])
    return tr


def check(tr: Transitions, obs_dim: int | None = None, act_dim: int | None = None) -> None:
    n = tr.rewards.shape[0]
    chex.assert_shape(tr.observations, (n, obs_dim))
    chex.assert_shape(tr.next_observations, (n, obs_dim))
    chex.assert_shape(tr.actions, (n, act_dim))
    chex.assert_shape([tr.rewards, tr.terminated, tr.truncated], (n,))


def normalize(tr: Transitions, normalizer: Normalizer) -> Transitions:
    """Map observations and actions into the learners' normalised space (rewards untouched)."""
    return tr.replace(
        observations=normalizer.normalize_obs(tr.observations),
        next_observations=normalizer.normalize_obs(tr.next_observations),
        actions=normalizer.normalize_action(tr.actions),
    )


def sample(transitions: Transitions, key: jax.Array, batch_size: int) -> Transitions:
    """Uniform minibatch with replacement; `batch_size` must be static under jit."""
    n = transitions.rewards.shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    return jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=0), transitions)
