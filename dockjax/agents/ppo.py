"""PPO fine-tuning (Table 3 of the paper), the whole round inside `jit`.

A round: `rollout.rollout_autoreset` collects `num_envs x rollout_steps` transitions with the
Gaussian policy N(actor(obs_n), exp(log_std)) in the normalised action space, GAE runs as a
reverse scan, then `update_epochs` epochs of `num_minibatches` minibatches, each epoch behind
a `lax.cond` so that the KL early stop skips work without leaving the jitted program. Many
rounds are one jitted loop (a chunk, `_rounds`); the host loop in `train` only logs,
checkpoints (orbax, through the offline learners' helpers) and draws progress.

The actor is the shared `networks.Actor` on NOISY observations, normalised with the
dataset's `Normalizer` carried over from the TD3BC policy file; the critic (3x128 LeakyReLU)
sees CLEAN observations, normalised with the same statistics. log sigma is a separate
state-independent vector, so the exported actor is the same parameter tree TD3BC wrote.

Data parallelism (`mesh=`, a `dockjax.sharding.data_mesh`): the chunk is jitted with in/out
shardings (GSPMD). The per-env leaves of the TrainState (`PER_ENV_FIELDS`: env states, policy
carry, running episode return and length, leading axis num_envs) are split over 'data', the
parameters, optimiser states, key and a reward hook's state replicated. Each round's flattened
batch is gathered once (replicated), every epoch's permutation is drawn over the global
(rollout_steps * num_envs) batch exactly as on one device, and each minibatch is split over
'data' again, so the compiler computes the gradients data-parallel and all-reduces them. The
program keeps its one-device meaning: N devices give one device's numbers up to the order of
float summation. `mesh=None` is the plain single-device program.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import struct

from dockjax import normalization, progress, rollout, sharding
from dockjax.agents import offline_train as ot
from dockjax.agents import policy_io
from dockjax.agents.networks import Actor, ValueMLP, actor_from_params
from dockjax.normalization import Normalizer

ALGO = "ppo"
_LOG_2PI_E = math.log(2.0 * math.pi) + 1.0


def default_config() -> ml_collections.ConfigDict:
    """Table 3 of the paper; fields marked [D] are our choices where the paper is silent."""
    c = ml_collections.ConfigDict()
    c.gamma = 0.99
    c.gae_lambda = 1.0
    c.clip_eps = 0.05
    c.target_kl = 0.05  # None: no early stop
    c.entropy_coef = 0.005
    c.value_coef = 0.5  # [D] separate optimisers, so this only rescales the critic's gradient
    c.actor_lr = 2e-6
    c.critic_lr = 2e-6
    c.adam_eps = 1e-5  # [D] the common PPO choice
    c.max_grad_norm = 0.5  # [D] per network (actor with log sigma, critic); None: off
    c.num_minibatches = 4
    c.update_epochs = 16
    c.steps_per_round = 40_000
    c.num_envs = 1000  # [D] x rollout_steps = steps_per_round
    c.rollout_steps = 40
    c.rounds = 842  # includes the critic warm-up rounds
    c.critic_warmup_rounds = 0  # rounds that fit only the critic, on the frozen actor's rollouts
    c.normalize_advantages = True  # [D] per minibatch
    c.init_log_std = -1.2
    c.actor_hidden_sizes = (512, 256)  # used only when starting from scratch
    c.critic_hidden_sizes = (128, 128, 128)
    c.critic_activation = "leaky_relu"
    # [D] Speed only, the same arithmetic (tested): how a KL-stopped epoch is skipped. "cond"
    # branches around it (no work); "mask" computes it and keeps the old parameters, which
    # spares a GPU the host read of each epoch's predicate when, as with Table 3's small
    # learning rate, the stop seldom fires.
    c.kl_stop_by = "mask"
    c.minibatch_unroll = 4  # [D] unroll of the scan over an epoch's minibatches (speed only)
    # [D] precision of the update's float32 matmuls on a GPU (offline_train.MATMUL_PRECISIONS);
    # the rollout (the physics) keeps JAX's default. The CPU computes in float32 whatever it says.
    c.matmul_precision = ml_collections.config_dict.placeholder(str)  # None until set
    return c


KL_STOP_MODES = ("cond", "mask")


def validate(config) -> None:
    if config.num_envs * config.rollout_steps != config.steps_per_round:
        raise ValueError(
            f"num_envs * rollout_steps = {config.num_envs} * {config.rollout_steps} != "
            f"steps_per_round = {config.steps_per_round}"
        )
    if config.steps_per_round % config.num_minibatches:
        raise ValueError(
            f"steps_per_round {config.steps_per_round} is not divisible by num_minibatches "
            f"{config.num_minibatches}"
        )
    if not 0 <= config.critic_warmup_rounds <= config.rounds:
        raise ValueError("critic_warmup_rounds must be in [0, rounds]")
    if config.kl_stop_by not in KL_STOP_MODES:
        raise ValueError(f"config.kl_stop_by = {config.kl_stop_by!r}: one of {KL_STOP_MODES}")
    unroll = config.minibatch_unroll
    if not isinstance(unroll, int) or isinstance(unroll, bool) or unroll < 1:
        raise ValueError(f"config.minibatch_unroll = {unroll!r}: must be an integer >= 1")
    ot.check_matmul_precision(config)


@struct.dataclass
class TrainState:
    actor_params: dict  # the shared Actor's tree: exported unchanged
    log_std: jax.Array  # (act_dim,) in the normalised action space
    critic_params: dict
    actor_opt_state: optax.OptState  # over {"actor": actor_params, "log_std": log_std}
    critic_opt_state: optax.OptState
    env_state: object  # batched env state (B,): rollouts chain across rounds
    carry: jax.Array  # (B,) policy carry; the actor ignores it
    ep_return: jax.Array  # (B,) return so far of each env's running episode
    ep_length: jax.Array  # (B,) int32
    step: jax.Array  # int32 rounds done (the checkpoint step)
    rng: jax.Array
    # A reward hook's own state (e.g. the AMP discriminator), checkpointed with the rest;
    # None (an empty subtree) without a hook.
    aux: object = None


@struct.dataclass
class Batch:
    """One round's transitions, flattened to (N, ...) and normalised."""

    obs: jax.Array  # actor input (noisy)
    clean_obs: jax.Array  # critic input
    action: jax.Array  # normalised action as sampled
    old_logp: jax.Array
    advantages: jax.Array
    returns: jax.Array


# --------------------------------------------------------------------------------------------
# Networks and the policy


def _critic(config) -> ValueMLP:
    return ValueMLP(tuple(config.critic_hidden_sizes), config.critic_activation)


def _optimizer(config, lr) -> optax.GradientTransformation:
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


def _mean_n(actor_params, obs_n):
    return actor_from_params(actor_params).apply({"params": actor_params}, obs_n)


def make_policy(deterministic: bool = False) -> rollout.Policy:
    """The rollout policy; its params are (actor_params, log_std, normalizer).

    Sampling happens in the normalised action space (where sigma is meaningful for all eight
    dimensions alike); the env gets the denormalised action.
    """

    def policy(params, carry, env_state, key):
        actor_params, log_std, normalizer = params
        mean = _mean_n(actor_params, normalizer.normalize_obs(env_state.obs))
        if deterministic:
            a_n = mean
        else:
            a_n = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
        return normalizer.denormalize_action(a_n), carry

    return policy


def _reset_carry(params, env_state):
    del params, env_state
    return jnp.zeros((), jnp.float32)


def mean_action(state: TrainState, normalizer: Normalizer, raw_obs):
    """The policy's mean in raw action units, (..., obs_dim) -> (..., act_dim)."""
    return policy_io.actor_apply(state.actor_params, normalizer, raw_obs)


# --------------------------------------------------------------------------------------------
# Init


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _fresh_actor(hidden_sizes, obs_dim, act_dim, key):
    actor = Actor(action_dim=act_dim, hidden_sizes=hidden_sizes)
    return actor.init(key, jnp.zeros((1, obs_dim)))["params"]


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init_state(config, env, key, actor_params) -> TrainState:
    # One jitted program keyed on (config, env, actor shapes): eager init would compile every
    # random and optimiser op on its own, and a fresh run and a resumed one share it.
    obs_dim = int(env.observation_size)
    key, k_critic, k_reset = jax.random.split(key, 3)
    critic_params = _critic(config).init(k_critic, jnp.zeros((1, obs_dim)))["params"]
    log_std = jnp.full((int(env.action_size),), config.init_log_std, jnp.float32)
    env_state = jax.vmap(env.reset)(jax.random.split(k_reset, config.num_envs))
    n = config.num_envs
    return TrainState(
        actor_params=actor_params,
        log_std=log_std,
        critic_params=critic_params,
        actor_opt_state=_optimizer(config, config.actor_lr).init(
            {"actor": actor_params, "log_std": log_std}
        ),
        critic_opt_state=_optimizer(config, config.critic_lr).init(critic_params),
        env_state=env_state,
        carry=jnp.zeros((n,), jnp.float32),
        ep_return=jnp.zeros((n,), jnp.float32),
        ep_length=jnp.zeros((n,), jnp.int32),
        step=jnp.zeros((), jnp.int32),
        rng=key,
    )


def init(config, env, key, actor_params=None, aux=None) -> TrainState:
    """A fresh run: `actor_params` (e.g. from TD3BC) or a new actor, a new critic, and
    `num_envs` freshly reset envs; `aux` is a reward hook's initial state."""
    config = ot._freeze(config)
    validate(config)
    obs_dim, act_dim = int(env.observation_size), int(env.action_size)
    key, k_actor = jax.random.split(key)
    if actor_params is None:
        actor_params = _fresh_actor(tuple(config.actor_hidden_sizes), obs_dim, act_dim, k_actor)
    actor_params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), actor_params)
    chex.assert_shape(actor_params["hidden_0"]["kernel"], (obs_dim, None))
    chex.assert_shape(actor_params["out"]["kernel"], (None, act_dim))
    return _init_state(config, env, key, actor_params).replace(aux=aux)


def load_init_policy(path: str, env):
    """(actor_params, normalizer, meta) of a TD3BC/IQL/BC policy file, checked against env."""
    return policy_io.load_policy(path, obs_dim=env.observation_size, act_dim=env.action_size)


def init_from_policy(path: str, config, env, key) -> tuple[TrainState, Normalizer]:
    """Start from an exported offline policy: its actor as the PPO mean, its normaliser for
    everything (so the first rollout's mean action is exactly the offline actor's)."""
    actor_params, normalizer, _ = load_init_policy(path, env)
    return init(config, env, key, actor_params), normalizer


# --------------------------------------------------------------------------------------------
# Advantages and losses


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


def clipped_surrogate(ratio, advantages, clip_eps):
    """Per-sample PPO objective (to maximise): min(r A, clip(r, 1-e, 1+e) A). Its gradient in
    r vanishes where the clip is active on the pessimistic side."""
    return jnp.minimum(ratio * advantages, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages)


def loss(config, policy_params, critic_params, batch: Batch):
    """-> (total loss, metrics). `policy_params` = {"actor": ..., "log_std": ...}."""
    n = batch.obs.shape[0]
    chex.assert_shape([batch.old_logp, batch.advantages, batch.returns], (n,))
    mean = _mean_n(policy_params["actor"], batch.obs)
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
    v = _critic(config).apply({"params": critic_params}, batch.clean_obs)
    chex.assert_shape(v, (n,))
    v_loss = 0.5 * jnp.mean(jnp.square(v - batch.returns))
    total = pg_loss - config.entropy_coef * ent + config.value_coef * v_loss
    metrics = {
        "pg_loss": pg_loss,
        "v_loss": v_loss,
        "entropy": ent,
        # k3 estimator of KL(old || new): unbiased and never negative.
        "approx_kl": jnp.mean(ratio - 1.0 - log_ratio),
        "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > config.clip_eps).astype(jnp.float32)),
    }
    return total, jax.tree.map(jax.lax.stop_gradient, metrics)


def _tree_where(pred, new, old):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)


def update(config, state: TrainState, batch: Batch, key, train_actor, mesh=None):
    """All epochs of one round on `batch`; returns (state, metrics).

    Once an epoch's mean approximate KL exceeds `target_kl`, the remaining epochs are skipped
    (`lax.cond`, so no work and no update). While `train_actor` is False (critic warm-up)
    the actor and its optimiser state stay as they are. With a `mesh`, every minibatch (drawn
    by the same global permutation) is split over its 'data' axis.
    """
    n = batch.obs.shape[0]
    num_mb = config.num_minibatches
    mb_size = n // num_mb
    chex.assert_equal(mb_size * num_mb, n)
    actor_opt = _optimizer(config, config.actor_lr)
    critic_opt = _optimizer(config, config.critic_lr)
    grad_fn = jax.grad(functools.partial(loss, config), argnums=(0, 1), has_aux=True)

    def minibatch(params, mb):
        pp, cp, a_opt, c_opt = params
        (g_pp, g_cp), m = grad_fn(pp, cp, mb)
        upd, a_opt_new = actor_opt.update(g_pp, a_opt, pp)
        pp_new = optax.apply_updates(pp, upd)
        pp, a_opt = _tree_where(train_actor, (pp_new, a_opt_new), (pp, a_opt))
        upd, c_opt = critic_opt.update(g_cp, c_opt, cp)
        cp = optax.apply_updates(cp, upd)
        return (pp, cp, a_opt, c_opt), m

    def run_epoch(params, k):
        perm = jax.random.permutation(k, n)
        mbs = jax.tree.map(lambda x: x[perm].reshape((num_mb, mb_size) + x.shape[1:]), batch)
        if mesh is not None:  # (num_mb, mb_size, ...): each minibatch split over 'data'
            mbs = jax.lax.with_sharding_constraint(mbs, sharding.batch_sharding(mesh, 1))
        params, m = jax.lax.scan(minibatch, params, mbs, unroll=config.minibatch_unroll)
        return params, jax.tree.map(jnp.mean, m)

    metric_shape = jax.eval_shape(
        lambda p: run_epoch(p, key)[1],
        ({"actor": state.actor_params, "log_std": state.log_std}, state.critic_params,
         state.actor_opt_state, state.critic_opt_state),
    )

    def skip_epoch(params, k):
        del k
        return params, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), metric_shape)

    target_kl = config.target_kl

    def masked_epoch(stopped, params, k):
        new, m = run_epoch(params, k)
        _, skipped = skip_epoch(params, k)
        return _tree_where(stopped, (params, skipped), (new, m))

    def epoch(carry, k):
        params, stopped = carry
        if config.kl_stop_by == "mask":
            params, m = masked_epoch(stopped, params, k)
        else:
            params, m = jax.lax.cond(stopped, skip_epoch, run_epoch, params, k)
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


# --------------------------------------------------------------------------------------------
# One round, chunks of rounds


def collect(config, env, normalizer: Normalizer, state: TrainState, deterministic: bool = False):
    """One rollout of `rollout_steps` from the state's envs -> (state, trajectory)."""
    policy = make_policy(deterministic)
    k_roll, rng = jax.random.split(state.rng)
    env_state, carry, _, traj = rollout.rollout_autoreset(
        env, policy, (state.actor_params, state.log_std, normalizer), state.carry,
        state.env_state, k_roll, config.rollout_steps, _reset_carry,
    )
    return state.replace(env_state=env_state, carry=carry, rng=rng), traj


def make_batch(config, normalizer: Normalizer, state: TrainState, traj: rollout.Trajectory):
    """Normalise, evaluate the critic and the behaviour log-probs, run GAE, flatten."""
    t, b = traj.reward.shape
    obs_n = normalizer.normalize_obs(traj.obs)
    clean_n = normalizer.normalize_obs(traj.clean_obs)
    next_clean_n = normalizer.normalize_obs(traj.next_clean_obs)
    # The policy emitted denormalised actions; recover the sampled normalised ones and score
    # them with the (unchanged) behaviour params, so the first epoch's ratio is exactly 1.
    act_n = normalizer.normalize_action(traj.action)
    old_logp = gaussian_logp(_mean_n(state.actor_params, obs_n), state.log_std, act_n)
    critic = _critic(config)
    values = critic.apply({"params": state.critic_params}, clean_n)
    next_values = critic.apply({"params": state.critic_params}, next_clean_n)
    adv, ret = gae(traj.reward, values, next_values, traj.terminated, traj.truncated,
                   config.gamma, config.gae_lambda)
    flat = lambda x: x.reshape((t * b,) + x.shape[2:])
    batch = Batch(obs=flat(obs_n), clean_obs=flat(clean_n), action=flat(act_n),
                  old_logp=flat(old_logp), advantages=flat(adv), returns=flat(ret))
    batch = jax.tree.map(jax.lax.stop_gradient, batch)
    resid = ret - values
    explained_var = 1.0 - jnp.var(resid) / (jnp.var(ret) + 1e-8)
    return batch, {"value_mean": values.mean(), "explained_var": explained_var,
                   "adv_std": adv.std()}


def _episode_stats(state: TrainState, traj: rollout.Trajectory):
    """Carry each env's running return across the round; sum up the episodes that ended."""

    def body(c, x):
        ret, length, sums = c
        r, term, trunc, succ = x
        ret, length = ret + r, length + 1
        done = jnp.maximum(term, trunc) > 0
        d = done.astype(jnp.float32)
        sums = sums + jnp.stack([
            d.sum(), (d * ret).sum(), (d * length).sum(), (d * (succ > 0)).sum(),
        ])
        return (jnp.where(done, 0.0, ret), jnp.where(done, 0, length), sums), None

    (ret, length, sums), _ = jax.lax.scan(
        body, (state.ep_return, state.ep_length, jnp.zeros(4)),
        (traj.reward, traj.terminated, traj.truncated, traj.success),
    )
    stats = {"episodes": sums[0], "return_sum": sums[1], "length_sum": sums[2],
             "success_sum": sums[3]}
    return state.replace(ep_return=ret, ep_length=length), stats


def train_round(config, env, normalizer: Normalizer, state: TrainState, reward_hook=None,
                hook_data=None, mesh=None, critic_warmup_rounds=None, hook_on=None):
    """Collect, estimate advantages, update: one round -> (state, metrics).

    `reward_hook(state.aux, hook_data, traj, key) -> (aux, rewards (T, B), metrics)`, when
    given, replaces the rewards that GAE sees (e.g. `amp.RewardHook`: task reward mixed with
    a style reward, plus a discriminator update). Episode returns and `reward_mean` stay the
    env's task reward, so runs with and without a hook compare on the same scale. `mesh`:
    see the module docstring (the state must already be placed with `place_state`).
    `critic_warmup_rounds`, when given (it may be traced), replaces the config's, so that runs
    differing only in their warm-up can share one vmapped program (`train_group`). `hook_on`,
    when given (a traced bool), keeps the hook's effects only where it is true: where it is
    false the round is exactly one without a hook (its rewards, RNG stream and `aux`), so runs
    with and without a hook can share one program too.
    """
    # The named scopes label the kernels of a profile (bench/profile_ppo.py).
    with jax.named_scope("rollout"):
        state, traj = collect(config, env, normalizer, state)
    state, ep = _episode_stats(state, traj)
    train_traj, hook_metrics = traj, {}
    if reward_hook is not None:
        rng, k_hook = jax.random.split(state.rng)
        with jax.named_scope("reward_hook"):
            aux, rewards, hook_metrics = reward_hook(state.aux, hook_data, traj, k_hook)
        chex.assert_equal_shape([rewards, traj.reward])
        if hook_on is not None:
            aux, rng = _tree_where(hook_on, (aux, rng), (state.aux, state.rng))
            rewards = jnp.where(hook_on, rewards, traj.reward)
        state = state.replace(aux=aux, rng=rng)
        train_traj = traj.replace(reward=rewards)
    # `collect` moved only the envs: the params are still the behaviour policy's.
    with jax.named_scope("advantages"):
        batch, value_stats = make_batch(config, normalizer, state, train_traj)
    if mesh is not None:
        # The flattened (T * B) batch interleaves every device's envs: gather it once, so that
        # each epoch's global permutation is a local gather (into minibatches split again).
        batch = jax.lax.with_sharding_constraint(batch, sharding.replicated(mesh))
    rng, k_update = jax.random.split(state.rng)
    if critic_warmup_rounds is None:
        critic_warmup_rounds = config.critic_warmup_rounds
    train_actor = state.step >= critic_warmup_rounds
    with jax.named_scope("update"), ot.matmul_precision_scope(config):
        state, m = update(config, state.replace(rng=rng), batch, k_update, train_actor, mesh)
    state = state.replace(step=state.step + 1)
    m.pop("epoch_kl")
    m.pop("epoch_active")
    metrics = {**m, **value_stats, **ep,
               "reward_mean": traj.reward.mean(),
               "sigma_mean": jnp.exp(state.log_std).mean(),
               "actor_trained": train_actor.astype(jnp.float32)}
    metrics.update({f"terms/{k}": v.mean() for k, v in traj.terms.items()})
    metrics.update(hook_metrics)
    return state, metrics


def _rounds(round_fn, state, num_rounds, capacity: int):
    """`num_rounds` (traced, at most `capacity`) rounds of `round_fn(state) -> (state, metrics)`
    -> (state, metrics stacked to (capacity, ...), rows from num_rounds on zero).

    One compiled program serves every chunk length up to `capacity`, so a run's last, shorter
    chunk (842 rounds in chunks of 50 ends with 42) does not compile again: in an H200
    fine-tune that recompile cost about 16 s. The loop's trip count is traced, so it is a while loop, whose
    per-trip host round trip is nothing beside a round.
    """
    shapes = jax.eval_shape(lambda s: round_fn(s)[1], state)
    rows = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), shapes)

    def body(i, carry):
        s, rows = carry
        s, m = round_fn(s)
        return s, jax.tree.map(lambda r, v: r.at[i].set(v), rows, m)

    return jax.lax.fori_loop(0, num_rounds, body, (state, rows))


@functools.partial(jax.jit, static_argnums=(0, 1, 4, 5))
def _train_chunk(config, env, normalizer, state, capacity, reward_hook, hook_data, num_rounds):
    return _rounds(lambda s: train_round(config, env, normalizer, s, reward_hook, hook_data),
                   state, num_rounds, capacity)


def _chunk_length(num_rounds: int, capacity: int | None) -> tuple[int, int]:
    n, cap = int(num_rounds), int(capacity or num_rounds)
    if not 1 <= n <= cap:
        raise ValueError(f"num_rounds = {n}: must be in [1, capacity = {cap}]")
    return n, cap


def _first_rows(metrics, n: int, cap: int):
    if n == cap:
        return metrics
    return jax.tree.map(lambda x: x[:n], metrics)


# The TrainState leaves with a leading num_envs axis: split over 'data' under a mesh.
PER_ENV_FIELDS = ("env_state", "carry", "ep_return", "ep_length")


def state_shardings(mesh) -> TrainState:
    """A TrainState of shardings, a pytree prefix of any TrainState: `PER_ENV_FIELDS` split on
    'data' (leading axis), everything else (params, optimiser states, step, key, aux)
    replicated."""
    rep, bat = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    fields = {f.name: (bat if f.name in PER_ENV_FIELDS else rep)
              for f in dataclasses.fields(TrainState)}
    return TrainState(**fields)


def check_mesh(config, mesh) -> None:
    """num_envs (the state's split axis) and the minibatch size must divide over the mesh."""
    k = sharding.num_shards(mesh)
    mb_size = config.steps_per_round // config.num_minibatches
    if config.num_envs % k or mb_size % k:
        raise ValueError(
            f"num_envs {config.num_envs} and the minibatch size {mb_size} must both be "
            f"divisible by the {k} devices of the '{sharding.AXIS}' mesh axis")


def place_state(state: TrainState, mesh) -> TrainState:
    """Put a TrainState (fresh, restored, or placed on another mesh) onto `mesh`: per-env
    leaves split over 'data', the rest replicated. A no-op for leaves already there."""
    n = int(state.ep_return.shape[0])
    sharding.check_divisible(n, mesh)
    return jax.device_put(state, state_shardings(mesh))


@functools.cache
def _sharded_train_chunk(mesh):
    # One jit object per mesh (equal meshes hash alike), so chunks hit its compile cache.
    rep, st = sharding.replicated(mesh), state_shardings(mesh)

    def chunk(config, env, normalizer, state, capacity, reward_hook, hook_data, num_rounds):
        return _rounds(
            lambda s: train_round(config, env, normalizer, s, reward_hook, hook_data, mesh),
            state, num_rounds, capacity)

    return jax.jit(chunk, static_argnums=(0, 1, 4, 5), in_shardings=(rep, st, rep, rep),
                   out_shardings=(st, rep))


def train_chunk(config, env, normalizer: Normalizer, state: TrainState, num_rounds: int,
                reward_hook=None, hook_data=None, mesh=None, capacity: int | None = None):
    """`num_rounds` rounds as one jitted program -> (state, per-round metrics stacked (R,)).
    `reward_hook` must be hashable (it is static); `hook_data` is traced. `capacity` (default
    num_rounds) is the longest chunk the compiled program serves: the host loop passes its
    chunk length, so that the last, shorter chunk reuses the program (`_rounds`).

    With `mesh` (`dockjax.sharding.data_mesh`), the chunk runs data-parallel over its 'data'
    axis (see the module docstring); the state is placed with `place_state` (a no-op when
    it already is) and comes back placed the same way, the metrics replicated.
    """
    config = ot._freeze(config)
    n, cap = _chunk_length(num_rounds, capacity)
    if mesh is None:
        state, metrics = _train_chunk(config, env, normalizer, state, cap, reward_hook, hook_data,
                                      jnp.int32(n))
        return state, _first_rows(metrics, n, cap)
    check_mesh(config, mesh)
    normalizer, hook_data = sharding.replicate((normalizer, hook_data), mesh)
    state, metrics = _sharded_train_chunk(mesh)(config, env, normalizer, place_state(state, mesh),
                                                cap, reward_hook, hook_data, jnp.int32(n))
    return state, _first_rows(metrics, n, cap)


def summarize_chunk(metrics: dict) -> dict[str, float | None]:
    """Per-round metrics of a chunk -> one record: episode statistics pooled over the
    episodes that ended in the chunk, the rest averaged over rounds."""
    m = {k: np.asarray(v, np.float64) for k, v in metrics.items()}
    episodes = m.pop("episodes").sum()
    sums = {k: m.pop(k).sum() for k in ("return_sum", "length_sum", "success_sum")}
    out = {k: ot._json_value(np.nanmean(v)) if np.isfinite(v).any() else None for k, v in m.items()}
    out["episodes"] = float(episodes)
    per = (lambda s: float(s / episodes)) if episodes > 0 else (lambda s: None)
    out["episode_return"] = per(sums["return_sum"])
    out["episode_length"] = per(sums["length_sum"])
    out["success_rate"] = per(sums["success_sum"])
    return out


def export_policy(path: str, state: TrainState, normalizer: Normalizer, meta: dict | None = None):
    """The fine-tuned mean actor as a policy file (log sigma kept in the meta only)."""
    meta = {"algo": ALGO, "rounds": int(state.step),
            "log_std": [float(x) for x in np.asarray(state.log_std)], **(meta or {})}
    policy_io.save_policy(path, state.actor_params, normalizer, meta)


# --------------------------------------------------------------------------------------------
# Host loop


def _checkpoint_view(state: TrainState) -> TrainState:
    # Orbax refuses zero-size arrays, and MJX's Data holds some: leave them out (None is an
    # empty subtree) and take them back from the freshly built template on restore.
    return state.replace(env_state=jax.tree.map(
        lambda x: x if np.size(x) else None, state.env_state))


def _from_checkpoint_view(view: TrainState, template: TrainState) -> TrainState:
    env_state = jax.tree.map(lambda t, v: t if v is None else v, template.env_state,
                             view.env_state)
    return view.replace(env_state=env_state)


def _fmt(record: dict, key: str) -> str:
    return "n/a" if record.get(key) is None else f"{record[key]:.4g}"


def _chunk_record(config, step: int, metrics: dict, chunk_rate: float, t_start: float) -> dict:
    return {"step": step, "env_steps": step * config.steps_per_round, **summarize_chunk(metrics),
            "env_steps_per_s": chunk_rate, "wall_s": time.perf_counter() - t_start}


def _progress_line(tag: str, record: dict, total: int, left: float | None) -> str:
    fmt = functools.partial(_fmt, record)
    step = record["step"]
    return (f"{tag} {progress.bar(step, total)} round {step}/{total} "
            f"{record['env_steps'] / 1e6:.2f}M steps {record['env_steps_per_s']:.0f} steps/s "
            f"ETA {progress.eta(left)} return {fmt('episode_return')} "
            f"success {fmt('success_rate')} entropy {fmt('entropy')} "
            f"kl {fmt('approx_kl')} epochs {fmt('epochs_run')} "
            f"critic EV {fmt('explained_var')} V {fmt('value_mean')}"
            + (f" eval {record['eval/success']:.3f}" if "eval/success" in record else ""))


def _starting_actor(env, init_policy_file: str | None, normalizer: Normalizer | None):
    """(actor params or None for a fresh actor, normaliser) of a run: a policy file brings
    both; otherwise the given normaliser, or an identity one."""
    if init_policy_file is not None:
        if normalizer is not None:
            raise ValueError("init_policy_file brings its own normalizer; pass one or the other")
        actor_params, normalizer, _ = load_init_policy(init_policy_file, env)
        return actor_params, normalizer
    if normalizer is None:
        normalizer = normalization.identity(env.observation_size, env.action_size)
    return None, normalizer


def _chunk_what(config, capacity: int, runs: int = 1) -> str:
    side = f", {runs} runs side by side" if runs > 1 else ""
    return (f"the chunk program (up to {capacity} rounds of {config.num_envs} envs x "
            f"{config.rollout_steps} steps{side})")


def _checkpoint_config(config) -> ml_collections.ConfigDict:
    # `rounds` only says where to stop: a run may be extended without refusing its checkpoint.
    # The speed-only fields give the same run either way, so a run may resume with other ones.
    c = ml_collections.ConfigDict(config.to_dict())
    for key in ("rounds", "kl_stop_by", "minibatch_unroll"):
        del c[key]
    return c


def train(
    config,
    env,
    workdir: str,
    init_policy_file: str | None = None,
    normalizer: Normalizer | None = None,
    seed: int = 0,
    chunk_rounds: int = 10,
    log_every: int = 1,
    checkpoint_every: int = 1,
    max_to_keep: int = 3,
    eval_fn: Callable | None = None,
    eval_every: int = 10,
    export_path: str | None = None,
    print_fn: Callable = print,
    reward_hook: Callable | None = None,
    hook_aux=None,
    hook_data=None,
    mesh=None,
) -> tuple[TrainState, Normalizer]:
    """Run PPO until `config.rounds` rounds are done, resuming from `workdir`'s latest
    checkpoint (same round count, same RNG stream, same env states).

    The actor starts from `init_policy_file` (with its normaliser) when given, else fresh
    (with `normalizer`, or an identity one). `log_every`, `checkpoint_every`, `eval_every`
    count chunks of `chunk_rounds` rounds; the last chunk is always logged, checkpointed and
    evaluated. `eval_fn(actor_params, normalizer) -> success rate` is logged as
    `eval/success`. The final mean actor is exported to `export_path` (default
    `workdir/policy.npz`). `reward_hook` (hashable), its initial state `hook_aux` and its
    data `hook_data` go to `train_round`; the hook's state is checkpointed, its own config is
    not checked on resume. With `mesh` (`dockjax.sharding.data_mesh()`), every chunk runs
    data-parallel over its devices (`train_chunk`); a checkpoint holds plain arrays, so a run
    may resume on another device count. Returns (state, normalizer).
    """
    config = ot._freeze(config)
    validate(config)
    if mesh is not None:
        check_mesh(config, mesh)
    chunk_rounds = int(chunk_rounds)
    if chunk_rounds <= 0:
        raise ValueError("chunk_rounds must be positive")
    total = int(config.rounds)
    actor_params, normalizer = _starting_actor(env, init_policy_file, normalizer)
    ckpt_config = _checkpoint_config(config)

    os.makedirs(workdir, exist_ok=True)
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    mngr = ot.checkpoint_manager(workdir, max_to_keep)
    scalar, close_tb = None, None
    try:
        resuming = mngr.latest_step() is not None
        if resuming:  # fail fast, before resetting (and compiling) the envs
            ot.check_checkpoint(mngr, ALGO, ckpt_config, normalizer, seed)
        state = init(config, env, jax.random.PRNGKey(seed), actor_params, hook_aux)
        scalar, close_tb = ot._open_tensorboard(os.path.join(workdir, "tb"))
        if resuming:
            view = ot.restore_checkpoint(mngr, ALGO, ckpt_config, _checkpoint_view(state),
                                         normalizer, seed)
            state = _from_checkpoint_view(view, state)
            print_fn(f"[{ALGO}] resuming from round {int(state.step)} of {total} ({workdir})")
        else:
            print_fn(f"[{ALGO}] no checkpoint yet in {workdir}, starting fresh")
        if mesh is not None:
            state = place_state(state, mesh)
        step = int(state.step)
        ot._truncate_metrics(metrics_path, step)

        rate, chunks_run, t_start = None, 0, time.perf_counter()
        chunk_fn = None
        if mesh is None and step < total:
            chunk_fn = progress.compiled(
                _train_chunk, (config, env, normalizer, state, chunk_rounds, reward_hook, hook_data,
                               jnp.int32(1)),
                _chunk_what(config, chunk_rounds), lambda m: print_fn(f"[{ALGO}] {m}"),
                static_argnums=(0, 1, 4, 5))

        def run_chunk(state, n):
            if chunk_fn is None:
                return train_chunk(config, env, normalizer, state, n, reward_hook, hook_data, mesh,
                                   capacity=chunk_rounds)
            n, cap = _chunk_length(n, chunk_rounds)
            state, metrics = chunk_fn(config, env, normalizer, state, cap, reward_hook, hook_data,
                                      jnp.int32(n))
            return state, _first_rows(metrics, n, cap)

        def evaluates(step):
            due = math.ceil(step / chunk_rounds) % eval_every == 0 or step >= total
            return eval_fn is not None and due

        # chunk k+1 is queued before chunk k's metrics are read
        chunks = ot.overlapped_chunks(run_chunk, state, step, total, chunk_rounds, evaluates)
        for state, metrics, n, step, dt, evaluate in chunks:
            chunk_idx = math.ceil(step / chunk_rounds)
            last = step >= total
            chunk_rate = n * config.steps_per_round / max(dt, 1e-9)
            chunks_run += 1
            rate = progress.update_rate(rate, chunk_rate, chunks_run)

            record = _chunk_record(config, step, metrics, chunk_rate, t_start)
            if evaluate:
                record["eval/success"] = float(eval_fn(state.actor_params, normalizer))
            ot.write_record(metrics_path, scalar, ALGO, record)

            if chunk_idx % log_every == 0 or last:
                left = None if rate is None else (total - step) * config.steps_per_round / rate
                print_fn(_progress_line(f"[{ALGO}]", record, total, left))
            if chunk_idx % checkpoint_every == 0 or last:
                ot.save_checkpoint(mngr, ALGO, ckpt_config, _checkpoint_view(state), normalizer,
                                   seed)
        if int(state.step) != step:  # the host counted rounds without reading the device
            raise RuntimeError(f"state.step {int(state.step)} != {step} counted on the host")
    finally:
        mngr.wait_until_finished()
        mngr.close()
        if close_tb is not None:
            close_tb()
    export_policy(export_path or os.path.join(workdir, "policy.npz"), state, normalizer,
                  {"seed": int(seed), "init_policy_file": init_policy_file})
    return state, normalizer


# --------------------------------------------------------------------------------------------
# Runs in lockstep


@functools.partial(jax.jit, static_argnums=(0, 1, 5, 8))
def _train_group_chunk(config, env, normalizer, states, warmups, capacity, num_rounds, predock=None,
                       reward_hook=None, hook_data=None, hook_on=None):
    """`predock` (K,) bools, or None for every run on `env`'s own task; `hook_on` (K,) bools,
    or None for the hook (if any) on in every run."""
    def one_run(state, warmup, task, on):
        run_env = env if task is None else env.with_task_flag(task)
        return _rounds(
            lambda s: train_round(config, run_env, normalizer, s, reward_hook, hook_data,
                                  critic_warmup_rounds=warmup, hook_on=on),
            state, num_rounds, capacity)

    axes = (0, 0, None if predock is None else 0, None if hook_on is None else 0)
    return jax.vmap(one_run, in_axes=axes)(states, warmups, predock, hook_on)


def compile_chunk(config, env, chunk_rounds: int, warmup_rounds: list[int] | None = None,
                  eps: float = normalization.DEFAULT_EPS) -> None:
    """Compile, from shapes alone, the chunk program that `train` (no `warmup_rounds`) or
    `train_group` (one warm-up per run) will call for a run from an offline policy, with no
    reward hook and no mesh. The pipeline calls it in a thread during the offline stage, whose
    host idles while the device trains: the fine-tune's first chunk then finds it compiled.
    `eps` is the normaliser's (a static field, so part of the program's key)."""
    config = ot._freeze(config)
    validate(config)
    obs_dim, act_dim = int(env.observation_size), int(env.action_size)
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
    actor = jax.eval_shape(lambda k: _fresh_actor(tuple(config.actor_hidden_sizes), obs_dim,
                                                   act_dim, k), jax.random.PRNGKey(0))
    state = jax.eval_shape(lambda k, a: _init_state(config, env, k, a), jax.random.PRNGKey(0), actor)
    normalizer = Normalizer(obs_mean=f32(obs_dim), obs_std=f32(obs_dim), act_mean=f32(act_dim),
                            act_std=f32(act_dim), eps=float(eps))
    n = jax.ShapeDtypeStruct((), jnp.int32)
    cap = int(chunk_rounds)
    if warmup_rounds is None:
        _train_chunk.lower(config, env, normalizer, state, cap, None, None, n).compile()
        return
    k = len(warmup_rounds)
    stacked = jax.tree.map(lambda x: jax.ShapeDtypeStruct((k,) + x.shape, x.dtype), state)
    warmups = jax.ShapeDtypeStruct((k,), jnp.int32)
    # Every argument as `train_group` passes it: a default left out keys another program.
    _train_group_chunk.lower(config, env, normalizer, stacked, warmups, cap, n, None, None, None,
                             None).compile()


def _with_warmup(config, warmup: int, rounds: int | None = None) -> ml_collections.FrozenConfigDict:
    c = ml_collections.ConfigDict(config.to_dict())
    c.critic_warmup_rounds = int(warmup)
    if rounds is not None:
        c.rounds = int(rounds)
    validate(c)
    return ot._freeze(c)


def _run_state(stacked: TrainState, j: int, hooked: bool) -> TrainState:
    """Run j of a stacked group; a run without the hook loses the stand-in hook state."""
    state = jax.tree.map(lambda x: x[j], stacked)
    return state if hooked else state.replace(aux=None)


def _same_normalizer(a: Normalizer, b: Normalizer) -> bool:
    return a.eps == b.eps and all(np.array_equal(np.asarray(x), np.asarray(y))
                                  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def train_group(
    config,
    env,
    workdirs: list[str],
    warmup_rounds: list[int],
    init_policy_file: str | None = None,
    normalizer: Normalizer | None = None,
    seed: int = 0,
    chunk_rounds: int = 10,
    checkpoint_every: int = 1,
    max_to_keep: int = 3,
    export_paths: list[str] | None = None,
    print_fn: Callable = print,
    names: list[str] | None = None,
    tasks: list[str] | None = None,
    init_policy_files: list[str | None] | None = None,
    rounds: list[int] | None = None,
    until: list[int] | None = None,
    reward_hook: Callable | None = None,
    hook_aux=None,
    hook_data=None,
    hooked: list[bool] | None = None,
) -> list[TrainState]:
    """Several runs of `train`, in lockstep as one vmapped program.

    At Table 3's 1000 envs one run leaves most of a GPU idle (MJX's steps are bound by kernel
    latency, not arithmetic), so K runs side by side cost far less than K runs in turn. Run k
    is exactly `train(config with critic_warmup_rounds=warmup_rounds[k] and rounds=rounds[k],
    env.variant(task=tasks[k]), workdirs[k], init_policy_file=init_policy_files[k], ...)`:
    the same initial state and RNG stream (the same seed), and its workdir gets what `train`
    writes (checkpoints, metrics, TensorBoard, the export at `export_paths[k]`), so either
    function resumes the other's run. The runs may differ only in those four things.

    - `tasks` ("dock" / "predock"; default: `env`'s own task for all) lets a curriculum's
      stage share a program with a docking run (`DockingEnv.with_task_flag`).
    - `init_policy_files` (default: `init_policy_file` for all) gives each run its starting
      actor. A run from a file takes the file's normalizer, which must then equal the others'.
    - `rounds` (default: `config.rounds` for all) are the runs' lengths. `until` (default:
      `rounds`) says where this call stops each run: a run that stops short of its length is
      checkpointed, not exported, and a later call continues it.
    - `reward_hook`, `hook_aux`, `hook_data` are `train`'s; `hooked` (default: all) says which
      runs have the hook. A run without it is `train` without a hook: its rounds drop the
      hook's effects (`train_round`'s `hook_on`), its checkpoints hold no hook state, and its
      records leave out the hook's metrics (those under `reward_hook.metric_prefix`).

    Runs advance together while they all have rounds to go before their `until`. When one
    stops, the rest continue as a smaller group, so runs that stand at different rounds (a
    kill between two runs' saves) still finish. Under `vmap` the KL early stop's skipped
    epochs are computed and discarded, which changes the cost, not the result. `names` tag
    the runs' progress lines (default: the workdirs' last parts). Returns the runs' states.
    """
    config = ot._freeze(config)
    validate(config)
    k = len(workdirs)
    per_run = {"warmup_rounds": warmup_rounds, "export_paths": export_paths, "names": names,
               "tasks": tasks, "init_policy_files": init_policy_files, "rounds": rounds,
               "until": until, "hooked": hooked}
    for field, values in per_run.items():
        if values is not None and len(values) != k:
            raise ValueError(f"train_group: {len(values)} {field} for {k} workdirs; give one per run")
    if k == 0:
        raise ValueError("train_group: no workdirs; give at least one run")
    chunk_rounds = int(chunk_rounds)
    if chunk_rounds <= 0:
        raise ValueError("chunk_rounds must be positive")
    totals = [int(r) for r in (rounds or [config.rounds] * k)]
    stops = [int(u) for u in (until or totals)]
    for i in range(k):
        if not 0 <= stops[i] <= totals[i]:
            raise ValueError(f"train_group: until[{i}] = {stops[i]} must be in "
                             f"[0, rounds[{i}] = {totals[i]}]")
    # With `tasks` the program takes per-run task flags, even when all are alike, so that the
    # calls of a curriculum's two halves share one program.
    bad = [t for t in (tasks or []) if t not in ("dock", "predock")]
    if bad:
        raise ValueError(f"train_group: tasks {bad}: each must be 'dock' or 'predock'")
    files = list(init_policy_files or [init_policy_file] * k)
    hooked = [bool(h) for h in (hooked or [reward_hook is not None] * k)]
    if any(hooked) and reward_hook is None:
        raise ValueError("train_group: hooked runs but no reward_hook")
    hook_on = None  # the hook in every run, or in none
    if reward_hook is not None and not all(hooked):
        if not getattr(reward_hook, "metric_prefix", None):
            raise ValueError("train_group: runs without the hook need reward_hook.metric_prefix, to "
                             "leave the hook's metrics out of their records")
        hook_on = jnp.asarray(hooked)
    hook_keys = lambda key: hook_on is not None and key.startswith(reward_hook.metric_prefix)
    configs = [_with_warmup(config, w, r) for w, r in zip(warmup_rounds, totals, strict=True)]
    exports = export_paths or [os.path.join(d, "policy.npz") for d in workdirs]
    names = names or [os.path.basename(os.path.normpath(d)) for d in workdirs]

    starting = [_starting_actor(env, f, None if f else normalizer) for f in files]
    normalizer = starting[0][1]
    for i, (_, norm) in enumerate(starting):
        if not _same_normalizer(norm, normalizer):
            raise ValueError(f"train_group: run {i} ({names[i]}) brings another normalizer than run 0's; "
                             "runs side by side share one")
    predock = None if tasks is None else jnp.asarray([t == "predock" for t in tasks])
    for d in workdirs:
        os.makedirs(d, exist_ok=True)
    ckpt_configs = [_checkpoint_config(c) for c in configs]
    metrics_paths = [os.path.join(d, "metrics.jsonl") for d in workdirs]
    mngrs = [ot.checkpoint_manager(d, max_to_keep) for d in workdirs]
    boards = []
    try:
        for m, c in zip(mngrs, ckpt_configs, strict=True):
            if m.latest_step() is not None:  # fail fast, before resetting (and compiling) the envs
                ot.check_checkpoint(m, ALGO, c, normalizer, seed)
        # The warm-up and the task enter no initial value: runs from one actor share a fresh state.
        fresh_by_file = {}
        states = []
        for i, (m, c, d) in enumerate(zip(mngrs, ckpt_configs, workdirs, strict=True)):
            if files[i] not in fresh_by_file:
                fresh_by_file[files[i]] = init(configs[i], env, jax.random.PRNGKey(seed), starting[i][0])
            # A run without the hook holds none of its state (as under `train`): the template.
            fresh = fresh_by_file[files[i]].replace(aux=hook_aux if hooked[i] else None)
            if m.latest_step() is None:
                states.append(fresh)
                print_fn(f"[{ALGO} {names[i]}] no checkpoint yet in {d}, starting fresh")
            else:
                view = ot.restore_checkpoint(m, ALGO, c, _checkpoint_view(fresh), normalizer, seed)
                states.append(_from_checkpoint_view(view, fresh))
                print_fn(f"[{ALGO} {names[i]}] resuming from round {int(states[-1].step)} of "
                         f"{totals[i]} ({d})")
            if reward_hook is not None and not hooked[i]:  # one pytree for all: a stand-in, kept as is
                states[-1] = states[-1].replace(aux=hook_aux)
        boards = [ot._open_tensorboard(os.path.join(d, "tb")) for d in workdirs]
        steps = [int(st.step) for st in states]
        for path, step in zip(metrics_paths, steps, strict=True):
            ot._truncate_metrics(path, step)
        if len({stops[i] - steps[i] for i in range(k) if steps[i] < stops[i]}) > 1:  # a kill between saves
            print_fn(f"[{ALGO}] the runs stand at rounds {steps}: the ones behind go on in a smaller group")
        warmups = jnp.asarray([c.critic_warmup_rounds for c in configs], jnp.int32)

        t_start = time.perf_counter()
        while True:
            active = [i for i in range(k) if steps[i] < stops[i]]
            if not active:
                break
            todo = min(stops[i] - steps[i] for i in active)
            stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[states[i] for i in active])
            sel = jnp.asarray(active)
            group_warmups = warmups[sel]
            group_predock = None if predock is None else predock[sel]
            rate, chunks_run, done = None, 0, 0

            group_hook_on = None if hook_on is None else hook_on[sel]

            chunk_fn = progress.compiled(
                _train_group_chunk, (config, env, normalizer, stacked, group_warmups, chunk_rounds,
                                     jnp.int32(1), group_predock, reward_hook, hook_data, group_hook_on),
                _chunk_what(config, chunk_rounds, len(active)), lambda m: print_fn(f"[{ALGO}] {m}"),
                static_argnums=(0, 1, 5, 8))

            def run_chunk(stacked, n, warm=group_warmups, pre=group_predock, on=group_hook_on,
                          fn=chunk_fn):
                return fn(config, env, normalizer, stacked, warm, chunk_rounds, jnp.int32(n), pre,
                          reward_hook, hook_data, on)

            chunks = ot.overlapped_chunks(run_chunk, stacked, done, todo, chunk_rounds,
                                          lambda _: False)
            for stacked, metrics, n, done, dt, _ in chunks:
                metrics = {key: v[:, :n] for key, v in metrics.items()}  # (K, chunk_rounds) rows
                chunk_rate = n * config.steps_per_round / max(dt, 1e-9)  # each run's own steps
                chunks_run += 1
                rate = progress.update_rate(rate, chunk_rate, chunks_run)
                left = None if rate is None else (todo - done) * config.steps_per_round / rate
                for j, i in enumerate(active):
                    steps[i] += n
                    own = {key: v[j] for key, v in metrics.items() if hooked[i] or not hook_keys(key)}
                    record = _chunk_record(config, steps[i], own, chunk_rate, t_start)
                    ot.write_record(metrics_paths[i], boards[i][0], ALGO, record)
                    print_fn(_progress_line(f"[{ALGO} {names[i]}]", record, totals[i], left))
                    last = done >= todo
                    if math.ceil(done / chunk_rounds) % checkpoint_every == 0 or last:
                        ot.save_checkpoint(mngrs[i], ALGO, ckpt_configs[i],
                                           _checkpoint_view(_run_state(stacked, j, hooked[i])),
                                           normalizer, seed)
            if [int(x) for x in stacked.step] != [steps[i] for i in active]:
                raise RuntimeError(f"rounds {stacked.step} != {[steps[i] for i in active]} "
                                   "counted on the host")
            for j, i in enumerate(active):  # stand-ins kept until the end: a later group stacks them
                states[i] = _run_state(stacked, j, True)
    finally:
        for m in mngrs:
            m.wait_until_finished()
            m.close()
        for _, close_tb in boards:
            if close_tb is not None:
                close_tb()
    states = [st if hooked[i] else st.replace(aux=None) for i, st in enumerate(states)]
    for i, (state, path) in enumerate(zip(states, exports, strict=True)):
        if steps[i] >= totals[i]:  # a run stopped short by `until` is continued later, not exported
            export_policy(path, state, normalizer, {"seed": int(seed), "init_policy_file": files[i]})
    return states
