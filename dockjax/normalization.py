"""Observation/action standardisation shared by every learner (eq. 9 of the paper).

x_n = (x - mean) / (std + eps). The learners only ever see normalised data, so the same
`Normalizer` must travel with a trained actor (checkpoints and exported policy files).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

DEFAULT_EPS = 1e-3


@struct.dataclass
class Normalizer:
    obs_mean: jnp.ndarray
    obs_std: jnp.ndarray
    act_mean: jnp.ndarray
    act_std: jnp.ndarray
    # Static so that jitted code specialises on it instead of carrying a traced scalar.
    eps: float = struct.field(pytree_node=False, default=DEFAULT_EPS)

    @classmethod
    def from_data(cls, observations, actions, eps: float = DEFAULT_EPS) -> Normalizer:
        return from_data(observations, actions, eps)

    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[-1])

    @property
    def act_dim(self) -> int:
        return int(self.act_mean.shape[-1])

    def normalize_obs(self, obs):
        return (obs - self.obs_mean) / (self.obs_std + self.eps)

    def normalize_action(self, action):
        return (action - self.act_mean) / (self.act_std + self.eps)

    def denormalize_action(self, action_n):
        return action_n * (self.act_std + self.eps) + self.act_mean


def from_data(observations, actions, eps: float = DEFAULT_EPS) -> Normalizer:
    """Per-dimension statistics over the leading (sample) axis."""
    obs = np.asarray(observations, dtype=np.float64)
    act = np.asarray(actions, dtype=np.float64)
    if obs.ndim != 2 or act.ndim != 2 or obs.shape[0] != act.shape[0] or obs.shape[0] == 0:
        raise ValueError(
            f"expected observations (N, obs_dim) and actions (N, act_dim) with N > 0, got "
            f"{obs.shape} and {act.shape}"
        )
    # Statistics in float64: datasets of millions of samples lose digits in a float32 sum.
    return Normalizer(
        obs_mean=jnp.asarray(obs.mean(0), jnp.float32),
        obs_std=jnp.asarray(obs.std(0), jnp.float32),
        act_mean=jnp.asarray(act.mean(0), jnp.float32),
        act_std=jnp.asarray(act.std(0), jnp.float32),
        eps=float(eps),
    )


def identity(obs_dim: int, act_dim: int) -> Normalizer:
    """A normaliser that leaves data untouched (eps=0 so that the map is exactly the identity)."""
    return Normalizer(
        obs_mean=jnp.zeros((obs_dim,), jnp.float32),
        obs_std=jnp.ones((obs_dim,), jnp.float32),
        act_mean=jnp.zeros((act_dim,), jnp.float32),
        act_std=jnp.ones((act_dim,), jnp.float32),
        eps=0.0,
    )
