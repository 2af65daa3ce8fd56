"""Expert throughput and the offline dataset: episodes/s of the vectorized expert, the time
to generate and write the 5000-episode dataset, the time until the pipeline's expert stage
hands its table to the learners (the files written in the background) and until those files
are done, its size on disk, the time to load it onto the device, peak host memory, and the
expert's success over 1000 episodes, noise off and on.

    python bench/expert_data.py [--episodes 5000] [--chunk 1000[,2500,...]] [--eval 1000]
        [--no-load] [--out DIR]

A comma list of chunk sizes times each in one run (episode i depends on its seed alone, so
each size writes the same episodes).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time

import jax

from dockjax import data, evaluate, expert_data
from dockjax.sim import DockingEnv


def _du(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def _rss_gb() -> float:
    """Resident set size now (Linux), in GB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


class PeakRss:
    """The host RSS's peak while the block runs, sampled every 20 ms from a thread, and its
    value before: the process's lifetime peak (ru_maxrss) would include compilation."""

    def __enter__(self):
        self.before = self.peak = _rss_gb()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self):
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, _rss_gb())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_gb())


def _generate(env, out: str, episodes: int, chunk: int, res: dict) -> dict:
    """Compile the rollout of `chunk` episodes apart, time one compiled chunk, then generate and
    write `episodes` into `out`; the figures go into `res`."""
    t0 = time.perf_counter()
    collect = expert_data.make_collect(env, noise_scale=0.0)
    jax.block_until_ready(collect(expert_data.episode_seeds(99, chunk).astype("int32"))[1].reward)
    res["compile_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(collect(expert_data.episode_seeds(98, chunk).astype("int32"))[1].reward)
    res["expert_episodes_per_s"] = chunk / (time.perf_counter() - t0)
    res["expert_env_steps_per_s"] = res["expert_episodes_per_s"] * env.config.max_steps
    # The compiled `collect` is passed in, so the timed generation compiles nothing.
    with PeakRss() as rss:
        gen = expert_data.generate(env, out, episodes, chunk, seed=0, noise_scale=0.0,
                                   collect=collect)
    res.update({f"generate_{k}": v for k, v in gen.items()})
    res["disk_gb"] = _du(out) / 1e9
    res["write_rss_before_gb"], res["write_rss_peak_gb"] = rss.before, rss.peak
    _generate_into_table(env, out + "-table", episodes, chunk, collect, res)
    return gen


def _generate_into_table(env, out: str, episodes: int, chunk: int, collect, res: dict) -> None:
    """The pipeline's expert stage: the episodes gathered on the device for the learners (the
    actor's noisy rows and the critics' clean ones) while the files are written in the
    background; seconds until the table is handed over and until the files are done."""
    table = data.DeviceTable(observation="noisy", critic_observation="clean")
    with PeakRss() as rss:
        t0 = time.perf_counter()
        gen = expert_data.generate(env, out, episodes, chunk, seed=0, noise_scale=0.0,
                                   collect=collect, table=table, background_writes=True)
        jax.block_until_ready(table.result(out)[0].observations)
        res["table_ready_s"] = time.perf_counter() - t0
        gen["writer"].close()
        res["files_done_s"] = time.perf_counter() - t0
    res["table_rss_peak_gb"] = rss.peak
    shutil.rmtree(out, ignore_errors=True)


def _chunk_table(args, runs: dict) -> None:
    print("\n| chunk | compile | episodes/s (one chunk) | generate + write "
          f"{args.episodes} episodes | device wait | write | host RSS peak | table handed over, "
          "files in the background | files done | host RSS peak |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for chunk, r in runs.items():
        print(f"| {chunk} | {r['compile_s']:.1f} s | {r['expert_episodes_per_s']:,.0f} | "
              f"{r['generate_seconds']:.1f} s | {r['generate_rollout_wait_seconds']:.1f} s | "
              f"{r['generate_write_seconds']:.1f} s | {r['write_rss_peak_gb']:.2f} GB | "
              f"{r['table_ready_s']:.1f} s | {r['files_done_s']:.1f} s | "
              f"{r['table_rss_peak_gb']:.2f} GB |")


def _load(out: str, res: dict) -> None:
    """Load the dataset in `out` as the offline stage does; its time and host memory into `res`."""
    with PeakRss() as rss:
        t0 = time.perf_counter()
        # What the offline stage loads: the actor's noisy rows and the critics' clean ones.
        ds = data.load_transitions_to_device(out, observation="noisy", critic_observation="clean")
        jax.block_until_ready(ds[0].observations)
        res["load_s"] = time.perf_counter() - t0
    res["steps"] = int(ds[0].observations.shape[0])
    res["load_rss_before_gb"], res["load_rss_peak_gb"] = rss.before, rss.peak


def _print_summary(res: dict, last_chunk: int) -> None:
    r = res["chunks"][last_chunk]
    print(f"\n| measure (chunk {last_chunk}) | value |\n|---|---:|")
    print(f"| dataset on disk | {r['disk_gb']:.2f} GB |")
    if "load_s" in res:
        print(f"| load onto device | {res['load_s']:.1f} s ({res['steps']:,} steps) |")
        before, peak = res["load_rss_before_gb"], res["load_rss_peak_gb"]
        print(f"| host RSS while loading | peak {peak:.2f} GB, {peak - before:+.2f} GB over "
              f"{before:.2f} GB before ({(peak - before) / r['disk_gb']:.2f}x the dataset) |")
    if "expert_noise_on" in res:
        print("\n" + evaluate.format_table([("expert, noise off", res["expert_noise_off"]),
                                             ("expert, noise on", res["expert_noise_on"])]))


def _args():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=5000)
    ap.add_argument("--chunk", default="1000",
                    help="episodes per jitted call; a comma list times each in turn, one run")
    ap.add_argument("--eval", type=int, default=1000, help="expert episodes evaluated; 0: none")
    ap.add_argument("--no-load", action="store_true", help="skip loading the dataset back")
    ap.add_argument("--out", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    try:
        args.chunks = [int(c) for c in args.chunk.split(",")]
    except ValueError:
        ap.error(f"--chunk={args.chunk}: give episode counts, e.g. 1000 or 1000,2500,5000")
    if min(args.chunks) < 1 or args.episodes < 1:
        ap.error(f"--chunk={args.chunk} and --episodes={args.episodes} must be >= 1")
    return args


def main() -> None:
    args = _args()
    card = jax.devices()[0].device_kind
    print(f"device: {jax.default_backend()} {card}")
    env = DockingEnv()
    base = args.out or tempfile.mkdtemp(prefix="dockjax-ds-")
    res = {"card": card, "chunks": {}}

    def save(stage: str, r: dict) -> None:
        # Written after every measure, so a command cut off mid-way keeps what it measured.
        print(f"[{stage}] " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                        for k, v in r.items() if not isinstance(v, dict)),
              flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(res, f, indent=2, default=float)

    for chunk in args.chunks:
        out = base if len(args.chunks) == 1 else os.path.join(base, f"chunk_{chunk}")
        shutil.rmtree(out, ignore_errors=True)  # each chunk size writes its dataset afresh
        r = res["chunks"][chunk] = {}
        _generate(env, out, args.episodes, min(chunk, args.episodes), r)
        save(f"write, chunk {chunk}", r)
    if not args.no_load:
        _load(out, res)
        save("load", res)
    if args.eval > 0:
        t0 = time.perf_counter()
        res["expert_noise_off"], res["expert_noise_on"] = evaluate.sweep(
            env, evaluate.expert_spec(env), [evaluate.condition(0.0), evaluate.condition(1.0)],
            args.eval, seed=1)
        res["eval_s"] = time.perf_counter() - t0
    if not args.out:
        shutil.rmtree(base, ignore_errors=True)
    _chunk_table(args, res["chunks"])
    _print_summary(res, args.chunks[-1])
    save("done", res)


if __name__ == "__main__":
    main()
