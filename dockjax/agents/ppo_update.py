"""The PPO update: generalised advantage estimation, the clipped surrogate with its value and
entropy terms, and the epochs of minibatches one round trains (Table 3 of the paper).

An epoch whose predecessor's mean approximate KL exceeded `target_kl` is computed and its
result dropped (a select, not a `lax.cond`): on a GPU a conditional makes the host read its
predicate back every epoch, and at Table 3's learning rate the stop seldom fires. Under the
vmapped runs of `ppo.train` a conditional would be a select anyway.
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from dockjax import sharding
from dockjax.agents.networks import ValueMLP, actor_from_params

_LOG_2PI_E = math.log(2.0 * math.pi) + 1.0
# Scan steps per loop trip over an epoch's minibatches on a GPU: fewer trips, the same numbers
# (measured on an H100). Elsewhere 1: on a CPU a trip costs nothing next to the
# minibatch, and each unrolled copy adds to the compile (a toy PPO chunk: 15-20 s at 4, 10-15 s at 1).
MINIBATCH_UNROLL = 4


def minibatch_unroll() -> int:
    return MINIBATCH_UNROLL if jax.default_backend() == "gpu" else 1


@struct.dataclass
class Batch:
    """One round's transitions, flattened to (N, ...) and normalised."""

    obs: jax.Array  # actor input (noisy)
    clean_obs: jax.Array  # critic input
    action: jax.Array  # normalised action as sampled
    old_logp: jax.Array
    advantages: jax.Array
    returns: jax.Array
    # The starting actor's mean on `obs` (N, act_dim), where the config pulls the actor back
    # to it (anchor_coef > 0); None otherwise.
    anchor_mean: jax.Array | None = None



def critic_net(config) -> ValueMLP:
    return ValueMLP(tuple(config.critic_hidden_sizes), config.critic_activation)


def optimizer(config, lr) -> optax.GradientTransformation:
    adam = optax.adam(lr, eps=config.adam_eps)
    if config.max_grad_norm is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)


def gaussian_logp(mean, log_std, action):
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def entropy(log_std):
    return jnp.sum(log_std + 0.5 * _LOG_2PI_E)


def actor_mean(actor_params, obs_n):
    return actor_from_params(actor_params).apply({"params": actor_params}, obs_n)


def gae(rewards, values, next_values, terminated, truncated, gamma: float, lam: float):
    """Generalised advantage estimation over (T, B) arrays -> (advantages, returns).

    `next_values[t]` = V(next_clean_obs[t]), the terminal observation where an episode ended
    (auto-reset keeps it). A termination bootstraps nothing; a time-out bootstraps from that
    terminal value; either way the recursion stops at the boundary, because step t+1 already
    belongs to the next episode. The last step bootstraps from V of its next observation.
    """
    chex.assert_rank(rewards, 2)
    chex.assert_equal_shape([rewards, values, next_values, terminated, truncated])
    deltas = rewards + gamma * (1.0 - terminated) * next_values - values
    cont = 1.0 - jnp.maximum(terminated, truncated)

    def body(adv_next, x):
        delta, c = x
        adv = delta + gamma * lam * c * adv_next
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), (deltas, cont), reverse=True)
    return adv, adv + values


def anchor_kl(mean, anchor_mean, init_log_std: float):
    """Mean over samples of KL(N(mean, s) || N(anchor_mean, s)) at the starting sigma s: how far
    the actor's means have moved from the starting actor's, in units of its exploration noise."""
    chex.assert_equal_shape([mean, anchor_mean])
    sq = jnp.sum(jnp.square(mean - anchor_mean), axis=-1)
    return 0.5 * jnp.mean(sq) * math.exp(-2.0 * init_log_std)


def clipped_surrogate(ratio, advantages, clip_eps):
    """Per-sample PPO objective (to maximise): min(r A, clip(r, 1-e, 1+e) A). Its gradient in
    r vanishes where the clip is active on the pessimistic side."""
    return jnp.minimum(ratio * advantages, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages)


def loss(config, policy_params, critic_params, batch: Batch):
    """-> (total loss, metrics). `policy_params` = {"actor": ..., "log_std": ...}."""
    n = batch.obs.shape[0]
    chex.assert_shape([batch.old_logp, batch.advantages, batch.returns], (n,))
    mean = actor_mean(policy_params["actor"], batch.obs)
    chex.assert_equal_shape([mean, batch.action])
    log_std = policy_params["log_std"]
    logp = gaussian_logp(mean, log_std, batch.action)
    log_ratio = logp - batch.old_logp
    ratio = jnp.exp(log_ratio)
    adv = batch.advantages
    if config.normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = -jnp.mean(clipped_surrogate(ratio, adv, config.clip_eps))
    ent = entropy(log_std)
    v = critic_net(config).apply({"params": critic_params}, batch.clean_obs)
    chex.assert_shape(v, (n,))
    v_loss = 0.5 * jnp.mean(jnp.square(v - batch.returns))
    total = pg_loss - config.entropy_coef * ent + config.value_coef * v_loss
    anchor = {}
    if batch.anchor_mean is not None:
        anchor["anchor_kl"] = anchor_kl(mean, batch.anchor_mean, config.init_log_std)
        total = total + config.anchor_coef * anchor["anchor_kl"]
    metrics = {**anchor,
        "pg_loss": pg_loss,
        "v_loss": v_loss,
        "entropy": ent,
        # k3 estimator of KL(old || new): unbiased and never negative.
        "approx_kl": jnp.mean(ratio - 1.0 - log_ratio),
        "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > config.clip_eps).astype(jnp.float32)),
    }
    return total, jax.tree.map(jax.lax.stop_gradient, metrics)


def tree_where(pred, new, old):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)


def _epoch_fn(config, batch: Batch, train_actor, mesh):
    """`run_epoch(params, key) -> (params, mean metrics)`: one pass over `batch` in
    `num_minibatches` minibatches of a fresh permutation, one Adam step per network each."""
    n = batch.obs.shape[0]
    num_mb = config.num_minibatches
    mb_size = n // num_mb
    chex.assert_equal(mb_size * num_mb, n)
    actor_opt = optimizer(config, config.actor_lr)
    critic_opt = optimizer(config, config.critic_lr)
    grad_fn = jax.grad(functools.partial(loss, config), argnums=(0, 1), has_aux=True)

    def minibatch(params, mb):
        pp, cp, a_opt, c_opt = params
        (g_pp, g_cp), m = grad_fn(pp, cp, mb)
        upd, a_opt_new = actor_opt.update(g_pp, a_opt, pp)
        pp_new = optax.apply_updates(pp, upd)
        pp, a_opt = tree_where(train_actor, (pp_new, a_opt_new), (pp, a_opt))
        upd, c_opt = critic_opt.update(g_cp, c_opt, cp)
        cp = optax.apply_updates(cp, upd)
        return (pp, cp, a_opt, c_opt), m

    def run_epoch(params, k):
        perm = jax.random.permutation(k, n)
        mbs = jax.tree.map(lambda x: x[perm].reshape((num_mb, mb_size) + x.shape[1:]), batch)
        if mesh is not None:  # (num_mb, mb_size, ...): each minibatch split over 'data'
            mbs = jax.lax.with_sharding_constraint(mbs, sharding.batch_sharding(mesh, 1))
        params, m = jax.lax.scan(minibatch, params, mbs, unroll=minibatch_unroll())
        return params, jax.tree.map(jnp.mean, m)

    return run_epoch


def update(config, state, batch: Batch, key, train_actor, mesh=None):
    """All epochs of one round on `batch`; returns (state, metrics).

    Once an epoch's mean approximate KL exceeds `target_kl`, the remaining epochs are dropped
    (computed, their result discarded: no update, NaN metrics). While `train_actor` is False
    (critic warm-up) the actor and its optimiser state stay as they are. With a `mesh`, every minibatch (drawn
    by the same global permutation) is split over its 'data' axis.
    """
    run_epoch = _epoch_fn(config, batch, train_actor, mesh)
    metric_shape = jax.eval_shape(
        lambda p: run_epoch(p, key)[1],
        ({"actor": state.actor_params, "log_std": state.log_std}, state.critic_params,
         state.actor_opt_state, state.critic_opt_state),
    )

    skipped = jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), metric_shape)
    target_kl = config.target_kl

    def epoch(carry, k):
        params, stopped = carry
        new, m = run_epoch(params, k)
        params, m = tree_where(stopped, (params, skipped), (new, m))
        active = ~stopped
        if target_kl is not None:
            # NaN (a skipped epoch) compares False, so `stopped` never flips back.
            stopped = stopped | (m["approx_kl"] > target_kl)
        return (params, stopped), (m, active)

    params0 = (
        {"actor": state.actor_params, "log_std": state.log_std},
        state.critic_params, state.actor_opt_state, state.critic_opt_state,
    )
    keys = jax.random.split(key, config.update_epochs)
    ((pp, cp, a_opt, c_opt), _), (m, active) = jax.lax.scan(
        epoch, (params0, jnp.zeros((), bool)), keys
    )
    state = state.replace(
        actor_params=pp["actor"], log_std=pp["log_std"], critic_params=cp,
        actor_opt_state=a_opt, critic_opt_state=c_opt,
    )
    metrics = {k: jnp.nanmean(v) for k, v in m.items()}
    metrics["epochs_run"] = active.sum().astype(jnp.float32)
    metrics["epoch_kl"] = m["approx_kl"]  # (E,) NaN where skipped
    metrics["epoch_active"] = active  # (E,)
    return state, metrics


