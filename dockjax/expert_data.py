"""Generate the offline dataset: N complete expert episodes (successes and failures alike),
rolled out in jitted batches on the device and streamed to disk in Minari's format.

    python -m dockjax.expert_data --out=DIR [--episodes=5000] [--chunk=1000] [--seed=0] [--noise]

Episode i's reset key is `PRNGKey(seeds[i])`, and the expert is deterministic, so one seed
reproduces one episode exactly.
"""

from __future__ import annotations

import collections
import concurrent.futures
import functools
import json
import os
import sys
import time

import jax
import numpy as np

from dockjax import data, expert, rollout, sharding
from dockjax import progress as progress_lib
from dockjax.errors import ArgumentParser, InputError, run_main
from dockjax.progress import bar, eta
from dockjax.sim import DockingEnv


def episode_seeds(seed: int, episodes: int) -> np.ndarray:
    """Distinct per-episode seeds (int64, < 2^31 so that jax's int32 keys hold them)."""
    rng = np.random.default_rng(seed)
    return rng.choice(2**31 - 1, size=episodes, replace=False).astype(np.int64)


def make_collect(env: DockingEnv, expert_config=None, noise_scale: float | None = None, mesh=None):
    """A jitted fn(seeds (B,)) -> (final carry, Trajectory) of complete expert episodes.

    With a `mesh` (dockjax.sharding.data_mesh), the episodes are split over its 'data' axis
    (carry on its axis 0, the time-major trajectory on its axis 1); B must then be a multiple
    of the device count (`sharding.pad_to_multiple`), as `generate` already keeps one shape.
    """
    params, start = _start(env, expert_config, noise_scale)
    steps = int(env.config.max_steps)
    roll = functools.partial(rollout.rollout, env, expert.policy)

    def collect(seeds):
        states, carry, key = start(seeds)
        _, carry, traj = roll(params, carry, states, key, steps, True)
        return carry, traj

    if mesh is None:
        return jax.jit(collect)
    out_shardings = (sharding.batch_sharding(mesh, 0), sharding.batch_sharding(mesh, 1))
    return sharding.sharded_jit(collect, mesh, batch_argnums=(0,), out_shardings=out_shardings)


def _start(env: DockingEnv, expert_config, noise_scale):
    """The expert's params and fn(seeds (B,)) -> (env states, expert carry, rollout key) of
    fresh episodes, episode i from PRNGKey(seeds[i])."""
    params = expert.make_params(expert_config or expert.default_config(), env)
    noise = (1.0 if env.config.noise else 0.0) if noise_scale is None else noise_scale

    def start(seeds):
        keys = jax.vmap(jax.random.PRNGKey)(seeds)
        states = jax.vmap(lambda k: env.reset_with(k, 1.0, noise, 1.0))(keys)
        carry = jax.vmap(expert.init_carry, in_axes=(None, 0))(params, states)
        return states, carry, keys[0]

    return params, start


def make_segments(env: DockingEnv, segments: int, expert_config=None, noise_scale=None):
    """`make_collect`'s episodes in `segments` calls of one program each, for progress lines
    within a chunk: jitted (start(seeds) -> (states, carry, key), advance(states, carry, key)
    -> (states, carry, Trajectory of ceil(max_steps / segments) steps)). The segments chain
    into `make_collect`'s trajectory (the expert draws no random numbers, and an ended
    episode stays frozen), with up to segments - 1 rows past max_steps, all invalid."""
    params, start = _start(env, expert_config, noise_scale)
    length = -(-int(env.config.max_steps) // segments)

    def advance(states, carry, key):
        return rollout.rollout(env, expert.policy, params, carry, states, key, length, True)

    return jax.jit(start), jax.jit(advance)


def sub_chunks(chunks: int, target: int = 8) -> int:
    """Segments of each chunk's rollout: 1 when the run has `target` chunks or more (a line
    per chunk is progress enough), else enough for about `target` lines in all."""
    return 1 if chunks >= target else -(-target // chunks)


def _as_dict(expert_config):
    """An expert config (a ConfigDict, a dict or None) as plain data."""
    return expert_config.to_dict() if hasattr(expert_config, "to_dict") else expert_config


def generation_key(episodes, chunk, seed, expert_config=None, noise_scale=None) -> dict:
    """Everything that decides a generated dataset's contents, as JSON (stored in its metadata)."""
    return json.loads(json.dumps({"episodes": int(episodes), "chunk": int(chunk), "seed": int(seed),
                                  "noise_scale": noise_scale, "expert_config": _as_dict(expert_config)},
                                 default=list))


# The rollout programs made for an env and expert, so that the next dataset of a process (the
# next training seed's) reuses them: `progress.compiled` keeps executables by function.
_ROLLOUTS: collections.OrderedDict = collections.OrderedDict()


def _rollout_programs(env: DockingEnv, segments: int, expert_config, noise_scale):
    """`make_collect` (one segment) or `make_segments`, the same functions for the same env
    (by identity) and the same arguments (by value)."""
    key = (env, segments, json.dumps(_as_dict(expert_config), sort_keys=True, default=list),
           noise_scale)
    if key not in _ROLLOUTS:
        _ROLLOUTS[key] = (make_collect(env, expert_config, noise_scale) if segments == 1
                          else make_segments(env, segments, expert_config, noise_scale))
        while len(_ROLLOUTS) > 4:
            _ROLLOUTS.popitem(last=False)
    _ROLLOUTS.move_to_end(key)
    return _ROLLOUTS[key]


def generate(
    env: DockingEnv,
    out_dir: str,
    episodes: int = 5000,
    chunk: int = 1000,
    seed: int = 0,
    expert_config=None,
    noise_scale: float | None = None,
    progress=print,
    collect=None,
    table: data.DeviceTable | None = None,
    background_writes: bool = False,
) -> dict:
    """Roll out and write `episodes` expert episodes; returns timings and outcome counts.

    Killed part-way, a second call with the same arguments continues after the last chunk
    that was written (the episodes are the same: each one's seed fixes it). `collect` is
    `make_collect(env, expert_config, noise_scale)` already compiled, for a caller that timed
    the compilation apart (bench/expert_data.py); it must be made with these same arguments.
    `table` (a `data.DeviceTable`) gathers each episode as it is encoded, and is sealed with
    the dataset's statistics at the end. With `background_writes` and a table that holds
    every episode (a fresh dataset, not a continued one), the call returns before the HDF5
    files are written: the result's `writer` is the open writer, for the caller to `close()`
    (which waits for the writes) or `abandon()`. A run of few chunks (a CPU's) rolls each one
    out in segments, with a line after each."""
    if episodes < 1 or chunk < 1:
        raise ValueError(f"episodes = {episodes}, chunk = {chunk}: both must be >= 1")
    seeds = episode_seeds(seed, episodes)
    t0 = time.perf_counter()
    roll_s = write_s = 0.0
    # A partial dataset made under another key is started over, not continued.
    key = generation_key(episodes, chunk, seed, expert_config, noise_scale)
    writer = data.DatasetWriter(out_dir, env_config=env.config.to_dict(), overwrite=True,
                                resume_key=key, on_episode=None if table is None else table.add,
                                action_low=np.asarray(env.action_low),
                                action_high=np.asarray(env.action_high))
    try:
        first = writer.episodes_written
        if not np.array_equal(writer.seeds, seeds[:first]):
            raise RuntimeError(f"{out_dir}: the partial dataset's seeds differ from this run's")
        if first:
            progress(f"  expert data: resumed after {first}/{episodes} episodes already written")
        else:
            progress(f"  expert data: no partial dataset in {out_dir} yet, starting fresh")
        background = background_writes and table is not None and first == 0
        starts = list(range(first, episodes, chunk))
        if starts:
            roll = _chunk_roller(env, seeds, chunk, expert_config, noise_scale, collect, progress,
                                 chunks=-(-episodes // chunk))
            roll_s, write_s = _write_chunks(writer, roll, seeds, starts, chunk, t0, progress,
                                            wait=not background)
        if table is not None:
            table.seal(out_dir, writer.stats(), writer.metadata())
        if not background:
            writer.close()
    except BaseException:
        writer.abandon()
        raise
    res = {"episodes": episodes, "successes": writer.successes, "seconds": time.perf_counter() - t0,
           "rollout_wait_seconds": roll_s, "write_seconds": write_s}
    return {**res, "writer": writer} if background else res


def _write_chunks(writer, roll, seeds, starts, chunk, t0, progress,
                  wait: bool = True) -> tuple[float, float]:
    """Roll out the chunks from `starts` (`roll(start)`) and append each to `writer`, the next
    chunk rolling on the device while the host writes this one (or, without `wait`, encodes
    it and queues its writes); (seconds waited for the device, seconds in `append`)."""
    episodes, first = len(seeds), starts[0]
    roll_s = write_s = 0.0
    # The rollout is driven from its own thread: MJX's solver loops make the launching thread
    # wait for the device (XLA reads each while-loop's predicate back), so a call on this
    # thread would not overlap with the writing. XLA releases the GIL while it runs.
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="expert-rollout")
    try:
        pending = pool.submit(roll, starts[0])
        for i, start in enumerate(starts):
            t1 = time.perf_counter()
            on_device = pending.result()
            roll_s += time.perf_counter() - t1
            if i + 1 < len(starts):
                pending = pool.submit(roll, starts[i + 1])
            keep = min(chunk, episodes - start)
            t1 = time.perf_counter()
            # Only this chunk comes to the host; the next one waits on the device.
            traj = jax.tree.map(lambda x, k=keep: np.asarray(x)[:, :k], on_device)
            del on_device
            writer.append(traj, seeds[start : start + keep], wait=wait)
            write_s += time.perf_counter() - t1
            del traj
            done = start + keep
            rate = (done - first) / (time.perf_counter() - t0)
            progress(f"  expert data {bar(done, episodes)} {done}/{episodes} episodes, "
                     f"{rate:.1f} episodes/s, ETA {eta((episodes - done) / rate)}, "
                     f"success so far {writer.successes / done:.1%}")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return roll_s, write_s


def _chunk_roller(env, seeds, chunk, expert_config, noise_scale, collect, progress, chunks):
    """fn(start) -> the Trajectory of the `chunk` episodes from seeds[start], on the device,
    its programs compiled here first (with a line before and after each compile). A run of
    few chunks rolls each in `sub_chunks` segments, with a progress line after each, and
    stops once every episode has ended (the writer keeps each episode's valid prefix only)."""
    steps = int(env.config.max_steps)

    def batch_of(start):
        batch = seeds[start : start + chunk]
        if len(batch) < chunk:  # keep one compiled shape: pad, then drop the padding
            batch = np.concatenate([batch, seeds[: chunk - len(batch)]])
        return np.asarray(batch, np.int32)

    segments = 1 if collect is not None else sub_chunks(chunks)
    example = batch_of(0)
    what = f"the expert's rollout ({chunk} episodes of {steps} steps"
    if segments == 1:
        collect = collect or _rollout_programs(env, 1, expert_config, noise_scale)
        run = progress_lib.compiled(collect, (example,), what + ")", progress)
        return lambda start: jax.block_until_ready(run(batch_of(start))[1])
    start_fn, advance = _rollout_programs(env, segments, expert_config, noise_scale)
    begin = progress_lib.compiled(start_fn, (example,), "the expert's episode starts", progress)
    first = jax.eval_shape(start_fn, example)
    step = progress_lib.compiled(advance, first, f"{what} in {segments} segments)", progress)

    def roll(start):
        states, carry, key = begin(batch_of(start))
        parts = []
        for j in range(segments):
            states, carry, traj = step(states, carry, key)
            parts.append(jax.device_get(traj))
            live = int(np.sum(np.asarray(states.done) == 0))
            progress(f"  expert rollout: chunk {start // chunk + 1}/{chunks}, "
                     f"{min((j + 1) * len(traj.valid), steps)}/{steps} steps, {live} "
                     f"episode{'' if live == 1 else 's'} still flying")
            if not live:  # every episode has ended: the rest would be invalid rows only
                break
        return jax.tree.map(lambda *xs: np.concatenate(xs)[:steps], *parts)

    return roll


def _main(argv) -> int:
    ap = ArgumentParser(prog="python -m dockjax.expert_data", description=__doc__)
    ap.add_argument("--out", required=True, help="dataset folder (a partial one is continued)")
    ap.add_argument("--episodes", type=int, default=5000)
    ap.add_argument("--chunk", type=int, default=1000, help="episodes rolled out per jitted call")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", action="store_true", help="sensor noise on")
    ap.add_argument("--debug", action="store_true", help="show the traceback of an input error too")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.chunk < 1:
        ap.error(f"--episodes={a.episodes} and --chunk={a.chunk} must be >= 1")
    if os.path.exists(a.out) and not os.path.isdir(a.out):
        ap.error(f"--out={a.out}: a file, not a folder; give a folder for the dataset")
    env = DockingEnv()
    try:
        r = generate(env, a.out, a.episodes, min(a.chunk, a.episodes), a.seed,
                     noise_scale=1.0 if a.noise else 0.0)
    except data.DatasetError as e:
        raise InputError(f"{e}\n  the partial dataset in {a.out} cannot be continued: delete it and "
                         "run again") from e
    print(r)
    return 0


def main(argv=None) -> int:
    return run_main("python -m dockjax.expert_data", _main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
