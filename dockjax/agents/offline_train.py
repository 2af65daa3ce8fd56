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

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from types import ModuleType

import jax
import jax.numpy as jnp

from dockjax import progress, sharding
from dockjax.agents import bc, iql, td3bc
from dockjax.agents.critics import reduce_metric
from dockjax.data import transitions as table
from dockjax.normalization import Normalizer
from dockjax.training import loop, records, side_by_side
from dockjax.training.config import check_matmul_precision, freeze, matmul_precision_scope

ALGOS: dict[str, ModuleType] = {"bc": bc, "td3bc": td3bc, "iql": iql}


def _chunk(update_fn, config, state, transitions, num_updates, mesh=None):
    with matmul_precision_scope(config):
        return _chunk_scans(update_fn, config, state, transitions, num_updates, mesh)


def _chunk_scans(update_fn, config, state, transitions, num_updates, mesh, rows=None):
    def draw(s):
        rng, k_batch = jax.random.split(s.rng)
        batch = table.sample(transitions, k_batch, config.batch_size, rows)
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


def _side_by_side(update_fn, config, states, transitions, rows, active, num_updates):
    """Runs side by side: a chunk of each run on its own table (padded to the longest: `rows`
    are each one's real rows), vmapped. A run not `active` keeps its state (a run ahead of the
    others after a kill between two runs' saves waits while they catch up)."""
    def one(state, data, n, on):
        new, metrics = _chunk_scans(update_fn, config, state, data, num_updates, None, n)
        return jax.tree.map(lambda a, b: jnp.where(on, a, b), new, state), metrics

    with matmul_precision_scope(config):
        return jax.vmap(one)(states, transitions, rows, active)


_train_chunks = jax.jit(_side_by_side, static_argnums=(0, 1, 6))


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
                  num_updates: int, runs: int = 1) -> jax.stages.Compiled:
    """Compile the program of a `num_updates` chunk that `train` will call (one device), from
    shapes alone, before the dataset exists on the device. XLA compiles outside the GIL, so a
    thread can do it while the dataset loads; `train`'s first chunk then finds it compiled.
    `runs` > 1: the program of that many runs side by side, their tables padded to
    `num_transitions` rows (the longest). Returns the compiled program (its `as_text()` names
    the kernels a profile shows)."""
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
    if int(runs) == 1:
        return _train_chunk.lower(module.update, config, state, data, int(num_updates)).compile()
    k = int(runs)
    states = jax.eval_shape(lambda s: side_by_side.stack([s] * k), state)
    data = jax.tree.map(lambda x: jax.ShapeDtypeStruct((k,) + x.shape, x.dtype), data)
    rows, active = jax.ShapeDtypeStruct((k,), jnp.int32), jax.ShapeDtypeStruct((k,), jnp.bool_)
    return _train_chunks.lower(module.update, config, states, data, rows, active,
                               int(num_updates)).compile()


def warm_up(algo, config, obs_dim: int, act_dim: int, num_transitions: int | Sequence[int]
            ) -> None:
    """Compile what `train` builds before its first chunk, on placeholders of the shapes it
    will see: the learner's fresh state (its init's eager optimiser ops and jitted networks)
    and, for a learner with critics, the data's returns at its gamma, for each table's length
    in `num_transitions`. A thread can do it while another learner trains; `train` then finds
    them compiled (on an H200 with nothing beside them, IQL's state took 5.6 s on its first
    call and the returns of 5.1 M rows 5.4 s)."""
    _, module = _resolve(algo)
    config = freeze(config)
    low, high = -jnp.ones(act_dim, jnp.float32), jnp.ones(act_dim, jnp.float32)
    bounds = None if "gamma" not in config else (-1.0, 1.0)
    jax.block_until_ready(module.init(config, jax.random.PRNGKey(0), obs_dim, act_dim, None,
                                      low, high, bounds))
    sizes = [num_transitions] if isinstance(num_transitions, int) else num_transitions
    for n in sorted({int(n) for n in sizes}) if _learner_fields(config)[1] else ():
        z = jnp.zeros(n, jnp.float32)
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


def train_chunks(update_fn, config, states, transitions: table.Transitions, rows,
                 num_updates: int, active=None):
    """`train_chunk` for K runs side by side (`train`'s program): `states` and `transitions`
    stacked on a leading axis (`side_by_side.stack`, `table.stack_padded`), `rows` (K,) each
    table's real rows; `active` (K,) bool, default all: a run not active keeps its state.
    Returns (states, each run's metrics averaged over the chunk, (K,) leaves)."""
    config = freeze(config)
    check_matmul_precision(config)
    k = int(rows.shape[0])
    active = jnp.ones(k, jnp.bool_) if active is None else jnp.asarray(active, jnp.bool_)
    return _train_chunks(update_fn, config, states, transitions, jnp.asarray(rows, jnp.int32),
                         active, int(num_updates))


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


def calibration_warning(tag: str, record: dict, total: int) -> str | None:
    """The warning line (starting with `tag`, e.g. "[td3bc]") for a critic whose last record
    (step >= total) is off calibration by more than CALIBRATION_SLACK; None otherwise (or
    before the end)."""
    cal = record.get("q_calibration")
    if cal is None or record["step"] < total or abs(cal) <= CALIBRATION_SLACK:
        return None
    side = "above" if cal > 0 else "below"
    return (f"{tag} warning: at the end of training the critic's mean Q on the data lies "
            f"{abs(cal):.0%} of the mean |return| {side} the data's Monte-Carlo return "
            f"(q_calibration {cal:+.2f}): its values are not the returns of the data")


def _progress_line(tag: str, total: int):
    def line(_, record, left):
        shown = " ".join(f"{k}={v:.4g}" for k, v in record.items() if k in _SHOWN and v is not None)
        step = record["step"]
        return (f"{tag} {progress.bar(step, total)} {step}/{total} "
                f"{record['updates_per_s']:.0f} upd/s ETA {progress.eta(left)} {shown}")

    return line


def _record_fn(tag: str, bounds, print_fn, total: int):
    """A chunk's metrics -> its one record, with the critic's diagnostics and the chunk's
    evaluation if it had one ((success rate, seconds), which the learner's own wall clock
    leaves out)."""
    def to_records(metrics, step, chunk_rate, evaluation):
        record = {"step": step, **{k: records.json_value(v) for k, v in metrics.items()}}
        record.update(value_diagnostics(record, bounds))
        record["updates_per_s"] = chunk_rate
        if evaluation is not None:
            record["eval/success"], record["eval/seconds"] = evaluation
        if record.get("q_out_of_bounds"):
            print_fn(f"{tag} warning: the critic left its bounds at update {step}: Q in "
                     f"[{record['q_min']:.4g}, {record['q_max']:.4g}], returns in "
                     f"[{bounds[0]:.4g}, {bounds[1]:.4g}]")
        if record.get("q_fit_diverged"):
            print_fn(f"{tag} warning: the critic's fit diverged at update {step}: "
                     f"the fit in [{record['q_fit_min']:.4g}, {record['q_fit_max']:.4g}] behind "
                     f"outputs capped to [{bounds[0]:.4g}, {bounds[1]:.4g}]")
        warning = calibration_warning(tag, record, total)
        if warning:
            print_fn(warning)
        return record

    return to_records


def _evaluations(runs, due: list[int], actor_params, eval_fn, eval_runs) -> dict:
    """Run index -> (success rate, seconds) of each run in `due`: all in one call of
    `eval_runs(indices, actor_params)`, or run by run with `eval_fn`."""
    if not due:
        return {}
    if eval_runs is not None:
        t0 = time.perf_counter()
        rates = [float(x) for x in eval_runs(due, [actor_params(i) for i in due])]
        seconds = time.perf_counter() - t0
        return {i: (r, seconds) for i, r in zip(due, rates, strict=True)}
    out = {}
    for i in due:
        t0 = time.perf_counter()
        rate = float(eval_fn(actor_params(i), runs[i].normalizer))
        out[i] = (rate, time.perf_counter() - t0)
    return out


def _table(config, run: Run, data_normalized, mesh):
    data = (run.transitions if data_normalized
            else table.normalize(run.transitions, run.normalizer, run.critic_normalizer))
    data = fit_to_learner(config, data)
    data = jax.device_put(data) if mesh is None else place(data, mesh)
    table.check(data, obs_dim=run.normalizer.obs_dim, act_dim=run.normalizer.act_dim)
    return data


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of a learner: its table (raw units unless `train`'s `data_normalized`), its
    normaliser (and the critics' own, for clean critic observations), its folder, its seed
    and the tag its lines start with (default `[ALGO]`)."""

    transitions: table.Transitions
    normalizer: Normalizer
    workdir: str
    seed: int = 0
    critic_normalizer: Normalizer | None = None
    tag: str | None = None


def _tables(config, runs: Sequence[Run], data_normalized: bool, mesh):
    """(the table a chunk takes, each run's real rows or None for one run, each run's action
    range): one run's table, or the runs' tables side by side, each padded to the longest
    and placed as it is made, so the device holds one unpadded table beside the stack."""
    ranges = []

    def each():
        for r in runs:
            data = _table(config, r, data_normalized, mesh)
            ranges.append(action_range(data.actions))
            yield data

    if len(runs) == 1:
        return next(each()), None, ranges
    data, rows = table.stack_padded(each(), [r.transitions.size for r in runs])
    return data, rows, ranges


def _chunk_fn(module, config, data, rows, active: list[int], k: int, mesh):
    """run_chunks' `run_chunk(state, n)`: one run's plain chunk, or the runs' side by side
    with those not in `active` held."""
    if rows is None:
        return lambda s, n: train_chunk(module.update, config, s, data, n, mesh)
    on = jnp.asarray([i in active for i in range(k)])
    return lambda s, n: train_chunks(module.update, config, s, data, rows, n, on)


def _group_fns(runs, bounds, print_fn, total, active, base, chunk_updates, eval_every,
               stacked: bool, eval_fn, eval_runs):
    """run_chunks' per-chunk functions for the runs `active`, standing at updates `base`."""
    evaluated = eval_fn is not None or eval_runs is not None

    def due(step):
        return evaluated and (math.ceil(step / chunk_updates) % eval_every == 0 or step >= total)

    records_of = [_record_fn(runs[i].tag, bounds, print_fn, total) for i in active]

    def own(state, i):
        return side_by_side.take(state, i) if stacked else state

    def to_records(state, metrics, done, chunk_rate, evaluate):
        now = [i for j, i in enumerate(active) if evaluate and due(base[j] + done)]
        evals = _evaluations(runs, now, lambda i: own(state, i).actor_params, eval_fn, eval_runs)
        return [records_of[j]({k: v[i] for k, v in metrics.items()} if stacked else metrics,
                              base[j] + done, chunk_rate, evals.get(i))
                for j, i in enumerate(active)]

    def line(j, record, left):
        return _progress_line(runs[active[j]].tag, total)(j, record, left)

    return (to_records, line, lambda state: [own(state, i) for i in active],
            lambda done: any(due(b + done) for b in base))


def _starting_states(module, config, runs, files, data, ranges, bounds, total, print_fn):
    """Each run's state: restored from its checkpoint, or fresh from its seed."""
    states = []
    for r, f, (low, high) in zip(runs, files, ranges, strict=True):
        state = module.init(config, jax.random.PRNGKey(r.seed), data.obs_dim, data.act_dim,
                            r.normalizer, low, high, bounds)
        states.append(f.resume(state, total, "update", print_fn))
    return states


def train(
    algo,
    config,
    runs: Sequence[Run],
    total_updates: int,
    chunk_updates: int,
    eval_fn: Callable | None = None,
    log_every: int = 1,
    eval_every: int = 10,
    checkpoint_every: int = 1,
    max_to_keep: int = 3,
    data_normalized: bool = False,
    print_fn: Callable = print,
    mesh=None,
    bounds: tuple[float, float] | None = None,
    eval_runs: Callable | None = None,
) -> list:
    """Train `algo` ('bc' | 'td3bc' | 'iql' or a module with init/update) in each of `runs`
    (`Run`) until its state has applied `total_updates` updates, each resuming from the
    latest checkpoint in its folder. Several runs train side by side in one vmapped program,
    each on its own table (the seeds of a pipeline); a run is the one it would be alone, up
    to the order of float summation.

    The tables are normalised here with each run's normaliser unless `data_normalized`.
    `log_every`, `eval_every` and `checkpoint_every` count chunks of `chunk_updates` updates;
    the last chunk is always logged, evaluated and checkpointed. `eval_fn(actor_params,
    normalizer) -> float` (success rate) is logged as `eval/success`; `eval_runs(indices,
    actor_params) -> success rates`, when given, evaluates the runs due at a chunk in one call
    instead (runs side by side, one program). With `mesh`
    (`dockjax.sharding.data_mesh()`, one run only), every chunk runs data-parallel over its
    devices (`train_chunk`); checkpoints hold plain arrays, so a run may resume on another
    device count. `bounds` are the (low, high) of any discounted return in raw reward units
    (the critics' target clip). Runs that stand at different updates (a kill between two runs'
    saves) advance together until the first is done, then the rest go on. Returns the final
    TrainStates, one a run.
    """
    t_call = time.perf_counter()
    name, module = _resolve(algo)
    config = freeze(config)
    chunk_updates = int(chunk_updates)
    if chunk_updates <= 0:
        raise ValueError("chunk_updates must be positive")
    if mesh is not None and len(runs) != 1:
        raise ValueError(f"train: {len(runs)} runs with a mesh; data parallelism takes one run")
    runs = [dataclasses.replace(r, tag=r.tag or f"[{name}]") for r in runs]
    make = lambda: (loop.RunFiles(r.workdir, name, config, r.normalizer, r.seed, r.tag,  # noqa: E731
                                  max_to_keep) for r in runs)
    with loop.opened(make) as files:
        for f in files:  # fail fast, before building (and compiling) anything
            f.check()
        data, rows, ranges = _tables(config, runs, data_normalized, mesh)
        states = _starting_states(module, config, runs, files, data, ranges, bounds,
                                  total_updates, print_fn)
        if mesh is not None:
            sharding.check_divisible(int(config.batch_size), mesh)
            states = [place(states[0], mesh)]
        steps = [int(s.step) for s in states]
        start = list(steps)
        seconds = time.perf_counter() - t_call
        print_fn(f"{runs[0].tag} table and state ready in {seconds:.1f} s" if len(runs) == 1
                 else f"[{name}] {len(runs)} runs' tables and states ready in {seconds:.1f} s: "
                      "side by side in one program")
        state = states[0] if rows is None else side_by_side.stack(states)
        value_bounds = _bounds_in_units(states[0])
        while active := [i for i in range(len(runs)) if steps[i] < total_updates]:
            todo, base = total_updates - max(steps[i] for i in active), [steps[i] for i in active]
            to_records, line, to_saved, evaluates = _group_fns(
                runs, value_bounds, print_fn, total_updates, active, base, chunk_updates,
                eval_every, rows is not None, eval_fn, eval_runs)
            state = loop.run_chunks(
                _chunk_fn(module, config, data, rows, active, len(runs), mesh), state, 0, todo,
                chunk_updates, [files[i] for i in active], to_records, line, to_saved,
                print_fn=print_fn, log_every=log_every, checkpoint_every=checkpoint_every,
                evaluates=evaluates)
            for i, b in zip(active, base, strict=True):
                steps[i] = b + todo
    out = [state] if rows is None else [side_by_side.take(state, i) for i in range(len(runs))]
    _check_steps(runs, out, start, total_updates)
    return out


def _check_steps(runs, states, start, total_updates: int) -> None:
    """Each final state's own step count against what the host counted, blind, in chunks."""
    for r, s, first in zip(runs, states, start, strict=True):
        if int(s.step) != max(first, total_updates):
            raise RuntimeError(f"{r.tag} state.step {int(s.step)} != {total_updates} counted "
                               "on the host")


def run(algo, config, transitions: table.Transitions, normalizer: Normalizer, workdir: str,
        total_updates: int, chunk_updates: int, seed: int = 0,
        critic_normalizer: Normalizer | None = None, **kw):
    """One run of `train` (its other arguments as there): the final TrainState."""
    return train(algo, config, [Run(transitions, normalizer, workdir, seed, critic_normalizer)],
                 total_updates, chunk_updates, **kw)[0]
