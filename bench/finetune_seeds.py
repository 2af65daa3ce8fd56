"""Fine-tunes of several training seeds side by side from one offline actor: their wall time
against one run's, and each run's mean actor over its rounds.

The pipeline's fine-tune (`configs/pipeline.py`'s `finetune`: Table 3's PPO with its pull
back to the starting actor and faster critic, noisy observations, chunks of
`finetune.chunk_rounds`; `--set anchor_coef=0.0,critic_lr=2e-6` for Table 3's) from `--init`,
one run per seed of `--seeds`, in one vmapped program (`ppo.train`, as the pipeline trains
the seeds of `configs/seeds.py`). Every `--keep-every` chunks, and at the end, each run's mean
actor is kept. After training, the starting actor and every kept one fly the same `--episodes`
noisy episodes in one program (`evaluate.sweep_actors`), so each row differs from the start
only by its training.

    python bench/finetune_seeds.py [--seeds 0,1,2,3,4] [--keep-every 2] [--episodes 1000]
        [--init policies/td3bc.npz] [--set anchor_coef=0.006] [--env fail_penalty=-10.0]
        [--workdir DIR] [--json OUT]

The training time includes the chunk program's compile, as a pipeline run's does: run once with
`--seeds 0` and once with five seeds for the side-by-side cost. The workdir (a fresh temporary
folder by default) holds each run's `metrics.jsonl` (training success, entropy, KL, critic
explained variance per chunk) and its final policy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import jax
import numpy as np

# configs/ is a folder of the checkout, not of the installed package.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from configs import pipeline as pipeline_config  # noqa: E402
from dockjax import evaluate  # noqa: E402
from dockjax.agents import ppo  # noqa: E402
from dockjax.policy import load_policy  # noqa: E402
from dockjax.sim import DockingEnv, parse_overrides  # noqa: E402


def _args(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated training seeds")
    ap.add_argument("--keep-every", type=int, default=2, help="chunks between kept actors")
    ap.add_argument("--episodes", type=int, default=1000, help="noisy episodes per actor")
    ap.add_argument("--init", default="policies/td3bc.npz", help="the offline policy to start from")
    ap.add_argument("--set", default="", help="PPO overrides, e.g. critic_lr=1e-4,update_epochs=4")
    ap.add_argument("--env", default="", help="env overrides, e.g. fail_penalty=-10.0")
    ap.add_argument("--workdir", default=None, help="default: a fresh temporary folder")
    ap.add_argument("--json", default=None)
    return ap.parse_args(argv)


def _setup(args):
    """(ppo config, chunk rounds, noisy env), every override checked before any compile."""
    config = pipeline_config.get_config()
    cfg = config.finetune.ppo
    cfg.update(parse_overrides(args.set, ppo.default_config(), "ppo"))
    ppo.validate(cfg)
    config.env.update(parse_overrides(args.env))
    env = DockingEnv(config.env).variant(noise=bool(config.finetune.noise))
    ppo.load_init_policy(args.init, env)  # a bad file fails here
    return cfg, int(config.finetune.chunk_rounds), env


def _kept_rounds(total: int, chunk: int, every: int) -> list[int]:
    """The rounds after which `ppo.train` calls its eval_fn: every `every` chunks, and the last."""
    rounds, done = [], 0
    while done < total:
        done = min(done + chunk, total)
        if -(-done // chunk) % every == 0 or done == total:
            rounds.append(done)
    return rounds


def _train(args, cfg, chunk: int, env, seeds: list[int], workdir: str):
    """-> (seconds, kept actors indexed [kept round][run])."""
    kept = []

    def keep(actor_params, normalizer):
        # ppo.train's eval_fn: the actors fly later, all in one call, so it has no success
        # rate to log yet.
        kept.append((actor_params, normalizer))
        return None

    runs = [ppo.Run(os.path.join(workdir, f"seed_{s}"), name=f"seed {s}", seed=s,
                    init_policy=args.init) for s in seeds]
    t0 = time.perf_counter()
    ppo.train(cfg, env, runs, chunk_rounds=chunk, eval_fn=keep, eval_every=args.keep_every,
              print_fn=lambda m: print(m, flush=True))
    seconds = time.perf_counter() - t0
    k = len(seeds)
    return seconds, [kept[i:i + k] for i in range(0, len(kept), k)]


def _print(args, card, seeds, rounds, start, table, seconds, cfg):
    print(f"\ncard: {card}; {len(seeds)} fine-tune(s) of {cfg.rounds} rounds side by side from "
          f"{args.init}: {seconds:.1f} s with the compile"
          + (f"; ppo {args.set}" if args.set else "") + (f"; env {args.env}" if args.env else ""))
    print(f"success over {args.episodes} noisy episodes (mean action) / mean steps of the docked; "
          f"the starting actor: {start['success_rate']:.1%} / {start['mean_steps'] or 0:.0f}\n")
    print("| seed | " + " | ".join(f"round {r}" for r in rounds) + " | last's failures |")
    print("|---|" + "---:|" * len(rounds) + "---|")
    for s in seeds:
        rows = table[s]
        cells = [f"{r['success_rate']:.1%} / {r['mean_steps'] or 0:.0f}" for r in rows]
        fails = ", ".join(f"{k} {v}" for k, v in rows[-1]["failures"].items() if v)
        print(f"| {s} | " + " | ".join(cells) + f" | {fails} |")
    best = [max(table[s], key=lambda r: r["success_rate"]) for s in seeds]
    last = np.array([table[s][-1]["success_rate"] for s in seeds])
    print(f"\nlast round: mean {last.mean():.1%}, min {last.min():.1%}, max {last.max():.1%}; "
          "best kept: " + ", ".join(f"seed {s} {b['success_rate']:.1%} at round {b['round']}"
                                    for s, b in zip(seeds, best, strict=True)))


def main(argv=None) -> None:
    args = _args(argv)
    seeds = [int(x) for x in args.seeds.split(",")]
    cfg, chunk, env = _setup(args)
    card = jax.devices()[0].device_kind
    print(f"device: {jax.default_backend()} {card}")
    workdir = args.workdir or tempfile.mkdtemp(prefix="finetune_seeds_")
    seconds, kept = _train(args, cfg, chunk, env, seeds, workdir)
    rounds = _kept_rounds(int(cfg.rounds), chunk, args.keep_every)
    if len(rounds) != len(kept):
        raise RuntimeError(f"kept {len(kept)} actors per run, expected rounds {rounds}")
    start = load_policy(args.init, obs_dim=env.observation_size, act_dim=env.action_size)[:2]
    actors = [start] + [a for group in kept for a in group]
    t0 = time.perf_counter()
    res = [r[0] for r in evaluate.sweep_actors(env, actors, [evaluate.condition(1.0)],
                                               args.episodes, seed=1000, log=print)]
    eval_s = time.perf_counter() - t0
    table = {s: [{"round": r, **res[1 + i * len(seeds) + j]} for i, r in enumerate(rounds)]
             for j, s in enumerate(seeds)}
    print(f"{len(actors)} actors x {args.episodes} episodes flown in {eval_s:.1f} s; runs in {workdir}")
    _print(args, card, seeds, rounds, res[0], table, seconds, cfg)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"card": card, "train_s": seconds, "eval_s": eval_s, "start": res[0],
                       "seeds": {str(s): v for s, v in table.items()}, "set": args.set,
                       "env": args.env}, f, indent=2)


if __name__ == "__main__":
    main()
