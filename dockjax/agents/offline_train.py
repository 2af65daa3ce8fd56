"""Offline training driver shared by BC, TD3BC and IQL.

`train_chunk` runs many updates as one jitted `lax.scan`, sampling minibatches on the device so
the host is touched once per chunk. `run` is the resumable host loop around it: metrics as JSON
lines (and TensorBoard when available), orbax checkpoints of the full TrainState together with
the normaliser, the config and the seed, and a strict compatibility check on resume.

Data parallelism (`mesh=`, a `dockjax.sharding.data_mesh`): the chunk is jitted with in/out
shardings (GSPMD). The transition table and the TrainState are replicated (the table is
sampled by index, so every device can gather its own rows); each sampled minibatch is split
over 'data' by a sharding constraint, so the compiler computes the losses and gradients
data-parallel and all-reduces them. The indices are drawn over the global batch as on one
device, so N devices give one device's numbers up to the order of float summation.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import json
import math
import os
import time
from collections.abc import Callable
from types import ModuleType

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from dockjax import progress, sharding
from dockjax.agents import bc, iql, td3bc
from dockjax.agents import offline_data as od
from dockjax.agents.critics import reduce_metric
from dockjax.normalization import Normalizer

ALGOS: dict[str, ModuleType] = {"bc": bc, "td3bc": td3bc, "iql": iql}
CHECKPOINT_FORMAT = 1


def _freeze(config) -> ml_collections.FrozenConfigDict:
    # Frozen configs are hashable, so they can be static jit arguments and hit the compile cache.
    if isinstance(config, ml_collections.FrozenConfigDict):
        return config
    return ml_collections.FrozenConfigDict(config)


# Values of a learner config's `matmul_precision` (jax.default_matmul_precision's names).
# "bfloat16" is JAX's name for Precision.DEFAULT, which a GPU already runs as TF32; the
# dot-algorithm preset "BF16_BF16_F32" is what asks for bfloat16 operands (float32 storage
# and accumulation), at twice TF32's tensor-core rate.
MATMUL_PRECISIONS = (None, "bfloat16", "tensorfloat32", "float32", "BF16_BF16_F32")


def check_matmul_precision(config, where: str = "config") -> None:
    value = config.get("matmul_precision")
    if value not in MATMUL_PRECISIONS:
        raise ValueError(f"{where}.matmul_precision = {value!r}: one of {MATMUL_PRECISIONS}")


def matmul_precision_scope(config):
    # Read when the chunk is traced: the config is a static jit argument, so each precision
    # compiles its own program.
    value = config.get("matmul_precision")
    return jax.default_matmul_precision(value) if value else contextlib.nullcontext()


def _chunk(update_fn, config, state, transitions, num_updates, unroll=1, mesh=None):
    with matmul_precision_scope(config):
        return _chunk_scans(update_fn, config, state, transitions, num_updates, unroll, mesh)


def _chunk_scans(update_fn, config, state, transitions, num_updates, unroll, mesh):
    def draw(s):
        rng, k_batch = jax.random.split(s.rng)
        batch = od.sample(transitions, k_batch, config.batch_size)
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

        state, metrics = jax.lax.scan(block_body, state, None, length=num_updates // size,
                                      unroll=unroll)
    else:
        state, metrics = jax.lax.scan(body, state, None, length=num_updates, unroll=unroll)
    # nanmean: an update marks a metric it did not measure (e.g. TD3's delayed actor) with NaN.
    # Extremes stay extremes: a chunk's `_max` is its largest, `_min` its smallest.
    return state, {k: reduce_metric(k)(m, axis=0) for k, m in metrics.items()}


_train_chunk = jax.jit(_chunk, static_argnums=(0, 1, 4, 5))


@functools.cache
def _sharded_train_chunk(mesh):
    # One jit object per mesh (equal meshes hash alike), so chunks hit its compile cache.
    rep = sharding.replicated(mesh)
    return jax.jit(functools.partial(_chunk, mesh=mesh), static_argnums=(0, 1, 4, 5),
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


def fit_to_learner(config, data: od.Transitions) -> od.Transitions:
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
    mc = (od.discounted_returns(data.rewards, data.terminated, data.truncated, float(config.gamma))
          if returns else None)
    return data.replace(mc_returns=mc)


def compile_chunk(algo, config, obs_dim: int, act_dim: int, num_transitions: int,
                  num_updates: int, unroll: int = 1) -> None:
    """Compile the program of a `num_updates` chunk that `run` will call (one device), from
    shapes alone, before the dataset exists on the device. XLA compiles outside the GIL, so a
    thread can do it while the dataset loads; `run`'s first chunk then finds it compiled."""
    _, module = _resolve(algo)
    config = _freeze(config)
    check_matmul_precision(config)

    def f32(*shape):
        return jax.ShapeDtypeStruct(shape, jnp.float32)

    n = int(num_transitions)
    critic_obs, returns = _learner_fields(config)
    data = od.Transitions(observations=f32(n, obs_dim), actions=f32(n, act_dim), rewards=f32(n),
                          next_observations=f32(n, obs_dim), terminated=f32(n), truncated=f32(n),
                          critic_observations=f32(n, obs_dim) if critic_obs else None,
                          next_critic_observations=f32(n, obs_dim) if critic_obs else None,
                          mc_returns=f32(n) if returns else None)
    state = jax.eval_shape(
        lambda low, high: module.init(config, jax.random.PRNGKey(0), obs_dim, act_dim, None,
                                      low, high),
        f32(act_dim), f32(act_dim))
    _train_chunk.lower(module.update, config, state, data, int(num_updates), int(unroll)).compile()


def train_chunk(update_fn, config, state, transitions: od.Transitions, num_updates: int,
                mesh=None, unroll: int = 1):
    """`num_updates` calls of `update_fn(config, state, batch)` with batches drawn from
    `transitions` (already normalised) using the key in `state.rng`.

    With `mesh` (`dockjax.sharding.data_mesh`), state and table are replicated over it
    (`place`, a no-op when they already are) and each minibatch split over 'data';
    `config.batch_size` must be divisible by the device count. `unroll` is `lax.scan`'s: scan
    steps per loop iteration (fewer loop trips on the device; the same numbers, a longer compile).

    Returns (state, metrics averaged over the chunk).
    """
    config = _freeze(config)
    if not (isinstance(unroll, int) and unroll >= 1):
        raise ValueError(f"unroll = {unroll!r}: an integer >= 1")
    check_matmul_precision(config)
    if mesh is None:
        return _train_chunk(update_fn, config, state, transitions, int(num_updates), int(unroll))
    sharding.check_divisible(int(config.batch_size), mesh)
    return _sharded_train_chunk(mesh)(update_fn, config, place(state, mesh),
                                      place(transitions, mesh), int(num_updates), int(unroll))


# --------------------------------------------------------------------------------------------
# Checkpointing


def _key_name(k) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def flatten_with_names(tree) -> dict[str, object]:
    """Pytree -> {'a/b/c': leaf}; the names identify leaves in error messages and on disk."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {"/".join(_key_name(k) for k in path): leaf for path, leaf in leaves}


def _config_json(config) -> dict:
    return json.loads(json.dumps(config.to_dict()))


def _flat_dict(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _diff_config(saved: dict, current: dict) -> list[str]:
    a, b = _flat_dict(saved), _flat_dict(current)
    msgs = []
    for k in sorted(set(a) | set(b)):
        if k not in a:
            msgs.append(f"config field {k!r} not in checkpoint (current {b[k]!r})")
        elif k not in b:
            msgs.append(f"config field {k!r} missing from current config (checkpoint {a[k]!r})")
        elif a[k] != b[k]:
            msgs.append(f"config field {k!r}: checkpoint {a[k]!r} != current {b[k]!r}")
    return msgs


def _array_tree(state, normalizer: Normalizer) -> dict[str, np.ndarray]:
    named = flatten_with_names({"state": state, "normalizer": normalizer})
    return {k: np.asarray(v) for k, v in named.items()}


def checkpoint_manager(workdir: str, max_to_keep: int = 3) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.join(os.path.abspath(workdir), "checkpoints"),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        item_names=("arrays", "meta"),
    )


def save_checkpoint(mngr, algo: str, config, state, normalizer: Normalizer, seed: int) -> int:
    step = int(state.step)
    arrays = _array_tree(state, normalizer)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "algo": algo,
        "seed": int(seed),
        "step": step,
        "config": _config_json(config),
        "normalizer_eps": float(normalizer.eps),
        "leaves": {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()},
    }
    mngr.save(
        step,
        args=ocp.args.Composite(arrays=ocp.args.StandardSave(arrays), meta=ocp.args.JsonSave(meta)),
    )
    return step


def _meta_problems(meta: dict, algo: str, config, normalizer: Normalizer, seed: int) -> list[str]:
    problems = []
    if meta.get("format") != CHECKPOINT_FORMAT:
        problems.append(f"format: checkpoint {meta.get('format')!r} != {CHECKPOINT_FORMAT}")
    if meta.get("algo") != algo:
        problems.append(f"algo: checkpoint {meta.get('algo')!r} != current {algo!r}")
    if meta.get("seed") != int(seed):
        problems.append(f"seed: checkpoint {meta.get('seed')!r} != current {int(seed)!r}")
    problems += _diff_config(meta.get("config", {}), _config_json(config))
    if meta.get("normalizer_eps") != float(normalizer.eps):
        problems.append(
            f"normalizer.eps: checkpoint {meta.get('normalizer_eps')!r} != current "
            f"{normalizer.eps!r}"
        )
    return problems


def _mismatch(mngr, step, problems):
    return ValueError(
        f"checkpoint at step {step} in {mngr.directory} does not match this run: "
        + "; ".join(problems)
    )


def _read_meta(mngr, step):
    return mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta


def check_checkpoint(mngr, algo: str, config, normalizer: Normalizer, seed: int, step=None):
    """Cheap pre-flight check (no arrays read): algorithm, seed, config fields, normaliser eps."""
    step = mngr.latest_step() if step is None else step
    problems = _meta_problems(_read_meta(mngr, step), algo, config, normalizer, seed)
    if problems:
        raise _mismatch(mngr, step, problems)


def restore_checkpoint(
    mngr, algo: str, config, template_state, normalizer: Normalizer, seed: int, step=None
):
    """Restore into the structure of `template_state`, refusing anything that does not match
    the current run: algorithm, seed, config fields, leaf shapes/dtypes, normaliser."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {mngr.directory}")
    meta = _read_meta(mngr, step)
    problems = _meta_problems(meta, algo, config, normalizer, seed)
    template = _array_tree(template_state, normalizer)
    saved_leaves = meta.get("leaves", {})
    for k in sorted(set(template) | set(saved_leaves)):
        if k not in saved_leaves:
            problems.append(f"leaf {k!r} missing from checkpoint")
        elif k not in template:
            problems.append(f"checkpoint leaf {k!r} not in current state")
        else:
            shape, dtype = saved_leaves[k]
            cur = template[k]
            if tuple(shape) != cur.shape or dtype != str(cur.dtype):
                problems.append(
                    f"leaf {k!r}: checkpoint shape {tuple(shape)} {dtype} != current "
                    f"{cur.shape} {cur.dtype}"
                )
    if problems:
        raise _mismatch(mngr, step, problems)

    arrays = mngr.restore(
        step, args=ocp.args.Composite(arrays=ocp.args.StandardRestore(template))
    ).arrays
    for k in template:
        if k.startswith("normalizer/") and not np.array_equal(arrays[k], template[k]):
            raise ValueError(
                f"checkpoint at step {step}: {k.replace('/', '.')} differs from the current "
                "normaliser (the data or its statistics changed)"
            )
    names = list(flatten_with_names(template_state))
    treedef = jax.tree_util.tree_structure(template_state)
    leaves = [jnp.asarray(arrays[f"state/{k}"]) for k in names]
    return jax.tree_util.tree_unflatten(treedef, leaves)


# --------------------------------------------------------------------------------------------
# Logging


def _open_tensorboard(logdir: str):
    """TensorBoard is optional: use whichever writer imports, else log JSON lines only."""
    try:
        from tensorboardX import SummaryWriter

        w = SummaryWriter(logdir)
        return lambda tag, v, step: w.add_scalar(tag, v, step), w.close
    except Exception:
        pass
    try:
        from flax.metrics import tensorboard

        w = tensorboard.SummaryWriter(logdir)
        return lambda tag, v, step: w.scalar(tag, v, step), w.close
    except Exception:
        return None, None


def _json_value(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _truncate_metrics(path: str, step: int) -> None:
    """Drop records a killed run wrote after its last checkpoint; they will be recomputed."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = [ln for ln in f if ln.strip()]
    kept = [ln for ln in lines if json.loads(ln).get("step", 0) <= step]
    if len(kept) != len(lines):
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(kept)
        os.replace(tmp, path)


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


def overlapped_chunks(run_chunk: Callable, state, step: int, total: int, chunk: int,
                      evaluates: Callable):
    """Chunks of up to `chunk` steps from `step` to `total`: `run_chunk(state, n)` queues one
    and returns (state, metrics). Yields (state, host metrics, n, step after it, seconds,
    evaluates(step)) per chunk.

    Chunk k+1 is queued before chunk k's metrics are read, so the device works through the
    caller's logging and checkpointing (the same states either way: chunk k+1 starts from
    chunk k's output). Not after a chunk where `evaluates(step)`: the evaluation's device work
    would queue behind chunk k+1 and be counted in its seconds, so the next chunk is queued
    only when the caller asks for it, after the evaluation.

    On an H200 (2026-12-15) queueing from the caller's thread did not overlap: each chunk's
    seconds were the next one's, the last chunk's near zero. Either the call of a looped
    program returned only when it was nearly done (XLA's GPU while loops can wait on the host),
    or a read issued after chunk k+1 was queued waited for it; which, was not measured. So
    chunks after the first are queued from a worker thread, which covers the first, and chunk
    k's metrics start their copy to the host before chunk k+1 is queued, which covers the
    second (on an H100, 2026-12-15, the fine-tune's chunks then each logged their own time).
    The first chunk, which compiles, runs in the caller's thread, under its JAX settings
    (jax.log_compiles and the like are per thread)."""
    pool = concurrent.futures.ThreadPoolExecutor(1)

    def queue(state, step, in_worker):
        if step >= total:
            return None
        n = min(chunk, total - step)
        if in_worker:
            return pool.submit(run_chunk, state, n), n
        done = concurrent.futures.Future()
        done.set_result(run_chunk(state, n))
        return done, n

    try:
        t_prev = time.perf_counter()
        pending = queue(state, step, False)
        while pending is not None:
            future, n = pending
            state, metrics = future.result()
            for x in jax.tree.leaves(metrics):
                if isinstance(x, jax.Array):
                    x.copy_to_host_async()
            step += n
            evaluate = bool(evaluates(step))
            pending = None if evaluate else queue(state, step, True)
            metrics = jax.device_get(metrics)
            t_now = time.perf_counter()
            seconds, t_prev = t_now - t_prev, t_now
            yield state, metrics, n, step, seconds, evaluate
            if evaluate:
                t_prev = time.perf_counter()
                pending = queue(state, step, True)
    finally:
        # A caller that stops early (an exception, a kill) leaves at most one chunk running.
        pool.shutdown(wait=True, cancel_futures=True)


# The metrics a progress line shows; metrics.jsonl and TensorBoard keep them all.
_SHOWN = ("critic_loss", "value_loss", "actor_loss", "bc_mse", "lambda", "q_mean", "mc_mean",
          "q_calibration", "q_abs_max", "adv_std", "weight_std", "eval/success")


def _bounds_in_units(state):
    if not hasattr(state, "value_low"):
        return None
    return float(state.value_low), float(state.value_high)


def value_diagnostics(record: dict, bounds) -> dict:
    """From a chunk's metrics: the critic's calibration, (mean Q on the data - mean Monte-Carlo
    return) / mean |return|; its largest |Q|; and whether Q left the bounds of any return."""
    out = {}
    if record.get("q_max") is not None and record.get("q_min") is not None:
        out["q_abs_max"] = max(abs(record["q_max"]), abs(record["q_min"]))
        if bounds is not None:
            out["q_out_of_bounds"] = float(record["q_max"] > bounds[1] or record["q_min"] < bounds[0])
    if record.get("mc_abs_mean") and record.get("q_mean") is not None:
        out["q_calibration"] = (record["q_mean"] - record["mc_mean"]) / record["mc_abs_mean"]
    return out


def write_record(metrics_path: str, scalar, prefix: str, record: dict) -> None:
    """One JSON line, and each scalar to TensorBoard when a writer is open."""
    with open(metrics_path, "a") as f:
        f.write(json.dumps(record) + "\n")
    if scalar is not None:
        for k, v in record.items():
            if k != "step" and v is not None:
                scalar(f"{prefix}/{k}", v, record["step"])


def run(
    algo,
    config,
    transitions: od.Transitions,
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
    unroll: int = 1,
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
    device count. `unroll` goes to `train_chunk`. The critics' own (clean) observations, when
    `transitions` holds them, are normalised with `critic_normalizer`; `bounds` are the (low,
    high) of any discounted return in raw reward units (the critics' target clip). Returns the
    final TrainState.
    """
    name, module = _resolve(algo)
    config = _freeze(config)
    chunk_updates = int(chunk_updates)
    if chunk_updates <= 0:
        raise ValueError("chunk_updates must be positive")
    data = (transitions if data_normalized
            else od.normalize(transitions, normalizer, critic_normalizer))
    data = fit_to_learner(config, data)
    data = jax.device_put(data) if mesh is None else place(data, mesh)
    od.check(data, obs_dim=normalizer.obs_dim, act_dim=normalizer.act_dim)
    low, high = action_range(data.actions)

    os.makedirs(workdir, exist_ok=True)
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    mngr = checkpoint_manager(workdir, max_to_keep)
    scalar, close_tb = None, None
    try:
        resuming = mngr.latest_step() is not None
        if resuming:  # fail fast, before building (and compiling) anything
            check_checkpoint(mngr, name, config, normalizer, seed)
        state = module.init(
            config, jax.random.PRNGKey(seed), data.obs_dim, data.act_dim, normalizer, low, high,
            bounds
        )
        scalar, close_tb = _open_tensorboard(os.path.join(workdir, "tb"))
        if resuming:
            state = restore_checkpoint(mngr, name, config, state, normalizer, seed)
            print_fn(f"[{name}] resuming from update {int(state.step)} of {total_updates} "
                     f"({workdir})")
        else:
            print_fn(f"[{name}] no checkpoint yet in {workdir}, starting fresh")
        if mesh is not None:
            sharding.check_divisible(int(config.batch_size), mesh)
            state = place(state, mesh)
        step = int(state.step)
        _truncate_metrics(metrics_path, step)
        bounds_in_units = _bounds_in_units(state)

        rate, chunks_run = None, 0
        def run_chunk(state, n):
            return train_chunk(module.update, config, state, data, n, mesh, unroll)

        def evaluates(step):
            due = math.ceil(step / chunk_updates) % eval_every == 0 or step >= total_updates
            return eval_fn is not None and due

        chunks = overlapped_chunks(run_chunk, state, step, total_updates, chunk_updates, evaluates)
        for state, metrics, n, step, dt, evaluate in chunks:
            chunk_idx = math.ceil(step / chunk_updates)
            last = step >= total_updates
            chunk_rate = n / max(dt, 1e-9)
            chunks_run += 1
            rate = progress.update_rate(rate, chunk_rate, chunks_run)

            record = {"step": step, **{k: _json_value(v) for k, v in metrics.items()}}
            record.update(value_diagnostics(record, bounds_in_units))
            record["updates_per_s"] = chunk_rate
            if evaluate:
                t_eval = time.perf_counter()
                record["eval/success"] = float(eval_fn(state.actor_params, normalizer))
                # The learner's own wall clock is the run's less these seconds.
                record["eval/seconds"] = time.perf_counter() - t_eval
            write_record(metrics_path, scalar, name, record)

            if chunk_idx % log_every == 0 or last:
                left = None if rate is None else (total_updates - step) / rate
                shown = " ".join(f"{k}={v:.4g}" for k, v in record.items()
                                 if k in _SHOWN and v is not None)
                print_fn(
                    f"[{name}] {progress.bar(step, total_updates)} {step}/{total_updates} "
                    f"{chunk_rate:.0f} upd/s ETA {progress.eta(left)} {shown}"
                )
            if record.get("q_out_of_bounds"):
                print_fn(f"[{name}] warning: the critic left its bounds at update {step}: Q in "
                         f"[{record['q_min']:.4g}, {record['q_max']:.4g}], returns in "
                         f"[{bounds_in_units[0]:.4g}, {bounds_in_units[1]:.4g}]")
            if chunk_idx % checkpoint_every == 0 or last:
                save_checkpoint(mngr, name, config, state, normalizer, seed)
        if int(state.step) != step:  # the host counted chunks without reading the device
            raise RuntimeError(f"state.step {int(state.step)} != {step} counted on the host")
    finally:
        mngr.wait_until_finished()
        mngr.close()
        if close_tb is not None:
            close_tb()
    return state
