"""Offline training driver shared by BC, TD3BC and IQL.

`train_chunk` runs many updates as one jitted `lax.scan`, sampling minibatches on the device so
the host is touched once per chunk. `run` is the resumable host loop around it
(`dockjax.training.loop.run_chunks`): metrics as JSON lines (and TensorBoard when
available), orbax checkpoints of the full TrainState with the normaliser, the config and the
seed, and a strict compatibility check on resume.

Data parallelism (`mesh=`, a `dockjax.sharding.data_mesh`): the chunk is jitted with in/out
shardings (GSPMD). The transition table and the TrainState are replicated (the table is
sampled by index, so every device can gather its own rows); each sampled minibatch is split
over 'data' by a sharding constraint, so the compiler computes the losses and gradients
data-parallel and all-reduces them. The indices are drawn over the global batch as on one
device, so N devices give one device's numbers up to the order of float summation.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from types import ModuleType

import jax
import jax.numpy as jnp

from dockjax import progress, sharding
from dockjax.agents import bc, iql, td3bc
from dockjax.agents.critics import reduce_metric
from dockjax.data import transitions as table
from dockjax.normalization import Normalizer
from dockjax.training import loop, records
from dockjax.training.config import check_matmul_precision, freeze, matmul_precision_scope

ALGOS: dict[str, ModuleType] = {"bc": bc, "td3bc": td3bc, "iql": iql}


def _chunk(update_fn, config, state, transitions, num_updates, mesh=None):
    with matmul_precision_scope(config):
        return _chunk_scans(update_fn, config, state, transitions, num_updates, mesh)


def _chunk_scans(update_fn, config, state, transitions, num_updates, mesh):
    def draw(s):
        rng, k_batch = jax.random.split(s.rng)
        batch = table.sample(transitions, k_batch, config.batch_size)
        if mesh is not None:
            batch = jax.lax.with_sharding_constraint(batch, sharding.batch_sharding(mesh))
        return s.replace(rng=rng), batch

    def body(s, _):
        s, batch = draw(s)
        return update_fn(config, s, batch)

    # An algorithm with `update_fn.block = (size_fn, block_fn)` (TD3BC) runs `size` updates per
    # scan step without its per-update conditional, when the chunk splits into whole blocks. The
    # block draws its batches where `body` would, so both paths give the same state. (The block
    # assumes `state.step` is a multiple of `size`: true when every earlier chunk was whole blocks.)
    size_fn, block_fn = getattr(update_fn, "block", (None, None))
    size = size_fn(config) if size_fn is not None else 1
    if size > 1 and num_updates % size == 0:
        def block_body(s, _):
            return block_fn(config, s, draw)

        state, metrics = jax.lax.scan(block_body, state, None, length=num_updates // size)
    else:
        state, metrics = jax.lax.scan(body, state, None, length=num_updates)
    # nanmean: an update marks a metric it did not measure (e.g. TD3's delayed actor) with NaN.
    # Extremes stay extremes: a chunk's `_max` is its largest, `_min` its smallest.
    return state, {k: reduce_metric(k)(m, axis=0) for k, m in metrics.items()}


_train_chunk = jax.jit(_chunk, static_argnums=(0, 1, 4))


@functools.cache
def _sharded_train_chunk(mesh):
    # One jit object per mesh (equal meshes hash alike), so chunks hit its compile cache.
    rep = sharding.replicated(mesh)
    return jax.jit(functools.partial(_chunk, mesh=mesh), static_argnums=(0, 1, 4),
                   in_shardings=(rep, rep), out_shardings=(rep, rep))


def place(tree, mesh):
    """Replicate a TrainState or a transition table over `mesh` (no-op where it already is)."""
    return sharding.replicate(tree, mesh)


def _learner_fields(config) -> tuple[bool, bool]:
    """Whether a learner's table holds the critics' own observations, and the data's returns:
    only learners with critics (a `critic` config) use either."""
    if "critic" not in config:
        return False, False
    return config.critic.observation == "clean", True


def fit_to_learner(config, data: table.Transitions) -> table.Transitions:
    """The (normalised) table as this learner trains on it: the clean critic observations kept
    only where its critics see them, and the data's Monte-Carlo returns at its gamma added for
    the critics' calibration (dropped for a learner without critics, so no memory is spent)."""
    critic_obs, returns = _learner_fields(config)
    if config.get("critic") is not None and config.critic.observation not in ("clean", "noisy"):
        raise ValueError(f"critic.observation = {config.critic.observation!r}: 'clean' or 'noisy'")
    if critic_obs and data.critic_observations is None:
        raise ValueError("critic.observation = 'clean', but the table holds no clean observations: "
                         "load them with critic_observation='clean', or set critic.observation='noisy'")
    if not critic_obs:
        data = data.replace(critic_observations=None, next_critic_observations=None)
    mc = (table.discounted_returns(data.rewards, data.terminated, data.truncated, float(config.gamma))
          if returns else None)
    return data.replace(mc_returns=mc)


def compile_chunk(algo, config, obs_dim: int, act_dim: int, num_transitions: int,
                  num_updates: int) -> jax.stages.Compiled:
    """Compile the program of a `num_updates` chunk that `run` will call (one device), from
    shapes alone, before the dataset exists on the device. XLA compiles outside the GIL, so a
    thread can do it while the dataset loads; `run`'s first chunk then finds it compiled.
    Returns the compiled program (its `as_text()` names the kernels a profile shows)."""
    _, module = _resolve(algo)
    config = freeze(config)
    check_matmul_precision(config)

    def f32(*shape):
        return jax.ShapeDtypeStruct(shape, jnp.float32)

    n = int(num_transitions)
    critic_obs, returns = _learner_fields(config)
    data = table.Transitions(observations=f32(n, obs_dim), actions=f32(n, act_dim), rewards=f32(n),
                          next_observations=f32(n, obs_dim), terminated=f32(n), truncated=f32(n),
                          critic_observations=f32(n, obs_dim) if critic_obs else None,
                          next_critic_observations=f32(n, obs_dim) if critic_obs else None,
                          mc_returns=f32(n) if returns else None)
    state = jax.eval_shape(
        lambda low, high: module.init(config, jax.random.PRNGKey(0), obs_dim, act_dim, None,
                                      low, high),
        f32(act_dim), f32(act_dim))
    return _train_chunk.lower(module.update, config, state, data, int(num_updates)).compile()


def warm_up(algo, config, obs_dim: int, act_dim: int, num_transitions: int) -> None:
    """Compile what `run` builds before its first chunk, on placeholders of the shapes it will
    see: the learner's fresh state (its init's eager optimiser ops and jitted networks) and,
    for a learner with critics, the data's returns at its gamma. A thread can do it while
    another learner trains; `run` then finds them compiled (on an H200 with nothing beside
    them, IQL's state took 5.6 s on its first call and the returns of 5.1 M rows 5.4 s)."""
    _, module = _resolve(algo)
    config = freeze(config)
    low, high = -jnp.ones(act_dim, jnp.float32), jnp.ones(act_dim, jnp.float32)
    bounds = None if "gamma" not in config else (-1.0, 1.0)
    jax.block_until_ready(module.init(config, jax.random.PRNGKey(0), obs_dim, act_dim, None,
                                      low, high, bounds))
    if _learner_fields(config)[1]:
        z = jnp.zeros(int(num_transitions), jnp.float32)
        jax.block_until_ready(table.discounted_returns(z, z, z, float(config.gamma)))


def train_chunk(update_fn, config, state, transitions: table.Transitions, num_updates: int,
                mesh=None):
    """`num_updates` calls of `update_fn(config, state, batch)` with batches drawn from
    `transitions` (already normalised) using the key in `state.rng`.

    With `mesh` (`dockjax.sharding.data_mesh`), state and table are replicated over it
    (`place`, a no-op when they already are) and each minibatch split over 'data';
    `config.batch_size` must be divisible by the device count.

    Returns (state, metrics averaged over the chunk).
    """
    config = freeze(config)
    check_matmul_precision(config)
    if mesh is None:
        return _train_chunk(update_fn, config, state, transitions, int(num_updates))
    sharding.check_divisible(int(config.batch_size), mesh)
    return _sharded_train_chunk(mesh)(update_fn, config, place(state, mesh),
                                      place(transitions, mesh), int(num_updates))


def _resolve(algo) -> tuple[str, ModuleType]:
    if isinstance(algo, str):
        if algo not in ALGOS:
            raise ValueError(f"unknown algo {algo!r}; known: {sorted(ALGOS)}")
        return algo, ALGOS[algo]
    return algo.__name__.rsplit(".", 1)[-1], algo


def action_range(normalized_actions):
    """Per-dimension min/max of the normalised dataset actions (the eq. (10) clip box)."""
    return jnp.min(normalized_actions, axis=0), jnp.max(normalized_actions, axis=0)


# --------------------------------------------------------------------------------------------
# Host loop


# The metrics a progress line shows; metrics.jsonl and TensorBoard keep them all.
_SHOWN = ("critic_loss", "value_loss", "actor_loss", "bc_mse", "lambda", "q_mean", "mc_mean",
          "q_calibration", "q_min", "q_max", "adv_std", "weight_std", "eval/success")


def _bounds_in_units(state):
    if not hasattr(state, "value_low"):
        return None
    return float(state.value_low), float(state.value_high)


# How far past a bound, as a share of the bounds' span, the fit behind capped critic outputs
# may run before a chunk's record calls it diverged. In normal work the fit leans a few cap
# widths past the upper bound where the data's returns come close to it (on CPU data 35 units,
# 1.3 % of the span, at 60 k updates); a diverged critic's runs to 1e4 and more.
FIT_SLACK = 0.1


def value_diagnostics(record: dict, bounds) -> dict:
    """From a chunk's metrics: the critic's calibration, (mean Q on the data - mean Monte-Carlo
    return) / mean |return|; its largest |Q|; whether Q left the bounds of any return; and,
    for capped outputs, whether the fit behind them ran FIT_SLACK of the span past a bound (a
    critic diverging under its cap)."""
    out = {}
    if record.get("q_max") is not None and record.get("q_min") is not None:
        out["q_abs_max"] = max(abs(record["q_max"]), abs(record["q_min"]))
        if bounds is not None:
            out["q_out_of_bounds"] = float(record["q_max"] > bounds[1] or record["q_min"] < bounds[0])
    if bounds is not None and record.get("q_fit_max") is not None:
        slack = FIT_SLACK * (bounds[1] - bounds[0])
        out["q_fit_diverged"] = float(record["q_fit_max"] > bounds[1] + slack
                                      or record["q_fit_min"] < bounds[0] - slack)
    if record.get("mc_abs_mean") and record.get("q_mean") is not None:
        out["q_calibration"] = (record["q_mean"] - record["mc_mean"]) / record["mc_abs_mean"]
    return out


# How far (a share of the mean |return|) the critic's mean Q on the data may lie from the data's
# mean Monte-Carlo return when training ends before a line says it is not estimating returns.
# At paper scale on nominal data both critics ended within 0.03; on randomized data TD3BC's
# ended at +0.65 while IQL's stayed within 0.07 (docs/STUDIES.md, "Training under randomized
# dynamics"). Early in training a fresh critic is far off by construction, so only the end counts.
CALIBRATION_SLACK = 0.3


def calibration_warning(name: str, record: dict, total: int) -> str | None:
    """The warning line for a critic whose last record (step >= total) is off calibration by
    more than CALIBRATION_SLACK; None otherwise (or before the end)."""
    cal = record.get("q_calibration")
    if cal is None or record["step"] < total or abs(cal) <= CALIBRATION_SLACK:
        return None
    side = "above" if cal > 0 else "below"
    return (f"[{name}] warning: at the end of training the critic's mean Q on the data lies "
            f"{abs(cal):.0%} of the mean |return| {side} the data's Monte-Carlo return "
            f"(q_calibration {cal:+.2f}): its values are not the returns of the data")


def _progress_line(name: str, total: int):
    def line(_, record, left):
        shown = " ".join(f"{k}={v:.4g}" for k, v in record.items() if k in _SHOWN and v is not None)
        step = record["step"]
        return (f"[{name}] {progress.bar(step, total)} {step}/{total} "
                f"{record['updates_per_s']:.0f} upd/s ETA {progress.eta(left)} {shown}")

    return line


def _record_fn(name: str, normalizer: Normalizer, bounds, eval_fn, print_fn, total: int):
    """A chunk's metrics -> its one record, with the critic's diagnostics and, when due, the
    evaluation (whose seconds the learner's own wall clock leaves out)."""
    def to_records(state, metrics, step, chunk_rate, evaluate):
        record = {"step": step, **{k: records.json_value(v) for k, v in metrics.items()}}
        record.update(value_diagnostics(record, bounds))
        record["updates_per_s"] = chunk_rate
        if evaluate:
            t_eval = time.perf_counter()
            record["eval/success"] = float(eval_fn(state.actor_params, normalizer))
            record["eval/seconds"] = time.perf_counter() - t_eval
        if record.get("q_out_of_bounds"):
            print_fn(f"[{name}] warning: the critic left its bounds at update {step}: Q in "
                     f"[{record['q_min']:.4g}, {record['q_max']:.4g}], returns in "
                     f"[{bounds[0]:.4g}, {bounds[1]:.4g}]")
        if record.get("q_fit_diverged"):
            print_fn(f"[{name}] warning: the critic's fit diverged at update {step}: "
                     f"the fit in [{record['q_fit_min']:.4g}, {record['q_fit_max']:.4g}] behind "
                     f"outputs capped to [{bounds[0]:.4g}, {bounds[1]:.4g}]")
        warning = calibration_warning(name, record, total)
        if warning:
            print_fn(warning)
        return [record]

    return to_records


def _table(config, transitions, normalizer, critic_normalizer, data_normalized, mesh):
    data = (transitions if data_normalized
            else table.normalize(transitions, normalizer, critic_normalizer))
    data = fit_to_learner(config, data)
    data = jax.device_put(data) if mesh is None else place(data, mesh)
    table.check(data, obs_dim=normalizer.obs_dim, act_dim=normalizer.act_dim)
    return data


def run(
    algo,
    config,
    transitions: table.Transitions,
    normalizer: Normalizer,
    workdir: str,
    total_updates: int,
    chunk_updates: int,
    eval_fn: Callable | None = None,
    log_every: int = 1,
    eval_every: int = 10,
    checkpoint_every: int = 1,
    max_to_keep: int = 3,
    seed: int = 0,
    data_normalized: bool = False,
    print_fn: Callable = print,
    mesh=None,
    critic_normalizer: Normalizer | None = None,
    bounds: tuple[float, float] | None = None,
):
    """Train `algo` ('bc' | 'td3bc' | 'iql' or a module with init/update) until the state has
    applied `total_updates` updates, resuming from the latest checkpoint in `workdir`.

    `transitions` are in raw units unless `data_normalized`; they are normalised here with
    `normalizer`. `log_every`, `eval_every` and `checkpoint_every` count chunks of
    `chunk_updates` updates; the last chunk is always logged, evaluated and checkpointed.
    `eval_fn(actor_params, normalizer) -> float` (success rate) is logged as `eval/success`.
    With `mesh` (`dockjax.sharding.data_mesh()`), every chunk runs data-parallel over its
    devices (`train_chunk`); checkpoints hold plain arrays, so a run may resume on another
    device count. The critics' own (clean) observations, when `transitions` holds them, are
    normalised with `critic_normalizer`; `bounds` are the (low, high) of any discounted return
    in raw reward units (the critics' target clip). Returns the final TrainState.
    """
    t_call = time.perf_counter()
    name, module = _resolve(algo)
    config = freeze(config)
    chunk_updates = int(chunk_updates)
    if chunk_updates <= 0:
        raise ValueError("chunk_updates must be positive")
    data = _table(config, transitions, normalizer, critic_normalizer, data_normalized, mesh)
    low, high = action_range(data.actions)
    make = lambda: [loop.RunFiles(workdir, name, config, normalizer, seed, f"[{name}]",  # noqa: E731
                                  max_to_keep)]
    with loop.opened(make) as (files,):
        files.check()  # fail fast, before building (and compiling) anything
        state = module.init(config, jax.random.PRNGKey(seed), data.obs_dim, data.act_dim,
                            normalizer, low, high, bounds)
        state = files.resume(state, total_updates, "update", print_fn)
        if mesh is not None:
            sharding.check_divisible(int(config.batch_size), mesh)
            state = place(state, mesh)
        step = int(state.step)
        print_fn(f"[{name}] table and state ready in {time.perf_counter() - t_call:.1f} s")

        def evaluates(step):
            due = math.ceil(step / chunk_updates) % eval_every == 0 or step >= total_updates
            return eval_fn is not None and due

        state = loop.run_chunks(
            lambda s, n: train_chunk(module.update, config, s, data, n, mesh), state, step,
            total_updates, chunk_updates, [files],
            _record_fn(name, normalizer, _bounds_in_units(state), eval_fn, print_fn, total_updates),
            _progress_line(name, total_updates), lambda s: [s], print_fn=print_fn,
            log_every=log_every, checkpoint_every=checkpoint_every, evaluates=evaluates)
        if int(state.step) != max(step, total_updates):  # the host counted chunks blind
            raise RuntimeError(f"state.step {int(state.step)} != {total_updates} counted on the host")
    return state
