"""TD3+BC (Fujimoto & Gu, 2021) on normalised data, with the dataset-range target clip of eq. (10).

One call of `update` is one critic step; the actor and both target networks move every
`policy_delay` critic steps. `update` puts the delayed branch behind `jax.lax.cond`;
`update_block` runs `policy_delay` steps at once with no conditional, and is what training
chunks use (offline_train finds it as `update.block`).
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
from dockjax.agents.networks import Actor, EnsembleCritic, first_critic
from dockjax.data.transitions import Transitions
from dockjax.training.config import matmul_precision_field


def default_config() -> ml_collections.ConfigDict:
    """Table 2 of the paper."""
    c = ml_collections.ConfigDict()
    c.batch_size = 4096
    c.tau = 0.005
    c.policy_noise = 0.2
    c.noise_clip = 0.5
    c.policy_delay = 2
    c.actor_lr = 3e-4
    c.critic_lr = 3e-4
    c.alpha = 2.5
    # [D] The scale alpha is divided by: "q" is TD3+BC's lambda = alpha / mean|Q(s, pi(s))| of
    # each batch, which follows the critic's error while it learns (at alpha 2.5 an untrained
    # critic's lambda of 11 drove the actor 1.2 normalised units off the data in 2 k updates);
    # "returns" divides by the batch's mean |Monte-Carlo return| of the data instead, the
    # number a calibrated critic's mean|Q| tends to, so lambda is right from the first update.
    c.lambda_scale = "returns"
    # How the twins' values at (s', a') make the target: this weight on their minimum (TD3's
    # clipped double Q, 1.0 [P]) and the rest on their mean. The minimum at the actor's own
    # (smoothed) action underestimates, and the error compounds over gamma's horizon.
    c.target_pessimism = 1.0
    c.gamma = 0.99
    c.hidden_sizes = (512, 256)
    c.critic = critics.critic_defaults()  # how the twins are kept right (agents/critics.py)
    # [D] bfloat16 operands with float32 accumulation: 1 M updates in 279-292 s on an H100
    # (float32: 307-311 s of kernels), and the actor docked as often as float32's.
    c.matmul_precision = matmul_precision_field("BF16_BF16_F32")
    return c


@struct.dataclass
class TrainState:
    actor_params: dict
    actor_target_params: dict
    critic_params: dict
    critic_target_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    # Dataset min/max of the normalised actions: the box the target actions are clipped to.
    action_low: jnp.ndarray
    action_high: jnp.ndarray
    # Bounds of any return, in the critics' units (reward_scale included): the target clip.
    value_low: jnp.ndarray
    value_high: jnp.ndarray
    step: jnp.ndarray  # int32 scalar: number of critic updates applied
    rng: jax.Array


def _actor(config, act_dim) -> Actor:
    return Actor(action_dim=act_dim, hidden_sizes=tuple(config.hidden_sizes))


def _polyak(target, online, tau):
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _init_params(hidden_sizes, obs_dim, act_dim, layer_norm, key):
    # Jitted and keyed on the architecture only: eager Flax init compiles every random op
    # separately, and configs that differ in e.g. alpha share one compiled init.
    k_actor, k_critic = jax.random.split(key)
    obs0, act0 = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor = Actor(action_dim=act_dim, hidden_sizes=hidden_sizes)
    critic = EnsembleCritic(hidden_sizes=hidden_sizes, num_critics=2, layer_norm=layer_norm)
    return actor.init(k_actor, obs0)["params"], critic.init(k_critic, obs0, act0)["params"]


def init(config, key, obs_dim, act_dim, normalizer=None, action_low=None, action_high=None,
         bounds=None):
    """`bounds`: (low, high) of any discounted return in raw reward units (the env's
    reward.return_bounds at this gamma), or None: unbounded."""
    del normalizer  # the learner works in normalised space only
    if action_low is None or action_high is None:
        raise ValueError("TD3BC needs action_low/action_high (normalised dataset action range)")
    action_low = jnp.broadcast_to(jnp.asarray(action_low, jnp.float32), (act_dim,))
    action_high = jnp.broadcast_to(jnp.asarray(action_high, jnp.float32), (act_dim,))
    key, k_params = jax.random.split(key)
    actor_params, critic_params = _init_params(
        tuple(config.hidden_sizes), int(obs_dim), int(act_dim), bool(config.critic.layer_norm),
        k_params
    )
    return TrainState(
        **critics.learner_fields(config, actor_params, critic_params, bounds),
        actor_target_params=actor_params,
        action_low=action_low,
        action_high=action_high,
        rng=key,
    )


def target_actions(config, actor_target_params, next_obs, action_low, action_high, key):
    """Eq. (10): a' = clip(pi_target(s') + clip(eps, -c, c), a_min, a_max), eps ~ N(0, sigma)."""
    return _target_actions(config, actor_target_params, next_obs[None], action_low, action_high,
                           key[None])[0]


def _target_actions(config, actor_target_params, next_obs, action_low, action_high, keys):
    # `next_obs` is (k, n, obs_dim): k batches stacked, batch i drawing its noise from keys[i]
    # exactly as `target_actions` would from that key alone.
    act_dim = action_low.shape[-1]
    pi = _actor(config, act_dim).apply({"params": actor_target_params}, next_obs)
    noise = jax.vmap(lambda k: jax.random.normal(k, pi.shape[1:], pi.dtype))(keys)
    noise = jnp.clip(config.policy_noise * noise, -config.noise_clip, config.noise_clip)
    return jnp.clip(pi + noise, action_low, action_high)


def critic_targets(config, state: TrainState, batch: Transitions, key):
    """r + gamma * (1 - terminated) * min(Q1', Q2')(s', a'); truncation still bootstraps."""
    stacked = jax.tree_util.tree_map(lambda x: x[None], batch)
    return _targets(config, state, stacked, key[None])[0]


def _targets(config, state: TrainState, batches: Transitions, keys):
    """Critic targets (k, n) of k batches stacked on a leading axis, the i-th drawing its
    target-action noise from keys[i]: the target networks see all of them in one pass, and each
    row gets what `critic_targets` of its own batch would give it. Stacked, not concatenated:
    on a mesh each batch is split along its rows, and a stack keeps that split in place."""
    next_a = _target_actions(config, state.actor_target_params, batches.next_observations,
                             state.action_low, state.action_high, keys)
    _, next_critic_obs = critics.critic_inputs(config, batches)
    q_next = critics.twin_critics(config).apply(
        {"params": state.critic_target_params}, next_critic_obs, next_a
    )
    q_next = critics.bounded_values(config, q_next, state.value_low, state.value_high)
    q_next = twin_target(q_next, config.target_pessimism)
    return critics.bellman_targets(config, batches.rewards, batches.terminated, q_next,
                                   state.value_low, state.value_high)


def twin_target(q_next, pessimism: float):
    """The twins' values (2, ...) at the target action made one: `pessimism` x their minimum +
    (1 - pessimism) x their mean; 1.0 is exactly the minimum."""
    if pessimism == 1.0:
        return jnp.min(q_next, axis=0)
    return pessimism * jnp.min(q_next, axis=0) + (1.0 - pessimism) * jnp.mean(q_next, axis=0)


def critic_update(config, state: TrainState, batch: Transitions):
    """One critic step (both twins); advances `step` and the RNG. Returns (state, metrics)."""
    rng, k_noise = jax.random.split(state.rng)
    target = critic_targets(config, state, batch, k_noise)
    return critic_step(config, state.replace(rng=rng), batch, target)


def critic_step(config, state: TrainState, batch: Transitions, target):
    """Regress both twins on the given targets; advances `step`, leaves the RNG alone."""
    n, act_dim = batch.actions.shape
    chex.assert_shape(batch.observations, (n, None))
    chex.assert_shape([batch.rewards, batch.terminated, target], (n,))
    critic = critics.twin_critics(config)
    target = jax.lax.stop_gradient(target)
    critic_obs, _ = critics.critic_inputs(config, batch)

    def critic_loss_fn(params):
        fit = critic.apply({"params": params}, critic_obs, batch.actions)
        chex.assert_shape(fit, (2, n))
        q = critics.bounded_values(config, fit, state.value_low, state.value_high)
        # Sum over the twins (as in TD3): each critic gets its own full-strength gradient.
        return jnp.sum(jnp.mean(jnp.square(q - target[None]), axis=1)), (q, fit)

    (critic_loss, (q, fit)), grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
        state.critic_params
    )
    updates, critic_opt_state = optax.adam(config.critic_lr).update(
        grads, state.critic_opt_state, state.critic_params
    )
    critic_params = optax.apply_updates(state.critic_params, updates)
    state = state.replace(critic_params=critic_params, critic_opt_state=critic_opt_state,
                          step=state.step + 1)
    metrics = {"critic_loss": critic_loss, "target_q_mean": jnp.mean(target),
               **critics.value_metrics(q, batch, config.critic.reward_scale, fit)}
    return state, metrics


LAMBDA_SCALES = ("q", "returns")


def _lambda_scale(config, q1, batch: Transitions):
    if config.lambda_scale == "q":
        return jnp.mean(jnp.abs(q1))
    if config.lambda_scale == "returns":
        if batch.mc_returns is None:
            raise ValueError("lambda_scale = 'returns' needs the data's returns (offline_train adds them)")
        return config.critic.reward_scale * jnp.mean(jnp.abs(batch.mc_returns))
    raise ValueError(f"lambda_scale = {config.lambda_scale!r}: one of {LAMBDA_SCALES}")


def actor_update(config, state: TrainState, batch: Transitions):
    """The delayed step: actor (TD3+BC loss) and both target networks. Uses no randomness."""
    actor = _actor(config, batch.actions.shape[-1])
    critic_obs, _ = critics.critic_inputs(config, batch)

    def actor_loss_fn(params):
        pi = actor.apply({"params": params}, batch.observations)
        q1 = first_critic(config.hidden_sizes, state.critic_params, critic_obs, pi,
                          bool(config.critic.layer_norm))
        q1 = critics.bounded_values(config, q1, state.value_low, state.value_high)
        lmbda = jax.lax.stop_gradient(config.alpha / (_lambda_scale(config, q1, batch) + 1e-8))
        bc = jnp.mean(jnp.square(pi - batch.actions))
        return -lmbda * jnp.mean(q1) + bc, (bc, lmbda)

    (loss, (bc, lmbda)), g = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor_params)
    upd, opt = optax.adam(config.actor_lr).update(g, state.actor_opt_state, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, upd)
    state = state.replace(
        actor_params=actor_params,
        actor_opt_state=opt,
        actor_target_params=_polyak(state.actor_target_params, actor_params, config.tau),
        critic_target_params=_polyak(state.critic_target_params, state.critic_params, config.tau),
    )
    return state, {"actor_loss": loss, "bc_mse": bc, "lambda": lmbda}


def update(config, state: TrainState, batch: Transitions):
    """One critic step, and the actor's every `policy_delay`-th step (behind `lax.cond`)."""
    do_actor = (state.step + 1) % config.policy_delay == 0
    state, metrics = critic_update(config, state, batch)

    def skip(s: TrainState, _):
        # NaN = "not measured this step"; offline_train averages chunk metrics with nanmean.
        return s, {k: jnp.full((), jnp.nan, jnp.float32) for k in ("actor_loss", "bc_mse", "lambda")}

    state, actor_metrics = jax.lax.cond(do_actor, functools.partial(actor_update, config), skip,
                                        state, batch)
    return state, {**metrics, **actor_metrics}


def block_size(config) -> int:
    return int(config.policy_delay)


def update_block(config, state: TrainState, draw):
    """`policy_delay` calls of `update` in one, on a state whose `step` is a multiple of it:
    the critic steps on `policy_delay` batches in turn, then the actor step on the last.
    `draw(state) -> (state, batch)` samples a minibatch (advancing the state's RNG), and is
    called where the caller of `update` would call it, so both paths give the same state.
    Without `update`'s `lax.cond`: on a GPU the conditional makes the host read its predicate
    back every update, which drains the queue of kernels.

    The target networks move only in the actor step, so every critic step of a block regresses
    on targets from the same networks: they are computed for all the block's batches in one
    pass (half the target-network kernels at policy_delay 2; the same numbers)."""
    batches, keys = [], []
    for _ in range(block_size(config)):
        state, batch = draw(state)
        rng, k_noise = jax.random.split(state.rng)  # where `critic_update` splits it
        state = state.replace(rng=rng)
        batches.append(batch)
        keys.append(k_noise)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *batches)
    targets = _targets(config, state, stacked, jnp.stack(keys))
    critic_metrics = []
    for i, batch in enumerate(batches):
        state, m = critic_step(config, state, batch, targets[i])
        critic_metrics.append(m)
    state, actor_metrics = actor_update(config, state, batches[-1])
    stacked_metrics = {k: jnp.stack([m[k] for m in critic_metrics]) for k in critic_metrics[0]}
    block = {k: critics.reduce_metric(k)(v, axis=0) for k, v in stacked_metrics.items()}
    return state, {**block, **actor_metrics}


# offline_train runs whole blocks when a chunk's length allows (see `_chunk`).
update.block = (block_size, update_block)
