"""Implicit Q-Learning (Kostrikov et al., 2022) with a deterministic actor.

V is an upper expectile of the (min, target) Q over dataset actions, Q regresses onto
r + gamma (1 - terminated) V(s'), and the actor does advantage-weighted regression. The paper's
actor is the shared deterministic `Actor`, so AWR's weighted log-likelihood becomes a weighted
MSE (a Gaussian with fixed variance up to constants).
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import struct

from dockjax.agents import critics
from dockjax.agents.networks import Actor, EnsembleCritic, ValueMLP
from dockjax.data.transitions import Transitions
from dockjax.training.config import matmul_precision_field


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.batch_size = 1024
    c.expectile = 0.7
    c.beta = 3.0  # AWR inverse temperature
    c.max_weight = 100.0
    c.actor_lr = 3e-4
    c.critic_lr = 3e-4
    c.value_lr = 3e-4
    c.tau = 0.005
    c.gamma = 0.99
    c.hidden_sizes = (512, 256)
    c.critic = critics.critic_defaults()  # how Q and V are kept right (agents/critics.py)
    c.matmul_precision = matmul_precision_field()  # [D] None: JAX's default
    return c


@struct.dataclass
class TrainState:
    actor_params: dict
    critic_params: dict
    critic_target_params: dict
    value_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    value_opt_state: optax.OptState
    # Bounds of any return, in the critics' units (reward_scale included): the target clip.
    value_low: jnp.ndarray
    value_high: jnp.ndarray
    step: jnp.ndarray
    rng: jax.Array


def _actor(config, act_dim) -> Actor:
    return Actor(action_dim=act_dim, hidden_sizes=tuple(config.hidden_sizes))


def _value(config) -> ValueMLP:
    return ValueMLP(hidden_sizes=tuple(config.hidden_sizes), activation="relu",
                    layer_norm=bool(config.critic.layer_norm))


def expectile_loss(diff, expectile):
    """mean(|tau - 1[diff < 0]| * diff^2) with diff = target - prediction."""
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return jnp.mean(weight * jnp.square(diff))


def awr_weights(advantage, beta, max_weight):
    # Clip in log space: exp of a large advantage would overflow before a plain min().
    return jnp.exp(jnp.minimum(beta * advantage, jnp.log(max_weight)))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _init_params(hidden_sizes, obs_dim, act_dim, layer_norm, key):
    # Jitted and keyed on the architecture only: eager Flax init compiles every random op
    # separately, and configs that differ in e.g. beta share one compiled init.
    k_a, k_q, k_v = jax.random.split(key, 3)
    obs0, act0 = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor = Actor(action_dim=act_dim, hidden_sizes=hidden_sizes)
    critic = EnsembleCritic(hidden_sizes=hidden_sizes, num_critics=2, layer_norm=layer_norm)
    value = ValueMLP(hidden_sizes=hidden_sizes, activation="relu", layer_norm=layer_norm)
    return (
        actor.init(k_a, obs0)["params"],
        critic.init(k_q, obs0, act0)["params"],
        value.init(k_v, obs0)["params"],
    )


def init(config, key, obs_dim, act_dim, normalizer=None, action_low=None, action_high=None,
         bounds=None):
    """`bounds`: (low, high) of any discounted return in raw reward units, or None. The
    normaliser and the action range are unused by IQL; accepted for a common signature."""
    del normalizer, action_low, action_high
    key, k_params = jax.random.split(key)
    actor_params, critic_params, value_params = _init_params(
        tuple(config.hidden_sizes), int(obs_dim), int(act_dim), bool(config.critic.layer_norm),
        k_params
    )
    return TrainState(
        **critics.learner_fields(config, actor_params, critic_params, bounds),
        value_params=value_params,
        value_opt_state=optax.adam(config.value_lr).init(value_params),
        rng=key,
    )


def _adam_step(lr, loss_fn, params, opt_state):
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = optax.adam(lr).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, aux


def update(config, state: TrainState, batch: Transitions):
    n, act_dim = batch.actions.shape
    chex.assert_shape(batch.observations, (n, None))
    chex.assert_shape([batch.rewards, batch.terminated], (n,))
    actor, critic, value = _actor(config, act_dim), critics.twin_critics(config), _value(config)
    critic_obs, next_critic_obs = critics.critic_inputs(config, batch)

    def bounded(x):
        return critics.bounded_values(config, x, state.value_low, state.value_high)

    def v_of(params, obs):
        return bounded(value.apply({"params": params}, obs))

    q_target = jnp.min(
        bounded(critic.apply({"params": state.critic_target_params}, critic_obs, batch.actions)),
        axis=0,
    )
    q_target = jax.lax.stop_gradient(q_target)

    def value_loss_fn(params):
        v = v_of(params, critic_obs)
        chex.assert_shape(v, (n,))
        return expectile_loss(q_target - v, config.expectile), v

    value_params, value_opt_state, value_loss, v = _adam_step(
        config.value_lr, value_loss_fn, state.value_params, state.value_opt_state
    )

    # The actor and the Q target both read the freshly updated V (same order as the reference).
    v_new = v_of(value_params, critic_obs)
    adv = q_target - v_new
    weights = jax.lax.stop_gradient(awr_weights(adv, config.beta, config.max_weight))

    def actor_loss_fn(params):
        pi = actor.apply({"params": params}, batch.observations)
        chex.assert_equal_shape([pi, batch.actions])
        mse = jnp.mean(jnp.square(pi - batch.actions), axis=-1)
        return jnp.mean(weights * mse), jnp.mean(mse)

    actor_params, actor_opt_state, actor_loss, bc_mse = _adam_step(
        config.actor_lr, actor_loss_fn, state.actor_params, state.actor_opt_state
    )

    next_v = v_of(value_params, next_critic_obs)
    td_target = critics.bellman_targets(config, batch.rewards, batch.terminated, next_v,
                                        state.value_low, state.value_high)
    td_target = jax.lax.stop_gradient(td_target)

    def critic_loss_fn(params):
        fit = critic.apply({"params": params}, critic_obs, batch.actions)
        chex.assert_shape(fit, (2, n))
        q = bounded(fit)
        return jnp.sum(jnp.mean(jnp.square(q - td_target[None]), axis=1)), (q, fit)

    critic_params, critic_opt_state, critic_loss, (q, fit) = _adam_step(
        config.critic_lr, critic_loss_fn, state.critic_params, state.critic_opt_state
    )
    state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        critic_target_params=jax.tree_util.tree_map(
            lambda t, o: (1.0 - config.tau) * t + config.tau * o, state.critic_target_params,
            critic_params),
        value_params=value_params,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        value_opt_state=value_opt_state,
        step=state.step + 1,
    )
    metrics = {
        "value_loss": value_loss, "critic_loss": critic_loss, "actor_loss": actor_loss,
        "bc_mse": bc_mse, **critics.value_metrics(q, batch, config.critic.reward_scale, fit),
        "v_mean": jnp.mean(v), "adv_mean": jnp.mean(adv), "adv_std": jnp.std(adv),
        "weight_mean": jnp.mean(weights), "weight_std": jnp.std(weights),
    }
    return state, metrics
