"""Adversarial motion priors (Peng et al. 2021) for the Table 4 AMP baseline.

A discriminator D scores state transitions (s, s') of CLEAN observations: the expert's should
score +1, the policy's -1 (least-squares GAN, which gives bounded, non-saturating targets and
so a reward that does not vanish once D wins). A gradient penalty on expert samples keeps D
smooth around the expert manifold, which is what makes its output usable as a reward. The
style reward r = max(0, 1 - 0.25 (d - 1)^2) is 1 on expert-like transitions and 0 at d <= -1.

PPO integration is a reward hook (`RewardHook`), called by `ppo.train_round` on each round's
trajectory before GAE: it scores the transitions with the current discriminator, mixes
r = task_weight * r_task + style_weight * r_style, then takes `updates_per_round` discriminator
steps on fresh expert / policy minibatches. The discriminator state rides in the PPO
TrainState's `aux` (checkpointed with it); the expert transitions go in as `hook_data`, a
separate traced argument, so they are neither checkpointed nor baked into the program.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar

import chex
import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import struct

from dockjax.agents.networks import MLP


def default_config() -> ml_collections.ConfigDict:
    """Peng et al. 2021 where it applies; [D] marks our choices."""
    c = ml_collections.ConfigDict()
    c.hidden_sizes = (256, 256)
    c.activation = "relu"
    c.lr = 1e-4
    c.adam_b1 = 0.9  # [D]
    c.gp_weight = 10.0  # w_gp: the penalty is (w_gp / 2) E_expert ||grad_x D||^2
    c.style_weight = 0.5
    c.task_weight = 0.5
    c.batch_size = 512  # per side (expert, policy) of one discriminator step
    c.updates_per_round = 10  # [D] discriminator steps per PPO round
    return c


@struct.dataclass
class DiscState:
    params: dict
    opt_state: optax.OptState
    obs_mean: jax.Array  # (obs_dim,) applied to s and s' alike
    obs_std: jax.Array
    step: jax.Array  # int32 discriminator updates done


@struct.dataclass
class ExpertData:
    """Expert transitions of clean observations, (N, obs_dim) each."""

    obs: jax.Array
    next_obs: jax.Array


def _net(config) -> MLP:
    return MLP(tuple(config.hidden_sizes), 1, config.activation)


def _optimizer(config) -> optax.GradientTransformation:
    return optax.adam(config.lr, b1=config.adam_b1)


@functools.partial(jax.jit, static_argnums=(0, 1, 3))
def _init_params(hidden_sizes, activation, key, obs_dim):
    # Jitted and keyed on the architecture only, as the offline learners' inits: eager Flax
    # init compiles every random op separately, seconds on a GPU in the baselines stage.
    return MLP(hidden_sizes, 1, activation).init(key, jnp.zeros((1, 2 * obs_dim)))["params"]


def init(config, key, obs_dim: int, obs_mean=None, obs_std=None) -> DiscState:
    """A fresh discriminator on (s, s') pairs of `obs_dim`-d observations, normalised with
    (obs_mean, obs_std) (default: none), e.g. the PPO normaliser's or the expert data's."""
    obs_dim = int(obs_dim)
    mean = jnp.zeros((obs_dim,), jnp.float32) if obs_mean is None else jnp.asarray(obs_mean, jnp.float32)
    std = jnp.ones((obs_dim,), jnp.float32) if obs_std is None else jnp.asarray(obs_std, jnp.float32)
    chex.assert_shape([mean, std], (obs_dim,))
    params = _init_params(tuple(config.hidden_sizes), config.activation, key, obs_dim)
    return DiscState(params=params, opt_state=_optimizer(config).init(params), obs_mean=mean,
                     obs_std=std, step=jnp.zeros((), jnp.int32))


def make_expert(obs, next_obs) -> ExpertData:
    """Checked float32 expert pairs; from `data.load_transitions`, pass
    info['clean_observations'], info['next_clean_observations']."""
    obs, next_obs = jnp.asarray(obs, jnp.float32), jnp.asarray(next_obs, jnp.float32)
    chex.assert_rank(obs, 2)
    chex.assert_equal_shape([obs, next_obs])
    return ExpertData(obs=obs, next_obs=next_obs)


def _inputs(state: DiscState, s, s_next):
    chex.assert_equal_shape([s, s_next])
    chex.assert_shape(s, (..., state.obs_mean.shape[0]))
    # Same statistics on both halves: D must compare s and s' in one frame to see the motion.
    norm = lambda x: (x - state.obs_mean) / state.obs_std
    return jnp.concatenate([norm(s), norm(s_next)], axis=-1)


def _apply(config, params, x):
    return _net(config).apply({"params": params}, x)[..., 0]


def discriminate(config, state: DiscState, s, s_next, params=None):
    """D(s, s') for (..., obs_dim) pairs -> (...). `params` overrides `state.params`."""
    return _apply(config, state.params if params is None else params, _inputs(state, s, s_next))


def style_reward(config, state: DiscState, s, s_next):
    """max(0, 1 - 0.25 (D(s, s') - 1)^2), no gradient (it is a reward, not a loss)."""
    d = jax.lax.stop_gradient(discriminate(config, state, s, s_next))
    return jnp.maximum(0.0, 1.0 - 0.25 * jnp.square(d - 1.0))


def mix_rewards(config, task_reward, style):
    chex.assert_equal_shape([task_reward, style])
    return config.task_weight * task_reward + config.style_weight * style


def loss(config, params, state: DiscState, expert_batch, policy_batch):
    """LSGAN loss plus the expert gradient penalty -> (loss, metrics)."""
    x_e = _inputs(state, *expert_batch)
    x_p = _inputs(state, *policy_batch)
    d_e = _apply(config, params, x_e)
    d_p = _apply(config, params, x_p)
    # Per-sample input gradient: the sum's gradient separates because samples don't interact.
    grad_x = jax.grad(lambda x: jnp.sum(_apply(config, params, x)))(x_e)
    gp = jnp.mean(jnp.sum(jnp.square(grad_x), axis=-1))
    ls = 0.5 * (jnp.mean(jnp.square(d_e - 1.0)) + jnp.mean(jnp.square(d_p + 1.0)))
    total = ls + 0.5 * config.gp_weight * gp
    metrics = {
        "disc_loss": total,
        "disc_ls_loss": ls,
        "disc_gp": gp,
        "d_expert": jnp.mean(d_e),
        "d_policy": jnp.mean(d_p),
        "disc_acc": 0.5 * (jnp.mean((d_e > 0).astype(jnp.float32))
                           + jnp.mean((d_p < 0).astype(jnp.float32))),
    }
    return total, jax.tree.map(jax.lax.stop_gradient, metrics)


def update(config, state: DiscState, expert_batch, policy_batch):
    """One Adam step on batches of (s, s') pairs, each (n, obs_dim) -> (state, metrics)."""
    chex.assert_equal_shape([*expert_batch, *policy_batch])
    grads, metrics = jax.grad(lambda p: loss(config, p, state, expert_batch, policy_batch),
                              has_aux=True)(state.params)
    upd, opt_state = _optimizer(config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, upd)
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), metrics


def _sample(key, pairs, n):
    idx = jax.random.randint(key, (n,), 0, pairs[0].shape[0])
    return tuple(x[idx] for x in pairs)


def update_many(config, state: DiscState, expert: ExpertData, policy_pairs, key, num_updates):
    """`num_updates` steps, each on fresh uniform minibatches of both sides (a scan)
    -> (state, metrics averaged over the steps)."""

    def body(s, k):
        k_e, k_p = jax.random.split(k)
        e = _sample(k_e, (expert.obs, expert.next_obs), config.batch_size)
        p = _sample(k_p, policy_pairs, config.batch_size)
        return update(config, s, e, p)

    state, m = jax.lax.scan(body, state, jax.random.split(key, num_updates))
    return state, jax.tree.map(jnp.mean, m)


@dataclasses.dataclass(frozen=True)
class RewardHook:
    """The `reward_hook` for `ppo.train_round`: hashable (a static jit argument) as long as
    `config` is frozen, which `__post_init__` ensures."""

    config: Any
    # The metrics this hook adds to a round's (ppo.train leaves them out of the records of
    # runs side by side that have no hook).
    metric_prefix: ClassVar[str] = "amp/"

    def __post_init__(self):
        if not isinstance(self.config, ml_collections.FrozenConfigDict):
            object.__setattr__(self, "config", ml_collections.FrozenConfigDict(self.config))

    def __call__(self, aux: DiscState, data: ExpertData, traj, key):
        """(disc state, expert data, trajectory (T, B, ...), key) -> (disc state, mixed
        rewards (T, B), metrics)."""
        c = self.config
        chex.assert_rank(traj.reward, 2)
        # Scored before the update: the reward is the judgement of the D the rollout faced.
        style = style_reward(c, aux, traj.clean_obs, traj.next_clean_obs)
        rewards = mix_rewards(c, traj.reward, style)
        flat = lambda x: x.reshape((-1, x.shape[-1]))
        aux, m = update_many(c, aux, data, (flat(traj.clean_obs), flat(traj.next_clean_obs)), key,
                             c.updates_per_round)
        m = {f"amp/{k}": v for k, v in m.items()}
        m["amp/style_reward"] = style.mean()
        m["amp/mixed_reward"] = rewards.mean()
        return aux, rewards, m
