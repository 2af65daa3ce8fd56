"""Expert throughput and the offline dataset: episodes/s of the vectorized expert, the time
to generate and write the 5000-episode dataset, its size on disk, the time to load it onto
the device, peak host memory, and the expert's success over 1000 episodes, noise off and on.

    python bench/expert_data.py [--episodes 5000] [--chunk 1000] [--eval 1000] [--out DIR]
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=5000)
    ap.add_argument("--chunk", type=int, default=1000)
    ap.add_argument("--eval", type=int, default=1000)
    ap.add_argument("--out", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    card = jax.devices()[0].device_kind
    print(f"device: {jax.default_backend()} {card}")
    env = DockingEnv()
    out = args.out or tempfile.mkdtemp(prefix="dockjax-ds-")
    res = {"card": card}

    def save(stage: str) -> None:
        # Written after every measure, so a command cut off mid-way keeps what it measured.
        print(f"[{stage}] " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                        for k, v in res.items() if not isinstance(v, dict)),
              flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(res, f, indent=2, default=float)

    # Compile once on a chunk of the real shape, outside the timed generation.
    t0 = time.perf_counter()
    collect = expert_data.make_collect(env, noise_scale=0.0)
    jax.block_until_ready(collect(expert_data.episode_seeds(99, args.chunk).astype("int32"))[1].reward)
    res["compile_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(collect(expert_data.episode_seeds(98, args.chunk).astype("int32"))[1].reward)
    res["expert_episodes_per_s"] = args.chunk / (time.perf_counter() - t0)
    res["expert_env_steps_per_s"] = res["expert_episodes_per_s"] * env.config.max_steps
    save("rollout")
    # The compiled `collect` is passed in, so the timed generation compiles nothing.
    with PeakRss() as rss:
        gen = expert_data.generate(env, out, args.episodes, args.chunk, seed=0, noise_scale=0.0,
                                   collect=collect)
    res.update({f"generate_{k}": v for k, v in gen.items()})
    res["disk_gb"] = _du(out) / 1e9
    res["write_rss_before_gb"], res["write_rss_peak_gb"] = rss.before, rss.peak
    save("write")
    with PeakRss() as rss:
        t0 = time.perf_counter()
        # What the offline stage loads: the actor's noisy rows and the critics' clean ones, streamed.
        ds = data.load_transitions_to_device(out, observation="noisy", critic_observation="clean")
        jax.block_until_ready(ds[0].observations)
        res["load_s"] = time.perf_counter() - t0
    res["steps"] = int(ds[0].observations.shape[0])
    res["load_rss_before_gb"], res["load_rss_peak_gb"] = rss.before, rss.peak
    save("load")
    del ds

    t0 = time.perf_counter()
    spec = evaluate.expert_spec(env)
    off, on = evaluate.sweep(env, spec, [evaluate.condition(0.0), evaluate.condition(1.0)],
                             args.eval, seed=1)
    res["eval_s"] = time.perf_counter() - t0
    res["expert_noise_off"], res["expert_noise_on"] = off, on
    if not args.out:
        shutil.rmtree(out, ignore_errors=True)

    print("\n| measure | value |\n|---|---:|")
    eps = res["expert_episodes_per_s"]
    print(f"| expert episodes/s (batch {args.chunk}, 2000 steps each) | {eps:,.0f} |")
    print(f"| generate + write {args.episodes} episodes | {gen['seconds']:.1f} s "
          f"(device wait {gen['rollout_wait_seconds']:.1f} s, write {gen['write_seconds']:.1f} s) |")
    print(f"| dataset on disk | {res['disk_gb']:.2f} GB, {res['steps']:,} steps |")
    print(f"| load onto device | {res['load_s']:.1f} s |")
    for stage, doing in (("write", "generating and writing"), ("load", "loading")):
        before, peak = res[f"{stage}_rss_before_gb"], res[f"{stage}_rss_peak_gb"]
        print(f"| host RSS while {doing} | peak {peak:.2f} GB, "
              f"{peak - before:+.2f} GB over {before:.2f} GB before "
              f"({(peak - before) / res['disk_gb']:.2f}x the dataset) |")
    print(f"| compile (first chunk) | {res['compile_s']:.1f} s |")
    print("\n" + evaluate.format_table([("expert, noise off", off), ("expert, noise on", on)]))
    save("evaluate")


if __name__ == "__main__":
    main()
