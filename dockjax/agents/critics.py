"""What the offline critics share (TD3BC's twins, IQL's twins and value net): which
observation they see, the reward scale they learn in, bounded Bellman targets, clipped inputs,
and the value diagnostics of the progress lines.

Each learner config holds these fields under `critic` (`critic_defaults`). They are the [D]
engineering the paper leaves open; `paper_critic()` gives the plain variant of its text.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import optax

from dockjax.agents.networks import EnsembleCritic
from dockjax.data import transitions as table
from dockjax.data.transitions import Transitions


def critic_defaults() -> ml_collections.ConfigDict:
    """The defaults: each a [D] choice with its reason."""
    c = ml_collections.ConfigDict()
    c.observation = "clean"  # [P §3.2] what the critics see: "clean" or "noisy" (the actor's)
    # [D] Rewards times this, for learning only: eq. (16) gives at most 0.01 a step, less than
    # the critics' own errors; 1/dt makes the best step 2. lambda = alpha / mean|Q| is
    # unchanged by it.
    c.reward_scale = 200.0
    c.layer_norm = True  # [D] LayerNorm before each hidden activation of the critics
    # [D] normalised critic inputs clipped to +-this (None: off): impact rows of the data reach
    # 108-199 sigma in the contact wrench, where an MLP extrapolates without limit.
    c.input_clip = 10.0
    # [D] Bellman targets clipped to the discounted-return bounds the rewards imply (the env's
    # reward.return_bounds, times reward_scale): Q cannot run past what any episode could earn.
    c.clip_targets = True
    # [D] Critic outputs kept inside the same bounds by a soft cap of this width, in raw reward
    # units (scaled like the rewards; None: unbounded outputs). Clipped targets alone do not
    # bound the fit: on an H100 at paper scale TD3BC's largest Q on the data reached 211-225
    # and IQL's 217 against the bound 202. 0.01 is eq. (16)'s best step, so values a few steps
    # from success keep almost all their gradient.
    c.output_softness = 0.01
    return c


def paper_critic() -> ml_collections.ConfigDict:
    """The critics as the paper's text gives them: noisy inputs as trained, raw rewards, no
    LayerNorm, no clipping."""
    c = critic_defaults()
    c.observation, c.reward_scale, c.layer_norm, c.clip_targets = "noisy", 1.0, False, False
    c.input_clip, c.output_softness = None, None
    return c


def critic_inputs(config, batch: Transitions):
    """The (next) observations the critics see, clipped to +-input_clip."""
    obs, next_obs = table.critic_inputs(batch)
    clip = config.critic.get("input_clip")
    if clip is None:
        return obs, next_obs
    return jnp.clip(obs, -clip, clip), jnp.clip(next_obs, -clip, clip)


def bellman_targets(config, rewards, terminated, next_q, value_low, value_high):
    """reward_scale * r + gamma * (1 - terminated) * next_q, clipped to the value bounds when
    config.critic.clip_targets. Truncation is not termination: it bootstraps."""
    y = config.critic.reward_scale * rewards + config.gamma * (1.0 - terminated) * next_q
    if config.critic.clip_targets:
        y = jnp.clip(y, value_low, value_high)
    return y


def bounded_values(config, values, low, high):
    """Critic outputs inside (low, high): high - w softplus((high - v) / w), then the same at
    low, w = output_softness x reward_scale. Within a few w of neither bound they are the
    outputs themselves; unbounded (infinite) sides and output_softness None leave them as
    they are."""
    softness = config.critic.get("output_softness")
    if softness is None:
        return values
    w = softness * config.critic.reward_scale

    def cap(v, bound, sign):  # sign +1: an upper bound, -1: a lower one
        finite = jnp.isfinite(bound)
        b = jnp.where(finite, bound, 0.0)  # keeps inf out of the branch where() drops
        return jnp.where(finite, b - sign * w * jax.nn.softplus(sign * (b - v) / w), v)

    return cap(cap(values, high, 1.0), low, -1.0)


def value_bounds(config, bounds) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The (low, high) of a return in raw reward units, scaled into the critics' units;
    None: unbounded."""
    low, high = (-jnp.inf, jnp.inf) if bounds is None else bounds
    scale = config.critic.reward_scale
    return jnp.float32(low * scale), jnp.float32(high * scale)


def twin_critics(config) -> EnsembleCritic:
    """The two Q networks of a learner config (`hidden_sizes`, `critic.layer_norm`)."""
    return EnsembleCritic(hidden_sizes=tuple(config.hidden_sizes), num_critics=2,
                          layer_norm=bool(config.critic.layer_norm))


def learner_fields(config, actor_params, critic_params, bounds) -> dict:
    """The state fields both offline actor-critics start with: the actor and the twin critics
    (target = online), their Adam states, the return bounds and the step count."""
    value_low, value_high = value_bounds(config, bounds)
    return dict(
        actor_params=actor_params,
        critic_params=critic_params,
        critic_target_params=critic_params,
        actor_opt_state=optax.adam(config.actor_lr).init(actor_params),
        critic_opt_state=optax.adam(config.critic_lr).init(critic_params),
        value_low=value_low,
        value_high=value_high,
        step=jnp.zeros((), jnp.int32),
    )


def value_metrics(q, batch: Transitions, scale: float, fit=None) -> dict:
    """Q on the data's own actions against the data's Monte-Carlo return (both in the critics'
    units): the calibration the progress lines show. `fit`: the critic's outputs before
    `bounded_values`, whose extremes say how hard the fit leans on the bounds."""
    # `_max`/`_min` names: offline_train keeps the extreme over a chunk, not the mean.
    out = {"q_mean": jnp.mean(q), "q_max": jnp.max(q), "q_min": jnp.min(q)}
    if fit is not None:
        out.update(q_fit_max=jnp.max(fit), q_fit_min=jnp.min(fit))
    if batch.mc_returns is not None:
        mc = scale * batch.mc_returns
        out.update(mc_mean=jnp.mean(mc), mc_abs_mean=jnp.mean(jnp.abs(mc)))
    return out


def reduce_metric(name: str):
    """How per-update metrics of one name combine over several updates: a `_max` name keeps the
    largest, a `_min` the smallest, the rest their mean (NaN: not measured that update)."""
    if name.endswith("_max"):
        return jnp.nanmax
    if name.endswith("_min"):
        return jnp.nanmin
    return jnp.nanmean
