"""PPO fine-tuning (Table 3 of the paper), the whole round inside `jit`.

A round: `rollout.rollout_autoreset` collects `num_envs x rollout_steps` transitions with the
Gaussian policy N(actor(obs_n), exp(log_std)) in the normalised action space, then
`ppo_update.update` runs GAE and the epochs of minibatches. Many rounds are one jitted loop (a
chunk, `_rounds`), and the chunk runs K runs side by side under `vmap` (K = 1 for one run):
at Table 3's 1000 envs one run leaves most of a GPU idle, since MJX's steps are bound by
kernel latency, not arithmetic. `train` is the one entry: a list of `Run`s, the host loop
(`dockjax.training.loop.run_chunks`) around their chunks.

The actor is the shared `networks.Actor` on NOISY observations, normalised with the
dataset's `Normalizer` carried over from the TD3BC policy file; the critic (3x128 LeakyReLU)
sees CLEAN observations, normalised with the same statistics (and with `critic_privileged`
the env's true dynamics beside them). log sigma is a separate
state-independent vector, so the exported actor is the same parameter tree TD3BC wrote.

Data parallelism (`mesh=`, a `dockjax.sharding.data_mesh`): the chunk is jitted with in/out
shardings (GSPMD). The per-env leaves of the TrainState (`PER_ENV_FIELDS`: env states, policy
carry, running episode return and length, axis num_envs after the runs' axis) are split over
'data', the parameters, optimiser states, key and a reward hook's state replicated. Each
round's flattened batch is gathered once (replicated), every epoch's permutation is drawn over
the global (rollout_steps * num_envs) batch exactly as on one device, and each minibatch is
split over 'data' again, so the compiler computes the gradients data-parallel and all-reduces
them. N devices give one device's numbers up to the order of float summation.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import struct

from dockjax import normalization, progress, rollout, sharding
from dockjax.agents import ppo_update as pu
from dockjax.agents.networks import Actor, actor_shapes
from dockjax.normalization import Normalizer
from dockjax.policy import act, load_policy, sample, save_policy
from dockjax.training import loop, records
from dockjax.training.config import (
    check_matmul_precision,
    freeze,
    matmul_precision_field,
    matmul_precision_scope,
)
from dockjax.training.side_by_side import stack, take

ALGO = "ppo"
TASKS = ("dock", "predock")


# Bound on the critic's scaled true-dynamics inputs (critic_privileged): a gust or drift a few
# stds out stays an input the critic has seen the like of, as the offline critics' input_clip.
PRIVILEGED_CLIP = 10.0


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
    # [D] Weight of a pull back to the starting actor: anchor_coef * KL(pi || pi_start) of the
    # means at the starting sigma, on each round's states, joins the actor's loss (0: off, as in
    # Table 3). A fine-tune's actor otherwise drifts wherever each round's noisy advantages
    # take it, round after round (docs/STUDIES.md, "The fine-tune over five seeds").
    c.anchor_coef = 0.0
    c.init_log_std = -1.2
    c.actor_hidden_sizes = (512, 256)  # used only when starting from scratch
    c.critic_hidden_sizes = (128, 128, 128)
    c.critic_activation = "leaky_relu"
    # [D] The critic also sees the env's true dynamics (info["privileged"]: masses, motors,
    # latency, wind, gusts, A's drift), scaled by the randomization ranges and clipped to
    # +-10: an asymmetric critic for training under randomized dynamics; the actor never
    # sees them. False: the clean observation alone, as in Table 3.
    c.critic_privileged = False
    # [D] A curriculum of the env's randomization ranges: over this many rounds they widen
    # from the nominal point to their full width, round r's draws at severity min(1, (r + 1) /
    # this) (`DockingEnv.with_severity`); 0: full width from the start. A no-op without
    # randomization.
    c.randomization_ramp_rounds = 0
    c.matmul_precision = matmul_precision_field()  # [D] the update's; None: JAX's default
    return c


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
    ramp = config.randomization_ramp_rounds
    if not (isinstance(ramp, int) and not isinstance(ramp, bool) and ramp >= 0):
        raise ValueError(f"randomization_ramp_rounds = {ramp!r}: must be an integer >= 0 (0: off)")
    if not (math.isfinite(config.anchor_coef) and config.anchor_coef >= 0):
        raise ValueError(f"anchor_coef = {config.anchor_coef!r}: must be a finite number >= 0 (0: off)")
    check_matmul_precision(config)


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
    # The starting actor, kept unchanged for the config's anchor_coef > 0; None otherwise.
    anchor_params: dict | None = None


def make_policy(deterministic: bool = False) -> rollout.Policy:
    """The rollout policy; its params are (actor_params, log_std, normalizer).

    Sampling happens in the normalised action space (where sigma is meaningful for all eight
    dimensions alike); the env gets the denormalised action.
    """

    def policy(params, carry, env_state, key):
        actor_params, log_std, normalizer = params
        if deterministic:
            return act(actor_params, normalizer, env_state.obs), carry
        return sample(actor_params, normalizer, log_std, env_state.obs, key), carry

    return policy


def _reset_carry(params, env_state):
    del params, env_state
    return jnp.zeros((), jnp.float32)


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
    env = _ramped(config, env, jnp.zeros((), jnp.int32))
    env_state = jax.vmap(env.reset)(jax.random.split(k_reset, config.num_envs))
    if config.critic_privileged:
        obs_dim += env_state.info["privileged"].shape[-1]
    critic_params = pu.critic_net(config).init(k_critic, jnp.zeros((1, obs_dim)))["params"]
    log_std = jnp.full((int(env.action_size),), config.init_log_std, jnp.float32)
    n = config.num_envs
    return TrainState(
        actor_params=actor_params,
        log_std=log_std,
        critic_params=critic_params,
        actor_opt_state=pu.optimizer(config, config.actor_lr).init(
            {"actor": actor_params, "log_std": log_std}
        ),
        critic_opt_state=pu.optimizer(config, config.critic_lr).init(critic_params),
        env_state=env_state,
        carry=jnp.zeros((n,), jnp.float32),
        ep_return=jnp.zeros((n,), jnp.float32),
        ep_length=jnp.zeros((n,), jnp.int32),
        step=jnp.zeros((), jnp.int32),
        rng=key,
        anchor_params=actor_params if config.anchor_coef > 0 else None,
    )


def init(config, env, key, actor_params=None, aux=None) -> TrainState:
    """A fresh run: `actor_params` (e.g. from TD3BC) or a new actor, a new critic, and
    `num_envs` freshly reset envs; `aux` is a reward hook's initial state."""
    config = freeze(config)
    validate(config)
    if config.randomization_ramp_rounds and not hasattr(env, "with_severity"):
        raise ValueError(f"config.randomization_ramp_rounds = {config.randomization_ramp_rounds}, "
                         f"but {type(env).__name__} has no randomization to widen; set it 0")
    if config.critic_privileged and not hasattr(env, "privileged_normalization"):
        raise ValueError(f"config.critic_privileged = True, but {type(env).__name__} has no true "
                         "dynamics to show the critic (DockingEnv has); set it False")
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
    return load_policy(path, obs_dim=env.observation_size, act_dim=env.action_size)


def init_from_policy(path: str, config, env, key) -> tuple[TrainState, Normalizer]:
    """Start from an exported offline policy: its actor as the PPO mean, its normaliser for
    everything (so the first rollout's mean action is exactly the offline actor's)."""
    actor_params, normalizer, _ = load_init_policy(path, env)
    return init(config, env, key, actor_params), normalizer


def collect(config, env, normalizer: Normalizer, state: TrainState, deterministic: bool = False):
    """One rollout of `rollout_steps` from the state's envs -> (state, trajectory)."""
    policy = make_policy(deterministic)
    k_roll, rng = jax.random.split(state.rng)
    env_state, carry, _, traj = rollout.rollout_autoreset(
        env, policy, (state.actor_params, state.log_std, normalizer), state.carry,
        state.env_state, k_roll, config.rollout_steps, _reset_carry,
        privileged=bool(config.critic_privileged),
    )
    return state.replace(env_state=env_state, carry=carry, rng=rng), traj


def _critic_inputs(normalizer: Normalizer, clean_obs, privileged=None, privileged_norm=None):
    """The critic's input: the normalised clean observation, and with `privileged_norm`
    ((center, scale), the env's `privileged_normalization()`) the true dynamics beside it,
    scaled and clipped like the offline critics' inputs."""
    x = normalizer.normalize_obs(clean_obs)
    if privileged_norm is None:
        return x
    center, scale = privileged_norm
    z = jnp.clip((privileged - center) / scale, -PRIVILEGED_CLIP, PRIVILEGED_CLIP)
    return jnp.concatenate([x, z.astype(x.dtype)], axis=-1)


def _ramped(config, env, step):
    """The env whose resets round `step` draws from (config.randomization_ramp_rounds)."""
    ramp = config.randomization_ramp_rounds
    if not ramp:
        return env
    return env.with_severity(jnp.minimum(1.0, (step + 1).astype(jnp.float32) / ramp))


def _privileged_norm(config, env):
    if not config.critic_privileged:
        return None
    return tuple(jnp.asarray(a) for a in env.privileged_normalization())


def make_batch(config, normalizer: Normalizer, state: TrainState,
               traj: rollout.Trajectory, privileged_norm=None):
    """Normalise, evaluate the critic and the behaviour log-probs, run GAE, flatten.
    `privileged_norm`: see `_critic_inputs` (with `config.critic_privileged`)."""
    t, b = traj.reward.shape
    obs_n = normalizer.normalize_obs(traj.obs)
    clean_n = _critic_inputs(normalizer, traj.clean_obs, traj.privileged, privileged_norm)
    next_clean_n = _critic_inputs(normalizer, traj.next_clean_obs, traj.next_privileged,
                                  privileged_norm)
    # The policy emitted denormalised actions; recover the sampled normalised ones and score
    # them with the (unchanged) behaviour params, so the first epoch's ratio is exactly 1.
    act_n = normalizer.normalize_action(traj.action)
    old_logp = pu.gaussian_logp(pu.actor_mean(state.actor_params, obs_n), state.log_std, act_n)
    critic = pu.critic_net(config)
    values = critic.apply({"params": state.critic_params}, clean_n)
    next_values = critic.apply({"params": state.critic_params}, next_clean_n)
    adv, ret = pu.gae(traj.reward, values, next_values, traj.terminated, traj.truncated,
                   config.gamma, config.gae_lambda)
    flat = lambda x: x.reshape((t * b,) + x.shape[2:])
    anchor_mean = (None if state.anchor_params is None
                   else flat(pu.actor_mean(state.anchor_params, obs_n)))
    batch = pu.Batch(obs=flat(obs_n), clean_obs=flat(clean_n), action=flat(act_n),
                     old_logp=flat(old_logp), advantages=flat(adv), returns=flat(ret),
                     anchor_mean=anchor_mean)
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
    differing only in their warm-up can share one vmapped program (`train`). `hook_on`,
    when given (a traced bool), keeps the hook's effects only where it is true: where it is
    false the round is exactly one without a hook (its rewards, RNG stream and `aux`), so runs
    with and without a hook can share one program too.
    """
    # The named scopes label the kernels of a profile (bench/profile_ppo.py).
    with jax.named_scope("rollout"):
        state, traj = collect(config, _ramped(config, env, state.step), normalizer, state)
    state, ep = _episode_stats(state, traj)
    train_traj, hook_metrics = traj, {}
    if reward_hook is not None:
        rng, k_hook = jax.random.split(state.rng)
        with jax.named_scope("reward_hook"):
            aux, rewards, hook_metrics = reward_hook(state.aux, hook_data, traj, k_hook)
        chex.assert_equal_shape([rewards, traj.reward])
        if hook_on is not None:
            aux, rng = pu.tree_where(hook_on, (aux, rng), (state.aux, state.rng))
            rewards = jnp.where(hook_on, rewards, traj.reward)
        state = state.replace(aux=aux, rng=rng)
        train_traj = traj.replace(reward=rewards)
    # `collect` moved only the envs: the params are still the behaviour policy's.
    with jax.named_scope("advantages"):
        batch, value_stats = make_batch(config, normalizer, state, train_traj,
                                        _privileged_norm(config, env))
    if mesh is not None:
        # The flattened (T * B) batch interleaves every device's envs: gather it once, so that
        # each epoch's global permutation is a local gather (into minibatches split again).
        batch = jax.lax.with_sharding_constraint(batch, sharding.replicated(mesh))
    rng, k_update = jax.random.split(state.rng)
    if critic_warmup_rounds is None:
        critic_warmup_rounds = config.critic_warmup_rounds
    train_actor = state.step >= critic_warmup_rounds
    with jax.named_scope("update"), matmul_precision_scope(config):
        state, m = pu.update(config, state.replace(rng=rng), batch, k_update, train_actor, mesh)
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


def summarize_chunk(metrics: dict) -> dict[str, float | None]:
    """Per-round metrics of a chunk -> one record: episode statistics pooled over the
    episodes that ended in the chunk, the rest averaged over rounds."""
    m = {k: np.asarray(v, np.float64) for k, v in metrics.items()}
    episodes = m.pop("episodes").sum()
    sums = {k: m.pop(k).sum() for k in ("return_sum", "length_sum", "success_sum")}
    out = {k: records.json_value(np.nanmean(v)) if np.isfinite(v).any() else None for k, v in m.items()}
    out["episodes"] = float(episodes)
    per = (lambda s: float(s / episodes)) if episodes > 0 else (lambda s: None)
    out["episode_return"] = per(sums["return_sum"])
    out["episode_length"] = per(sums["length_sum"])
    out["success_rate"] = per(sums["success_sum"])
    return out


def export_policy(path: str, state: TrainState, normalizer: Normalizer, meta: dict | None = None,
                  env_config=None):
    """The fine-tuned mean actor as a policy file (log sigma kept in the meta only), recording
    the hash of `env_config`, the env it was trained in, when given."""
    meta = {"algo": ALGO, "rounds": int(state.step),
            "log_std": [float(x) for x in np.asarray(state.log_std)], **(meta or {})}
    save_policy(path, state.actor_params, normalizer, meta, env_config=env_config)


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
            + (f" anchor KL {fmt('anchor_kl')}" if "anchor_kl" in record else "")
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


# --------------------------------------------------------------------------------------------
# Chunks of rounds, K runs side by side


@struct.dataclass
class PerRunHookData:
    """The runs' own hook data (`Run.hook_data`), stacked (K, ...): the chunk gives each run
    its row, where plain hook data is the same for every run."""

    data: Any


def _chunk_body(config, env, normalizer, states, warmups, capacity, num_rounds, predock,
                reward_hook, hook_data, hook_on, mesh=None):
    """`warmups` (K,) critic warm-up rounds; `predock` (K,) bools, or None for every run on
    `env`'s own task; `hook_on` (K,) bools, or None for the hook (if any) on in every run;
    `normalizer` one for every run, or the runs' own stacked (K, ...) (`per_run_normalizers`);
    `hook_data` one for every run, or the runs' own (`PerRunHookData`)."""
    def one_run(state, warmup, task, on, norm, data):
        run_env = env if task is None else env.with_task_flag(task)
        return _rounds(
            lambda s: train_round(config, run_env, norm, s, reward_hook, data, mesh,
                                  critic_warmup_rounds=warmup, hook_on=on),
            state, num_rounds, capacity)

    own_data = isinstance(hook_data, PerRunHookData)
    axes = (0, 0, None if predock is None else 0, None if hook_on is None else 0,
            0 if per_run_normalizers(normalizer) else None, 0 if own_data else None)
    return jax.vmap(one_run, in_axes=axes)(states, warmups, predock, hook_on, normalizer,
                                           hook_data.data if own_data else hook_data)


def per_run_normalizers(normalizer: Normalizer) -> bool:
    """Whether `normalizer` holds each run's own, stacked (K, obs_dim), not one for all: the
    shapes say it, so each kind is its own program without a static flag."""
    return np.ndim(normalizer.obs_mean) == 2


def _group_hook_data(plan: _Plan, sel: jax.Array):
    """The chunk's hook data for the runs `sel` of the plan (no copy when they are all)."""
    if not isinstance(plan.hook_data, PerRunHookData) or len(sel) == len(plan.runs):
        return plan.hook_data
    return PerRunHookData(jax.tree.map(lambda x: x[sel], plan.hook_data.data))


def _group_normalizer(plan: _Plan, sel: jax.Array) -> Normalizer:
    """The chunk's normaliser for the runs `sel` of the plan."""
    if not per_run_normalizers(plan.normalizer):
        return plan.normalizer
    return jax.tree.map(lambda x: x[sel], plan.normalizer)


_STATIC = (0, 1, 5, 8)  # config, env, capacity, reward_hook
_train_chunk = jax.jit(_chunk_body, static_argnums=_STATIC)


# The TrainState leaves with a num_envs axis (after the runs' axis): split over 'data' under a mesh.
PER_ENV_FIELDS = ("env_state", "carry", "ep_return", "ep_length")


def state_shardings(mesh) -> TrainState:
    """A TrainState of shardings, a pytree prefix of any stacked (K, ...) TrainState:
    `PER_ENV_FIELDS` split on 'data' along their env axis, everything else (params, optimiser
    states, step, key, aux) replicated."""
    rep, bat = sharding.replicated(mesh), sharding.batch_sharding(mesh, 1)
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


def place_state(states: TrainState, mesh) -> TrainState:
    """Put stacked TrainStates (fresh, restored, or placed on another mesh) onto `mesh`: per-env
    leaves split over 'data', the rest replicated. A no-op for leaves already there."""
    sharding.check_divisible(int(states.ep_return.shape[-1]), mesh)
    return jax.device_put(states, state_shardings(mesh))


@functools.cache
def _sharded_train_chunk(mesh):
    # One jit object per mesh (equal meshes hash alike), so chunks hit its compile cache.
    rep, st = sharding.replicated(mesh), state_shardings(mesh)
    return jax.jit(functools.partial(_chunk_body, mesh=mesh), static_argnums=_STATIC,
                   in_shardings=(rep, st, rep, rep, rep, rep, rep), out_shardings=(st, rep))


def _chunk_length(num_rounds: int, capacity: int | None) -> tuple[int, int]:
    n, cap = int(num_rounds), int(capacity or num_rounds)
    if not 1 <= n <= cap:
        raise ValueError(f"num_rounds = {n}: must be in [1, capacity = {cap}]")
    return n, cap


def _chunk_args(config, env, normalizer, states, capacity, n, warmups, predock, reward_hook,
                hook_data, hook_on):
    if warmups is None:
        warmups = jnp.full(states.step.shape, config.critic_warmup_rounds, jnp.int32)
    return (config, env, normalizer, states, jnp.asarray(warmups, jnp.int32), capacity,
            jnp.int32(n), predock, reward_hook, hook_data, hook_on)


def train_chunk(config, env, normalizer: Normalizer, states: TrainState, num_rounds: int,
                warmups=None, predock=None, reward_hook=None, hook_data=None, hook_on=None,
                mesh=None, capacity: int | None = None):
    """`num_rounds` rounds of the stacked runs `states` (`stack`) as one jitted program ->
    (states, per-round metrics stacked (K, R)). `warmups` (K,) are the runs' critic warm-up
    rounds (default: the config's); `predock` and `hook_on` are `_chunk_body`'s.
    `reward_hook` must be hashable (it is static); `hook_data` is traced. `capacity` (default
    num_rounds) is the longest chunk the compiled program serves, so that a run's last, shorter
    chunk reuses it (`_rounds`). With `mesh` (`dockjax.sharding.data_mesh`), the chunk runs
    data-parallel over its 'data' axis (see the module docstring); the states are placed with
    `place_state` (a no-op when they already are), the metrics come back replicated.
    """
    config = freeze(config)
    n, cap = _chunk_length(num_rounds, capacity)
    fn = _train_chunk
    if mesh is not None:
        check_mesh(config, mesh)
        normalizer, hook_data = sharding.replicate((normalizer, hook_data), mesh)
        states, fn = place_state(states, mesh), _sharded_train_chunk(mesh)
    states, metrics = fn(*_chunk_args(config, env, normalizer, states, cap, n, warmups, predock,
                                      reward_hook, hook_data, hook_on))
    return states, _first_rows(metrics, n, cap)


def _first_rows(metrics, n: int, cap: int):
    if n == cap:
        return metrics
    return jax.tree.map(lambda x: x[:, :n], metrics)


def compile_chunk(config, env, chunk_rounds: int, warmup_rounds: Sequence[int],
                  eps: float = normalization.DEFAULT_EPS, per_run: bool = False,
                  actor_hidden_sizes: Sequence[int] | None = None, tasked: bool = False,
                  reward_hook=None, hook_aux=None, hook_data=None,
                  hook_on: Sequence[bool] | None = None) -> None:
    """Compile, from shapes alone, the chunk program that `train` will call for these runs
    (no mesh). The pipeline calls it in a thread while an earlier stage trains and the host
    would idle: the stage's first chunk then finds it compiled. `eps` is the normaliser's (a
    static field, so part of the program's key). `per_run`: the runs bring normalisers that
    differ (runs of several training seeds), which the program takes stacked.
    `actor_hidden_sizes`: those of the actor the runs start from (default: the config's, a
    fresh actor's). `tasked`: the runs carry task flags (a curriculum among them).
    `reward_hook`, `hook_aux`, `hook_data` as `train` takes them (arrays or
    jax.ShapeDtypeStructs; one run's `hook_aux`, and `PerRunHookData` for runs' own data);
    `hook_on`: each run's `hooked`, where not all are."""
    config = freeze(config)
    validate(config)
    obs_dim, act_dim = int(env.observation_size), int(env.action_size)
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    sizes = tuple(config.actor_hidden_sizes if actor_hidden_sizes is None else actor_hidden_sizes)
    actor = actor_shapes(sizes, obs_dim, act_dim)
    state = jax.eval_shape(lambda k, a: _init_state(config, env, k, a), jax.random.PRNGKey(0), actor)
    state = state.replace(aux=hook_aux)  # every run carries it, as a stand-in where unhooked
    k = len(warmup_rounds)
    lead = (k,) if per_run else ()
    normalizer = Normalizer(obs_mean=f32(*lead, obs_dim), obs_std=f32(*lead, obs_dim),
                            act_mean=f32(*lead, act_dim), act_std=f32(*lead, act_dim),
                            eps=float(eps))
    per_k = lambda x: jax.ShapeDtypeStruct((k,) + tuple(np.shape(x)), x.dtype)  # noqa: E731
    stacked = jax.tree.map(per_k, state)
    flags = jax.ShapeDtypeStruct((k,), jnp.bool_)
    # Every argument as `train` passes it: a default left out keys another program.
    _train_chunk.lower(config, env, normalizer, stacked, jax.ShapeDtypeStruct((k,), jnp.int32),
                       int(chunk_rounds), jax.ShapeDtypeStruct((), jnp.int32),
                       flags if tasked else None, reward_hook,
                       jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), hook_data),
                       None if hook_on is None or all(hook_on) else flags).compile()


# --------------------------------------------------------------------------------------------
# The runs and the host loop


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of `train`: its folder, and what sets it apart from the runs beside it. Each
    field left None takes the config's (or the env's) value; a run is exactly the one it would
    be alone, whatever runs beside it."""

    workdir: str  # checkpoints, metrics.jsonl, tb/ and (by default) the export
    name: str = ""  # tags its lines: "[ppo NAME]", or "[ppo]"
    rounds: int | None = None  # its length (config.rounds)
    until: int | None = None  # where this call stops it: short of `rounds`, checkpointed, not exported
    warmup_rounds: int | None = None  # critic-only rounds first (config.critic_warmup_rounds)
    task: str | None = None  # "dock" / "predock" as a per-run flag (the env's own task)
    init_policy: str | None = None  # an offline policy file: its actor and normaliser (a fresh actor)
    hooked: bool = True  # the reward hook, if `train` has one, is on in this run
    export: str | None = None  # the final policy file (workdir/policy.npz)
    seed: int | None = None  # its PRNG seed (train's `seed`): its init, rollouts and updates
    normalizer: Normalizer | None = None  # a fresh actor's normaliser (train's `normalizer`)
    # Its own reward-hook state to start from and data (train's `hook_aux`, `hook_data`): runs
    # of several training seeds, each with its seed's expert data. Runs' own data share shapes.
    hook_aux: Any = None
    hook_data: Any = None

    @property
    def tag(self) -> str:
        return f"[{ALGO} {self.name}]" if self.name else f"[{ALGO}]"


@dataclasses.dataclass
class _Plan:
    """What `train` resolved from its runs, once, before anything is built."""

    runs: list[Run]
    totals: list[int]
    stops: list[int]
    configs: list  # each run's config as its checkpoint holds it
    actors: list  # each run's starting actor params, or None for a fresh one
    seeds: list[int]
    normalizers: list[Normalizer]  # each run's
    # What the chunk takes: the runs' one normaliser, or theirs stacked (K, ...) where they
    # differ (runs of several training seeds, each from its own dataset's statistics).
    normalizer: Normalizer
    warmups: jax.Array  # (K,) int32
    predock: jax.Array | None  # (K,) bool, or None: every run on the env's own task
    hooked: list[bool]
    hook_on: jax.Array | None  # (K,) bool, or None: the hook (if any) on in every run
    hook_prefix: str | None  # the hook's metrics, left out of the records of runs without it
    hook_data: Any  # what the chunk takes: train's hook data, or the runs' own (PerRunHookData)


def _checkpoint_config(config, warmup: int, rounds: int) -> ml_collections.ConfigDict:
    # `rounds` only says where to stop: a run may be extended without refusing its checkpoint.
    c = ml_collections.ConfigDict(config.to_dict())
    c.critic_warmup_rounds, c.rounds = int(warmup), int(rounds)
    validate(c)
    del c["rounds"]
    return c


def _same_normalizer(a: Normalizer, b: Normalizer) -> bool:
    return a.eps == b.eps and all(np.array_equal(np.asarray(x), np.asarray(y))
                                  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _check_runs(config, runs: list[Run], reward_hook) -> None:
    if not runs:
        raise ValueError("train: no runs; give at least one")
    for i, r in enumerate(runs):
        total = int(config.rounds if r.rounds is None else r.rounds)
        stop = total if r.until is None else int(r.until)
        if not 0 <= stop <= total:
            raise ValueError(f"train: run {i} ({r.name or r.workdir}): until = {stop} must be in "
                             f"[0, rounds = {total}]")
        if r.task not in (None, *TASKS):
            raise ValueError(f"train: run {i}: task {r.task!r} must be one of {TASKS} or None")
    if reward_hook is not None and not all(r.hooked for r in runs) \
            and not getattr(reward_hook, "metric_prefix", None):
        raise ValueError("train: runs without the hook need reward_hook.metric_prefix, to leave "
                         "the hook's metrics out of their records")


def _plan_hook_data(runs: list[Run], hooked: list[bool], hook_data):
    """train's `hook_data` for every run, or, where runs bring their own, theirs stacked (a run
    without the hook carries a stand-in, as it does the hook's state)."""
    if all(r.hook_data is None for r in runs):
        return hook_data
    own = [hook_data if r.hook_data is None else r.hook_data for r in runs]
    for i, (d, on) in enumerate(zip(own, hooked, strict=True)):
        if on and d is None:
            raise ValueError(f"train: run {i} ({runs[i].name}) has the hook but no hook data")
    stand_in = next(d for d in own if d is not None)
    own = [stand_in if d is None else d for d in own]
    shape = lambda d: jax.tree.map(lambda x: (np.shape(x), getattr(x, "dtype", type(x))), d)  # noqa: E731
    for i, d in enumerate(own):
        if shape(d) != shape(own[0]):
            raise ValueError(f"train: run {i} ({runs[i].name})'s hook data has shapes "
                             f"{shape(d)}, run 0's {shape(own[0])}; runs side by side share them")
    return PerRunHookData(stack(own))


def _plan(config, env, runs: list[Run], normalizer, reward_hook, seed: int,
          hook_data=None) -> _Plan:
    _check_runs(config, runs, reward_hook)
    warmups = [int(config.critic_warmup_rounds if r.warmup_rounds is None else r.warmup_rounds)
               for r in runs]
    totals = [int(config.rounds if r.rounds is None else r.rounds) for r in runs]
    configs = [_checkpoint_config(config, w, t) for w, t in zip(warmups, totals, strict=True)]
    starting = [_starting_actor(env, r.init_policy, None if r.init_policy
                                else (normalizer if r.normalizer is None else r.normalizer))
                for r in runs]
    norms = [norm for _, norm in starting]
    for i, norm in enumerate(norms):
        if norm.eps != norms[0].eps:  # a static field: one program takes one eps
            raise ValueError(f"train: run {i} ({runs[i].name}) has normalizer eps {norm.eps}, "
                             f"run 0 {norms[0].eps}; runs side by side share one eps")
    shared = all(_same_normalizer(n, norms[0]) for n in norms)
    # With a task on any run the program takes per-run flags, even when all are alike, so
    # that the calls of a curriculum's two halves share one program.
    tasked = any(r.task is not None for r in runs)
    hooked = [reward_hook is not None and r.hooked for r in runs]
    mixed = reward_hook is not None and not all(hooked)
    return _Plan(runs=runs, totals=totals,
                 stops=[t if r.until is None else int(r.until) for r, t in zip(runs, totals, strict=True)],
                 configs=configs, actors=[a for a, _ in starting],
                 seeds=[int(seed if r.seed is None else r.seed) for r in runs], normalizers=norms,
                 normalizer=norms[0] if shared else stack(norms),
                 warmups=jnp.asarray(warmups, jnp.int32),
                 predock=jnp.asarray([r.task == "predock" for r in runs]) if tasked else None,
                 hooked=hooked, hook_on=jnp.asarray(hooked) if mixed else None,
                 hook_prefix=getattr(reward_hook, "metric_prefix", None) if mixed else None,
                 hook_data=_plan_hook_data(runs, hooked, hook_data))


def _starting_states(config, env, plan: _Plan, files, hook_aux, reward_hook, print_fn):
    """Each run's state: restored from its checkpoint, or fresh. The warm-up and the task enter
    no initial value, so runs from one actor and one seed share a fresh state. A run without the hook holds
    none of its state on disk; beside hooked runs it carries the fresh hook state as a
    stand-in, kept as is, so that all stack into one pytree."""
    fresh_by_start, states = {}, []
    stand_in = next((a for a in [hook_aux] + [r.hook_aux for r in plan.runs] if a is not None), None)
    for i, run in enumerate(plan.runs):
        start = (run.init_policy, plan.seeds[i])
        if start not in fresh_by_start:
            fresh_by_start[start] = init(config, env, jax.random.PRNGKey(plan.seeds[i]),
                                         plan.actors[i])
        aux = hook_aux if run.hook_aux is None else run.hook_aux
        fresh = fresh_by_start[start].replace(aux=aux if plan.hooked[i] else None)
        state = files[i].resume(fresh, plan.totals[i], "round", print_fn, _checkpoint_view,
                                _from_checkpoint_view)
        if reward_hook is not None and not plan.hooked[i]:
            state = state.replace(aux=stand_in)
        states.append(state)
    return states


def _run_state(stacked: TrainState, j: int, hooked: bool) -> TrainState:
    """Run j of a stacked group; a run without the hook loses the stand-in hook state."""
    state = take(stacked, j)
    return state if hooked else state.replace(aux=None)


def _group_fns(config, plan: _Plan, active: list[int], base: list[int], t_start: float,
               eval_fn, print_fn):
    """run_chunks' per-chunk functions for the runs `active`, standing at rounds `base`."""
    def to_records(stacked, metrics, done, chunk_rate, evaluate):
        out = []
        for j, i in enumerate(active):
            own = {k: v[j] for k, v in metrics.items()
                   if plan.hooked[i] or not plan.hook_prefix or not k.startswith(plan.hook_prefix)}
            record = _chunk_record(config, base[j] + done, own, chunk_rate, t_start)
            if evaluate:
                params = jax.tree.map(lambda x, j=j: x[j], stacked.actor_params)
                success = eval_fn(params, plan.normalizers[i])
                if success is not None:
                    record["eval/success"] = float(success)
            out.append(record)
        return out

    def line(j, record, left):
        i = active[j]
        return _progress_line(plan.runs[i].tag, record, plan.totals[i], left)

    def to_saved(stacked):
        return [_checkpoint_view(_run_state(stacked, j, plan.hooked[i]))
                for j, i in enumerate(active)]

    return to_records, line, to_saved


def _train_group(ctx: dict, plan: _Plan, files, states, steps, active: list[int]) -> None:
    """The runs `active` side by side until the first of them reaches its stop; `states` and
    `steps` are updated in place."""
    config, chunk_rounds, print_fn = ctx["config"], ctx["chunk_rounds"], ctx["print_fn"]
    todo = min(plan.stops[i] - steps[i] for i in active)
    sel = jnp.asarray(active)
    per_run = (plan.warmups[sel], None if plan.predock is None else plan.predock[sel],
               None if plan.hook_on is None else plan.hook_on[sel], _group_hook_data(plan, sel))
    stacked = stack([states[i] for i in active])
    if ctx["mesh"] is not None:
        stacked = place_state(stacked, ctx["mesh"])
    run_chunk = _chunk_runner(ctx, _group_normalizer(plan, sel), stacked, per_run, len(active))
    base = [steps[i] for i in active]
    to_records, line, to_saved = _group_fns(config, plan, active, base, ctx["t_start"],
                                            ctx["eval_fn"], print_fn)
    eval_every = ctx["eval_every"]

    def evaluates(done):
        due = math.ceil(done / chunk_rounds) % eval_every == 0 or done >= todo
        return ctx["eval_fn"] is not None and due

    stacked = loop.run_chunks(run_chunk, stacked, 0, todo, chunk_rounds, [files[i] for i in active],
                              to_records, line, to_saved, print_fn=print_fn,
                              units_per_step=config.steps_per_round, log_every=ctx["log_every"],
                              checkpoint_every=ctx["checkpoint_every"], evaluates=evaluates)
    if [int(x) for x in stacked.step] != [b + todo for b in base]:
        raise RuntimeError(f"rounds {stacked.step} != {[b + todo for b in base]} counted on the host")
    for j, i in enumerate(active):  # stand-ins kept until the end: a later group stacks them
        states[i], steps[i] = _run_state(stacked, j, True), base[j] + todo


def _chunk_runner(ctx: dict, normalizer, stacked, per_run, k: int):
    """`run_chunk(states, n)` for run_chunks: the chunk program, compiled before the first
    chunk between progress lines (without a mesh), its metrics cut to the chunk's rounds."""
    config, env, cap = ctx["config"], ctx["env"], ctx["chunk_rounds"]
    warmups, predock, hook_on, hook_data = per_run
    hook, mesh = ctx["reward_hook"], ctx["mesh"]
    if mesh is not None:
        return lambda s, n: train_chunk(config, env, normalizer, s, n, warmups, predock, hook,
                                        hook_data, hook_on, mesh, capacity=cap)
    args = _chunk_args(config, env, normalizer, stacked, cap, 1, warmups, predock, hook,
                       hook_data, hook_on)
    fn = progress.compiled(_train_chunk, args, _chunk_what(config, cap, k),
                           lambda m: ctx["print_fn"](f"[{ALGO}] {m}"), static_argnums=_STATIC)

    def run_chunk(states, n):
        n, cap_ = _chunk_length(n, cap)
        states, metrics = fn(*_chunk_args(config, env, normalizer, states, cap_, n, warmups,
                                          predock, hook, hook_data, hook_on))
        return states, _first_rows(metrics, n, cap_)

    return run_chunk


def train(
    config,
    env,
    runs: Sequence[Run],
    normalizer: Normalizer | None = None,
    seed: int = 0,
    chunk_rounds: int = 10,
    log_every: int = 1,
    checkpoint_every: int = 1,
    max_to_keep: int = 3,
    eval_fn: Callable | None = None,
    eval_every: int = 10,
    print_fn: Callable = print,
    reward_hook: Callable | None = None,
    hook_aux=None,
    hook_data=None,
    mesh=None,
) -> tuple[list[TrainState], Normalizer]:
    """Train `runs` (one `Run` or several) side by side in one vmapped program until each has
    done its rounds, resuming each from its folder's latest checkpoint (same round count, same
    RNG stream, same env states).

    Every run starts from `seed` unless its `seed` says otherwise; a run is then the one it
    would be alone under that seed (training seeds side by side). A run's actor starts from its
    `init_policy` (with that file's normaliser) or fresh (with its `normalizer`, train's, or an
    identity one); runs whose normalisers differ each keep their own. `log_every`,
    `checkpoint_every`, `eval_every` count chunks of `chunk_rounds` rounds; the last chunk is
    always logged and checkpointed. `eval_fn(actor_params, normalizer) -> success rate` (the
    run's normaliser) is logged as `eval/success`; one that returns None logs nothing. A run
    that reaches its rounds is exported (mean actor and normaliser). `reward_hook` (hashable),
    its initial state `hook_aux` and its data `hook_data` go to `train_round` in the runs with
    `hooked` (a run's own `hook_aux`/`hook_data` in place of train's); the hook's state is
    checkpointed, its own config is not checked on resume. With `mesh`
    (`dockjax.sharding.data_mesh()`), every chunk runs data-parallel over its devices; a
    checkpoint holds plain arrays, so a run may resume on another device count.

    Runs advance together while they all have rounds to go before their `until`. When one
    stops, the rest go on as a smaller group, so runs that stand at different rounds (a kill
    between two runs' saves) still finish. Returns (the runs' states, run 0's normaliser).
    """
    config = freeze(config)
    validate(config)
    runs = [runs] if isinstance(runs, Run) else list(runs)
    if mesh is not None:
        check_mesh(config, mesh)
    if int(chunk_rounds) <= 0:
        raise ValueError("chunk_rounds must be positive")
    plan = _plan(config, env, runs, normalizer, reward_hook, seed, hook_data)
    ctx = dict(config=config, env=env, chunk_rounds=int(chunk_rounds), print_fn=print_fn,
               mesh=mesh, reward_hook=reward_hook, eval_fn=eval_fn,
               eval_every=eval_every, log_every=log_every, checkpoint_every=checkpoint_every)
    make = lambda: (loop.RunFiles(r.workdir, ALGO, c, n, s, r.tag, max_to_keep)  # noqa: E731
                    for r, c, n, s in zip(runs, plan.configs, plan.normalizers, plan.seeds,
                                          strict=True))
    with loop.opened(make) as files:
        for f in files:  # fail fast, before resetting (and compiling) the envs
            f.check()
        states = _starting_states(config, env, plan, files, hook_aux, reward_hook, print_fn)
        steps = [int(st.step) for st in states]
        if len({s - st for s, st in zip(plan.stops, steps, strict=True) if st < s}) > 1:
            print_fn(f"[{ALGO}] the runs stand at rounds {steps}: the ones behind go on in a "
                     "smaller group")
        ctx["t_start"] = time.perf_counter()
        while active := [i for i in range(len(runs)) if steps[i] < plan.stops[i]]:
            _train_group(ctx, plan, files, states, steps, active)
    states = [st if plan.hooked[i] else st.replace(aux=None) for i, st in enumerate(states)]
    for i, (run, state) in enumerate(zip(runs, states, strict=True)):
        if steps[i] >= plan.totals[i]:  # a run stopped short by `until` goes on later
            export_policy(run.export or os.path.join(run.workdir, "policy.npz"), state,
                          plan.normalizers[i], {"seed": plan.seeds[i],
                                                "init_policy_file": run.init_policy},
                          env_config=getattr(env, "config", None))  # None: an env of no config
    return states, plan.normalizers[0]
