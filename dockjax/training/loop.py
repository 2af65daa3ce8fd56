"""The resumable host loop every learner runs: chunks of jitted work queued ahead of the
host's logging and checkpointing (`overlapped_chunks`), each chunk's records written to its
runs' folders (`RunFiles`), progress lines, and checkpoints on a cadence (`run_chunks`).

A chunk's state may hold several runs side by side (PPO's vmapped runs): the caller says how
a chunk's metrics become one record per run and how the state becomes one state per run."""

from __future__ import annotations

import concurrent.futures
import contextlib
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence

import jax

from dockjax import progress
from dockjax.normalization import Normalizer
from dockjax.training import checkpoint, records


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

    On a GPU, queueing from the caller's thread did not overlap: each chunk's seconds were the
    next one's, the last chunk's near zero (a looped program's call can return only when it is
    nearly done, and a read issued after chunk k+1 is queued can wait for it). So chunks after
    the first are queued from a worker thread, and chunk k's metrics start their copy to the
    host before chunk k+1 is queued; then each chunk logs its own time.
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


class RunFiles:
    """One run's folder: orbax checkpoints (of `algo`, `config`, `normalizer` and `seed`, which
    a checkpoint must match), metrics.jsonl and TensorBoard under `tb/`. `tag` starts its lines."""

    def __init__(self, workdir: str, algo: str, config, normalizer: Normalizer, seed: int,
                 tag: str, max_to_keep: int = 3):
        os.makedirs(workdir, exist_ok=True)
        self.workdir, self.algo, self.config = workdir, algo, config
        self.normalizer, self.seed, self.tag = normalizer, int(seed), tag
        self.metrics_path = os.path.join(workdir, "metrics.jsonl")
        self.mngr = checkpoint.checkpoint_manager(workdir, max_to_keep)
        self._scalar = self._close_tb = None

    def check(self) -> bool:
        """Whether the run resumes; a checkpoint of another run is refused here, from its
        metadata alone, before anything is built or compiled."""
        if self.mngr.latest_step() is None:
            return False
        checkpoint.check_checkpoint(self.mngr, self.algo, self.config, self.normalizer, self.seed)
        return True

    def resume(self, fresh, total: int, unit: str, print_fn: Callable,
               view: Callable = lambda s: s, unview: Callable = lambda v, fresh: v):
        """The latest checkpoint restored into `fresh`'s structure, or `fresh` itself; opens
        the records at the state's step (dropping a killed run's records past it). `view` is
        what a state keeps on disk, `unview(view, fresh)` the state again."""
        if self.mngr.latest_step() is None:
            state = fresh
            print_fn(f"{self.tag} no checkpoint yet in {self.workdir}, starting fresh")
        else:
            saved = checkpoint.restore_checkpoint(self.mngr, self.algo, self.config, view(fresh),
                                                  self.normalizer, self.seed)
            state = unview(saved, fresh)
            print_fn(f"{self.tag} resuming from {unit} {int(state.step)} of {total} "
                     f"({self.workdir})")
        records.truncate_metrics(self.metrics_path, int(state.step))
        if self._scalar is None:
            self._scalar, self._close_tb = records.open_tensorboard(
                os.path.join(self.workdir, "tb"))
        return state

    def write(self, record: dict) -> None:
        records.write_record(self.metrics_path, self._scalar, self.algo, record)

    def save(self, state) -> None:
        checkpoint.save_checkpoint(self.mngr, self.algo, self.config, state, self.normalizer,
                                   self.seed)

    def close(self) -> None:
        try:
            self.mngr.wait_until_finished()
        finally:
            self.mngr.close()
            if self._close_tb is not None:
                self._close_tb()


@contextlib.contextmanager
def opened(make: Callable[[], Iterable[RunFiles]]):
    """The runs' files, closed (checkpoints flushed) however the block ends; those opened
    before one fails to open, too, when `make` yields them one by one."""
    files: list[RunFiles] = []
    try:
        for f in make():
            files.append(f)
        yield files
    finally:
        _close_all(files)


def _close_all(files: list[RunFiles]) -> None:
    """Close every run's files, each even when one before it fails; the first failure then
    goes on (a failed save surfaces here)."""
    error = None
    for f in files:
        try:
            f.close()
        except Exception as e:  # noqa: BLE001 - re-raised below, after the others are closed
            error = error or e
    if error is not None:
        raise error


def run_chunks(run_chunk: Callable, state, step: int, total: int, chunk: int,
               runs: Sequence[RunFiles], to_records: Callable, line: Callable,
               to_saved: Callable, print_fn: Callable = print, units_per_step: float = 1.0,
               log_every: int = 1, checkpoint_every: int = 1, evaluates: Callable | None = None):
    """Chunks of up to `chunk` steps from `step` to `total` (`run_chunk(state, n) -> (state,
    metrics)`, queued ahead by `overlapped_chunks`) -> the final state.

    After each chunk: `to_records(state, metrics, step, chunk_rate, evaluate)` gives one
    record per run in `runs`, each written to its run's files; every `log_every`-th chunk
    `line(j, record, seconds_left)` is printed for each (j: the run's place in `runs`); every
    `checkpoint_every`-th chunk `to_saved(state)` (one state per run) is checkpointed. The
    last chunk is always logged and checkpointed. `evaluates(step)` says which chunks the
    caller evaluates in `to_records` (so that no queued chunk runs beside the evaluation).
    Rates count `units_per_step` units (e.g. env steps) per step of `step`. Each record gets
    `wall_seconds`, this process's seconds since the call: with the chunks' own seconds they
    show where a run's time went."""
    rate, chunks_run, t_start = None, 0, time.perf_counter()
    evaluates = evaluates or (lambda _: False)
    chunks = overlapped_chunks(run_chunk, state, step, total, chunk, evaluates)
    for state, metrics, n, step, dt, evaluate in chunks:  # noqa: B020 (the loop's own state)
        chunk_idx, last = math.ceil(step / chunk), step >= total
        chunk_rate = n * units_per_step / max(dt, 1e-9)
        chunks_run += 1
        rate = progress.update_rate(rate, chunk_rate, chunks_run)
        left = None if rate is None else (total - step) * units_per_step / rate
        logs, saves = chunk_idx % log_every == 0 or last, chunk_idx % checkpoint_every == 0 or last
        saved = to_saved(state) if saves else [None] * len(runs)
        # Run by run, each one's record, line and checkpoint: a kill between two runs leaves
        # each with the records of its own checkpoint and beyond, which its resume truncates.
        recs = to_records(state, metrics, step, chunk_rate, evaluate)
        for record in recs:
            record["wall_seconds"] = time.perf_counter() - t_start
        for j, (run, record, ckpt) in enumerate(zip(runs, recs, saved, strict=True)):
            run.write(record)
            if logs:
                print_fn(line(j, record, left))
            if saves:
                run.save(ckpt)
    return state
