"""Behaviour cloning: MSE regression of the shared actor onto dataset actions."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import struct

from dockjax.agents.networks import Actor
from dockjax.data.transitions import Transitions
from dockjax.training.config import matmul_precision_field


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.batch_size = 4096
    c.lr = 3e-4
    c.hidden_sizes = (512, 256)
    c.matmul_precision = matmul_precision_field()  # [D] None: JAX's default
    return c


@struct.dataclass
class TrainState:
    actor_params: dict
    actor_opt_state: optax.OptState
    step: jnp.ndarray  # int32 scalar: number of updates applied
    rng: jax.Array  # raw uint32 PRNG key; consumed by batch sampling in offline_train


def _actor(config, act_dim) -> Actor:
    return Actor(action_dim=act_dim, hidden_sizes=tuple(config.hidden_sizes))


def _optimizer(config) -> optax.GradientTransformation:
    return optax.adam(config.lr)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _init_params(hidden_sizes, obs_dim, act_dim, key):
    # Jitted and keyed on the architecture only: eager Flax init compiles every random op
    # separately, and configs that differ in e.g. learning rate share one compiled init.
    actor = Actor(action_dim=act_dim, hidden_sizes=hidden_sizes)
    return actor.init(key, jnp.zeros((1, obs_dim)))["params"]


def init(config, key, obs_dim, act_dim, normalizer=None, action_low=None, action_high=None,
         bounds=None):
    """The normaliser, the action range and the return bounds are unused by BC; accepted for
    a common signature."""
    del normalizer, action_low, action_high, bounds
    key, k_actor = jax.random.split(key)
    actor_params = _init_params(tuple(config.hidden_sizes), int(obs_dim), int(act_dim), k_actor)
    return TrainState(
        actor_params=actor_params,
        actor_opt_state=_optimizer(config).init(actor_params),
        step=jnp.zeros((), jnp.int32),
        rng=key,
    )


def update(config, state: TrainState, batch: Transitions):
    act_dim = batch.actions.shape[-1]
    chex.assert_rank([batch.observations, batch.actions], 2)
    actor = _actor(config, act_dim)

    def loss_fn(params):
        pred = actor.apply({"params": params}, batch.observations)
        chex.assert_equal_shape([pred, batch.actions])
        return jnp.mean(jnp.square(pred - batch.actions))

    loss, grads = jax.value_and_grad(loss_fn)(state.actor_params)
    updates, opt_state = _optimizer(config).update(grads, state.actor_opt_state, state.actor_params)
    state = state.replace(
        actor_params=optax.apply_updates(state.actor_params, updates),
        actor_opt_state=opt_state,
        step=state.step + 1,
    )
    return state, {"actor_loss": loss, "bc_mse": loss}
