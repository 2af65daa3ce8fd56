"""Offline learners' speed: updates/s at each learner's batch (TD3BC and BC 4096, IQL 1024), the
projected time of a full 1 M-update run, and several seeds trained side by side in one vmapped
program, each on its own table, as the pipeline trains them (the cost of each extra seed). The
data are synthetic, of the dataset's shapes, made on the device: update speed does not depend
on their values.

    python bench/offline.py [--algos td3bc,iql,bc] [--size 10000000] [--chunk 10000] [--seeds 1,4]
                            [--paths block,per-update] [--batch 1024,4096]
                            [--set matmul_precision=tensorfloat32]

`--batch` beside the paper's 4096 tells whether an update is bound by its arithmetic (the rate
falls with the batch) or by the per-kernel cost (it does not). `--set` overrides config fields
of the algorithms timed (a field an algorithm lacks is an error).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import ml_collections

from dockjax.agents import bc, iql, td3bc
from dockjax.agents import offline_train as ot
from dockjax.data import transitions as table
from dockjax.training import side_by_side
from dockjax.training.config import freeze

MODULES = {"td3bc": td3bc, "iql": iql, "bc": bc}


def synthetic(size: int, obs_dim: int = 42, act_dim: int = 8) -> table.Transitions:
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    data = table.Transitions(
        observations=jax.random.normal(k[0], (size, obs_dim)),
        actions=jnp.clip(jax.random.normal(k[1], (size, act_dim)), -3, 3),
        rewards=jax.random.normal(k[2], (size,)),
        next_observations=jax.random.normal(k[3], (size, obs_dim)),
        terminated=jnp.zeros((size,)), truncated=jnp.zeros((size,)))
    # The critics' own (clean) observations, as the pipeline loads them: here the same arrays.
    return data.replace(critic_observations=data.observations,
                        next_critic_observations=data.next_observations)


def _per_update(update):
    # The same update without its `block` attribute: the training chunk then calls it once per
    # update (TD3BC: with its lax.cond), the path before blocks existed.
    return lambda config, state, batch: update(config, state, batch)


def parse_overrides(text: str) -> dict:
    """'a=1,b=true' -> {'a': 1, 'b': True}: ints, floats, true/false, else strings."""
    out = {}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE")
        low = value.lower()
        if low in ("true", "false"):
            out[key] = low == "true"
            continue
        for cast in (int, float):
            try:
                out[key] = cast(value)
                break
            except ValueError:
                pass
        else:
            out[key] = value
    return out


def make_config(name: str, batch: int | None = None, overrides: dict | None = None):
    cfg = MODULES[name].default_config()
    for key, value in {**(overrides or {}), **({"batch_size": batch} if batch else {})}.items():
        *path, leaf = key.split(".")  # a dotted field reaches into a sub-config (critic.layer_norm)
        node = cfg
        for part in path:
            node = node.get(part) if isinstance(node, ml_collections.ConfigDict) else None
        if not isinstance(node, ml_collections.ConfigDict) or leaf not in node:
            raise SystemExit(f"--set {key}: {name}'s config has no such field ({', '.join(sorted(cfg))})")
        node[leaf] = None if value == "none" else value
    return freeze(cfg)


def time_algo(name: str, tr: table.Transitions, chunk: int, reps: int, seeds: int, path: str,
              batch: int | None = None, overrides: dict | None = None) -> dict:
    mod = MODULES[name]
    update = _per_update(mod.update) if path == "per-update" else mod.update
    cfg = make_config(name, batch, overrides)
    tr = ot.fit_to_learner(cfg, tr)  # the table as the learner trains on it (returns added)
    keys = jax.random.split(jax.random.PRNGKey(1), seeds)
    low, high = jnp.min(tr.actions, 0), jnp.max(tr.actions, 0)
    init = lambda k: mod.init(cfg, k, tr.obs_dim, tr.act_dim, action_low=low, action_high=high)  # noqa: E731
    # The pipeline's own programs: one seed's plain chunk (a vmap over one seed ran 2,867
    # updates/s on an H100 against 3,220 for the plain chunk), or the seeds side by side, each
    # sampling its own table (here copies of one, stacked as `offline_train.train` stacks the
    # seeds' datasets). The tables are arguments: closed over, jit would bake gigabytes into
    # the program as constants.
    if seeds == 1:
        state = init(keys[0])
        run = lambda s, t: ot.train_chunk(update, cfg, s, t, chunk)  # noqa: E731
    else:
        state = side_by_side.stack([init(k) for k in keys])
        tr, n = table.stack_padded(iter([tr] * seeds), [tr.size] * seeds)
        run = lambda s, t: ot.train_chunks(update, cfg, s, t, n, chunk)  # noqa: E731
    t0 = time.perf_counter()
    state, m = run(state, tr)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(reps):
        state, m = run(state, tr)
    jax.block_until_ready(state)
    dt = (time.perf_counter() - t0) / reps
    return {"algo": name, "path": path, "seeds": seeds, "batch": cfg.batch_size,
            "set": ",".join(f"{k}={v}" for k, v in (overrides or {}).items()) or "-",
            "updates_per_s": chunk / dt,
            "seed_updates_per_s": seeds * chunk / dt, "full_run_s": 1_000_000 * dt / chunk,
            "compile_s": compile_s}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algos", default="td3bc,iql,bc")
    ap.add_argument("--size", type=int, default=10_000_000, help="transitions on the device")
    ap.add_argument("--chunk", type=int, default=10_000, help="updates per jitted scan")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seeds", default="1,4", help="comma-separated numbers of vmapped seeds")
    ap.add_argument("--paths", default="block",
                    help="block (TD3BC: policy_delay updates per scan step, no lax.cond) and/or "
                         "per-update (one update per scan step); IQL has one path")
    ap.add_argument("--batch", default="", help="comma-separated batch sizes (default: the config's)")
    ap.add_argument("--set", default="", help="config overrides, e.g. matmul_precision=float32")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    overrides = parse_overrides(args.set)
    batches = [int(x) for x in args.batch.split(",")] if args.batch else [None]
    card = jax.devices()[0].device_kind
    print(f"device: {jax.default_backend()} {card}")
    tr = synthetic(args.size)
    rows = []
    paths = args.paths.split(",")
    if not set(paths) <= {"block", "per-update"}:
        raise SystemExit(f"--paths = {args.paths!r}: block and/or per-update")
    for name in args.algos.split(","):
        for path in paths if hasattr(MODULES[name].update, "block") else paths[:1]:
            for b in batches:
                for s in (int(x) for x in args.seeds.split(",")):
                    rows.append(time_algo(name, tr, args.chunk, args.reps, s, path, b, overrides))
                    print(rows[-1], flush=True)
    base = {(r["algo"], r["path"], r["batch"]): r["updates_per_s"]
            for r in rows if r["seeds"] == 1}
    print(f"\ncard: {card}; dataset {args.size:,} transitions; {args.chunk:,} updates per scan\n")
    print(f"JAX_DEFAULT_PRNG_IMPL={jax.config.jax_default_prng_impl}, "
          f"matmul precision={jax.config.jax_default_matmul_precision}\n")
    print("| algo | path | set | seeds | batch | updates/s (each seed) | 1 M updates "
          "| per seed vs 1 | compile |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        b = base.get((r["algo"], r["path"], r["batch"]))
        rel = f"{b / r['updates_per_s'] / r['seeds']:.2f}x" if b else "-"
        path = r["path"] if hasattr(MODULES[r["algo"]].update, "block") else "-"
        print(f"| {r['algo']} | {path} | {r['set']} | {r['seeds']} | {r['batch']} | "
              f"{r['updates_per_s']:,.0f} | "
              f"{r['full_run_s']:.0f} s | {rel} | {r['compile_s']:.0f} s |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"card": card, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
