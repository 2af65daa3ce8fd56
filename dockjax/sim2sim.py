"""Sim-to-sim: an exported ONNX policy flown in closed loop in the MuJoCo C engine, against
the MJX evaluation of the same policy from the same starts.

    python -m dockjax.sim2sim --onnx=FILE --episodes=N [--seed=S] [--no-noise] [--steps=T]
                              [--no-mjx] [--json]

The host side (`dockjax.sim.host`) runs the ONNX file in ONNX Runtime on the C engine, with
the env's controller, motor lag, sensor noise and success rules mirrored in numpy. The MJX
side evaluates the weights read back from the same file with `dockjax.evaluate`; both play
the starts and the sensor-noise stream of `python -m dockjax.evaluate --episodes=N --seed=S
--noise`, so the comparison is paired episode by episode.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

import jax
import ml_collections
import numpy as np

from dockjax import evaluate, export
from dockjax.export import ExportError, read_onnx_policy
from dockjax.sim import DockingEnv, host


def onnx_runner(path: str):
    """obs (n, 42) float32 -> action (n, 8) through ONNX Runtime on one CPU thread."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ExportError("running an ONNX policy needs onnxruntime: pip install 'dockjax[deploy]'") from None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1  # one episode batch, no pool
    runtime = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    name = runtime.get_inputs()[0].name
    return lambda obs: runtime.run(None, {name: np.asarray(obs, np.float32)})[0]


# Episodes a worker process must have at least before the C engine's episodes are split over
# processes: a worker's start (Python, JAX, MuJoCo, ONNX Runtime) costs about 3 s, some 30
# episodes' flight on one core.
MIN_EPISODES_PER_WORKER = 64


def fly_onnx(path: str, config, b_pos: np.ndarray, keys: np.ndarray, noise: float,
             steps: int | None = None, workers: int | None = None) -> host.Outcomes:
    """The ONNX policy flown in the C engine from these starts (`host.run_episodes`), the
    episodes split in order over `workers` processes (default: one a core, each with at least
    MIN_EPISODES_PER_WORKER). The C engine's Python side is most of a flight's time and holds
    one core. Every worker feeds ONNX Runtime batches of all the episodes' rows (its own,
    zero-padded), so an episode flies as it does in one process whatever the split."""
    n = len(b_pos)
    if workers is None:
        workers = min(os.cpu_count() or 1, n // MIN_EPISODES_PER_WORKER)
    workers = max(1, min(int(workers), n))
    if workers == 1:
        return host.run_episodes(config, onnx_runner(path), b_pos, keys, noise, steps)[0]
    with tempfile.TemporaryDirectory(prefix="dockjax_sim2sim_") as folder:
        procs = []
        for i, rows in enumerate(np.array_split(np.arange(n), workers)):
            block = os.path.join(folder, f"block_{i}")
            np.savez(block + ".npz", b_pos=b_pos[rows], keys=keys[rows])
            with open(block + ".json", "w") as f:
                json.dump({"onnx": os.path.abspath(path), "config": config.to_dict(),
                           "noise": float(noise), "steps": steps, "rows": n}, f)
            # A worker never needs the accelerator (and must not take its memory).
            procs.append(subprocess.Popen(
                [sys.executable, "-c", "import sys; from dockjax import sim2sim; "
                 "sim2sim._fly_block(sys.argv[1])", block],
                env={**os.environ, "JAX_PLATFORMS": "cpu"}, stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE, text=True))
        errors = [p.communicate()[1] for p in procs]
        for p, err in zip(procs, errors, strict=True):
            if p.returncode:
                raise RuntimeError(f"a C-engine worker failed (exit {p.returncode}): {err[-2000:]}")
        parts = [np.load(os.path.join(folder, f"block_{i}.out.npz")) for i in range(workers)]
        return host.Outcomes(**{k: np.concatenate([q[k] for q in parts]) for k in parts[0].files})


def _fly_block(block: str) -> None:
    """A worker of `fly_onnx`: BLOCK.json's policy flown from BLOCK.npz's starts, the outcomes
    written to BLOCK.out.npz."""
    with open(block + ".json") as f:
        spec = json.load(f)
    starts = np.load(block + ".npz")
    run, rows = onnx_runner(spec["onnx"]), int(spec["rows"])
    policy = lambda obs: run(np.pad(obs, ((0, rows - len(obs)), (0, 0))))[:len(obs)]  # noqa: E731
    out, _ = host.run_episodes(host.make_config(spec["config"]), policy, starts["b_pos"],
                               starts["keys"], spec["noise"], spec["steps"])
    np.savez(block + ".out.npz", **out.as_dict())


def host_run(path: str, config, episodes: int, seed: int, noise: float, steps: int | None,
             workers: int | None = None):
    """Outcomes of the ONNX policy in the C engine from `evaluate.sweep`'s starts."""
    b_pos, keys = host.mjx_starts(config, seed, episodes)
    return fly_onnx(path, config, b_pos, keys, noise, steps, workers).as_dict()


def mjx_run(path: str, config, episodes: int, seed: int, noise: float, steps: int | None):
    """Outcomes of the same weights in MJX: `evaluate.sweep`'s episodes, kept per episode."""
    params, norm, _, _ = read_onnx_policy(path)
    env = DockingEnv(ml_collections.ConfigDict(config.to_dict()))
    spec = evaluate.actor_spec(params, norm)  # the env clips the action as the file does
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    cond = evaluate.repeated(evaluate.condition(noise), episodes)
    out = evaluate.make_run(env, spec, steps)(spec.params, keys, cond)
    return {k: np.asarray(v) for k, v in out.items()}


def paired(a: dict, b: dict) -> dict[str, Any]:
    """Episode-by-episode agreement of two runs from the same starts."""
    sa, sb = np.asarray(a["success"], bool), np.asarray(b["success"], bool)
    both = sa & sb
    diff = np.asarray(a["steps"])[both] - np.asarray(b["steps"])[both]
    only_a, only_b = int((sa & ~sb).sum()), int((~sa & sb).sum())
    return {"same_outcome": int((sa == sb).sum()), "both_succeeded": int(both.sum()),
            "only_first": only_a, "only_second": only_b, "mcnemar_p": mcnemar_p(only_a, only_b),
            "mean_step_difference": float(diff.mean()) if both.any() else None}


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar test: the chance of a split of the b + c discordant episodes at
    least as uneven as this one, were either engine as likely to dock where the other fails."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def compare(path: str, episodes: int, seed: int = 0, noise: bool = True, steps: int | None = None,
            with_mjx: bool = True, config=None) -> dict[str, Any]:
    """The host run, and with `with_mjx` the MJX run and their comparison, as one dict."""
    config = config or host.make_config()
    scale = 1.0 if noise else 0.0
    t0 = time.perf_counter()
    h = host_run(path, config, episodes, seed, scale, steps)
    result: dict[str, Any] = {"onnx": path, "episodes": episodes, "seed": seed, "noise": noise,
                              "host": evaluate.summarize(h),
                              "host_seconds": round(time.perf_counter() - t0, 2)}
    if with_mjx:
        t0 = time.perf_counter()
        m = mjx_run(path, config, episodes, seed, scale, steps)
        mjx = evaluate.summarize(m)
        result.update(mjx=mjx, mjx_seconds=round(time.perf_counter() - t0, 2),
                      paired=paired(h, m),
                      host_within_mjx_ci=bool(mjx["ci_low"] <= result["host"]["success_rate"]
                                              <= mjx["ci_high"]))
    return result


def report_check(workdir: str, name: str, policy_path: str, config, mjx_noisy: dict, seed: int,
                 log=print) -> dict | None:
    """The report's deployment check of one policy: its C and ONNX exports in WORKDIR/deploy/,
    and the ONNX file flown in the C engine from the noisy starts that the evaluate stage gave
    MJX (`sweep_actors`' second condition of two), its success against MJX's interval. Without
    onnx or onnxruntime only the C export is made. Returns what deploy/sim2sim.json holds."""
    folder = os.path.join(workdir, "deploy")
    out = os.path.join(folder, "sim2sim.json")
    if os.path.exists(out):
        log(f"[report] {out} found: skipped")
        with open(out) as f:
            return json.load(f)
    os.makedirs(folder, exist_ok=True)
    written = export.export(policy_path, "c", os.path.join(folder, f"{name}.c"))
    try:
        written += export.export(policy_path, "onnx", os.path.join(folder, f"{name}.onnx"))
        onnx_runner(written[-1])  # without onnxruntime: said here, before any flight
    except ExportError as e:
        log(f"[report] wrote {', '.join(written)}; no sim-to-sim check: {e}")
        return None
    n = int(mjx_noisy["episodes"])
    b_pos, keys = host.mjx_starts(config, seed, n, block=1, blocks=2)
    t0 = time.perf_counter()
    outcomes = fly_onnx(written[-1], config, b_pos, keys, 1.0)
    summary = evaluate.summarize(outcomes.as_dict())
    result = {"policy": name, "onnx": written[-1], "seed": seed, "episodes": n, "host": summary,
              "mjx": mjx_noisy, "host_seconds": round(time.perf_counter() - t0, 2),
              "host_within_mjx_ci": bool(mjx_noisy["ci_low"] <= summary["success_rate"]
                                         <= mjx_noisy["ci_high"])}
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=2)
    os.replace(tmp, out)
    log(f"[report] wrote {', '.join(written)}; {name} in the MuJoCo C engine: "
        f"{summary['success_rate']:.1%} of {n} noisy episodes, MJX {mjx_noisy['success_rate']:.1%} "
        f"[{mjx_noisy['ci_low']:.1%}, {mjx_noisy['ci_high']:.1%}] from the same starts")
    return result


def training_config(meta: dict):
    """(the env config the policy was trained in, per the file's metadata, on top of today's
    defaults; the recorded fields that today's config does not have)."""
    recorded = json.loads(meta.get("env_config", "{}"))
    known = host.make_config().to_dict()
    dropped = sorted(k for k in recorded if k not in known)
    try:
        return host.make_config({k: v for k, v in recorded.items() if k in known}), dropped
    except ValueError as e:
        raise ExportError(f"the policy's recorded env config is not valid here ({e})") from None


def format_result(r: dict[str, Any]) -> str:
    rows = [("MuJoCo C engine, ONNX Runtime", r["host"])]
    if "mjx" in r:
        rows.append(("MJX, JAX actor", r["mjx"]))
    lines = [evaluate.format_table(rows)]
    if "mjx" in r:
        p = r["paired"]
        inside = "inside" if r["host_within_mjx_ci"] else "OUTSIDE"
        msd = p["mean_step_difference"]
        lines += [f"C-engine success {r['host']['success_rate']:.1%} is {inside} MJX's 95% interval.",
                  f"Paired over {r['episodes']} starts: same outcome in {p['same_outcome']}, both "
                  f"docked {p['both_succeeded']}, only the C engine {p['only_first']}, only MJX "
                  f"{p['only_second']} (exact McNemar p = {p['mcnemar_p']:.2f}); steps C - MJX "
                  "where both docked: " + ("-" if msd is None else f"{msd:+.1f}") + " on average."]
    return "\n".join(lines)


def _parse(argv):
    ap = argparse.ArgumentParser(prog="python -m dockjax.sim2sim", description=__doc__.split("\n")[0])
    ap.add_argument("--onnx", required=True, help="policy exported by dockjax.export --format=onnx")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                    help="sensor noise (SPEC §4), on by default")
    ap.add_argument("--steps", type=int, default=None, help="episode horizon (default: max_steps)")
    ap.add_argument("--mjx", action=argparse.BooleanOptionalAction, default=True,
                    help="also evaluate the same weights in MJX and compare (default on)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes={args.episodes}: must be >= 1")
    if args.steps is not None and args.steps < 1:
        ap.error(f"--steps={args.steps}: must be >= 1")
    return args


def main(argv=None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    try:
        if not os.path.isfile(args.onnx):
            raise ExportError(f"--onnx={args.onnx}: no such file; export one with "
                              f"python -m dockjax.export --format=onnx")
        meta = read_onnx_policy(args.onnx)[3]  # refuses a file that is not a dockjax policy
        config, dropped = training_config(meta)
        result = compare(args.onnx, args.episodes, args.seed, args.noise, args.steps, args.mjx, config)
    except ExportError as e:
        print(f"dockjax.sim2sim: {e}", file=sys.stderr)
        return 2
    result["provenance"] = meta
    result["env_fields_not_known_here"] = dropped
    if args.json:
        print(json.dumps(result))
        return 0
    print(format_result(result))
    if dropped:
        print(f"Note: the policy's env config has fields this dockjax does not know, left out: "
              f"{', '.join(dropped)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
