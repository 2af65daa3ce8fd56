"""A learner's state, config and normaliser in miniature: what the host loop and checkpoints
handle, without a network or an env."""

import jax.numpy as jnp
import ml_collections
from flax import struct

from dockjax import normalization
from dockjax.training.config import freeze


@struct.dataclass
class Toy:
    step: jnp.ndarray
    w: jnp.ndarray
    params: dict
    # Kept out of checkpoints by a view (as PPO keeps its env states out of them).
    scratch: jnp.ndarray | None = None


def toy(step=0, w=0.0) -> Toy:
    return Toy(step=jnp.asarray(step, jnp.int32), w=jnp.full((3,), w, jnp.float32),
               params={"dense": {"kernel": jnp.full((2, 3), w, jnp.float32)},
                       "count": jnp.asarray(step, jnp.int32)})


def run_chunk(state: Toy, n: int):
    """n steps of a deterministic 'update': the result depends on every earlier step."""
    w = state.w * 0.5 + n
    metrics = {"loss": jnp.mean(w), "n": jnp.asarray(n)}
    return state.replace(step=state.step + n, w=w), metrics


def config(**overrides):
    c = ml_collections.ConfigDict({"lr": 0.1, "hidden_sizes": (4, 4), "net": {"width": 8},
                                   "matmul_precision": None})
    c.update(overrides)
    return freeze(c)


def normalizer(eps=normalization.DEFAULT_EPS, shift=0.0):
    return normalization.Normalizer(
        obs_mean=jnp.asarray([1.0, -2.0]) + shift, obs_std=jnp.asarray([0.5, 3.0]),
        act_mean=jnp.asarray([0.25]), act_std=jnp.asarray([2.0]), eps=eps)
