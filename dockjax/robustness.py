"""The robustness suite over several policies: every policy flies every condition of
`evaluate.ROBUST_SUITE` from the same starts and noise (one seed), and the results come out as
a policies x conditions table (`robustness.md`, `robustness.csv`) and a figure of success and
steps (`robustness.png`).

    results = robustness.run(env, {"expert": evaluate.expert_spec(env)},
                             {"td3bc_ppo": (actor_params, normalizer)}, episodes=1000)
    robustness.write(results, outdir)
"""

from __future__ import annotations

import csv
import os
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from dockjax import evaluate
from dockjax.sim import DockingEnv


def run(env: DockingEnv, specs: dict[str, evaluate.PolicySpec], actors: dict[str, tuple[Any, Any]],
        episodes: int, seed: int = 0, suite: str = "robust", num_steps: int | None = None,
        log=None) -> dict[str, dict[str, dict[str, Any]]]:
    """{policy: {condition: summary}}: `specs` (e.g. the expert) one call each, `actors`
    {name: (actor_params, normalizer)} one call per architecture, all conditions of `suite`
    inside each call, every policy from the same starts."""
    named = evaluate.suite_conditions(env, suite)
    names, conds = [n for n, _ in named], [c for _, c in named]
    out = {}
    for name, spec in specs.items():
        out[name] = dict(zip(names, evaluate.sweep(env, spec, conds, episodes, seed, num_steps,
                                                   log=log), strict=True))
    for done in evaluate.sweep_policies(env, actors, conds, episodes, seed, num_steps, log):
        out.update({p: dict(zip(names, rows, strict=True)) for p, rows in done.items()})
    return {p: out[p] for p in [*specs, *actors]}


def compile(env: DockingEnv, specs: dict[str, evaluate.PolicySpec],
            actors: dict[str, tuple[Any, Any]], episodes: int, suite: str = "robust",
            num_steps: int | None = None, log=None) -> None:
    """Compile the programs `run` will fly for policies of these shapes, without flying them
    (`actors`' values unused), so that a later `run` starts at once."""
    conds = [c for _, c in evaluate.suite_conditions(env, suite)]
    for spec in specs.values():
        evaluate.compile_sweep(env, spec, conds, episodes, num_steps, log)
    for names in evaluate.by_architecture(actors):
        evaluate.compile_sweep_actors(env, [actors[n] for n in names], conds, episodes,
                                      num_steps, log)


def _cell(r: dict[str, Any]) -> str:
    steps = "-" if r["mean_steps"] is None else f"{r['mean_steps']:.0f}"
    return f"{r['success_rate']:.1%} ({steps})"


def format_table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    """Markdown: a row per policy, a column per condition, each cell `success (mean steps of
    the successes)`."""
    conditions = list(next(iter(results.values())))
    lines = ["| policy | " + " | ".join(conditions) + " |",
             "|---|" + "---:|" * len(conditions)]
    for policy, rows in results.items():
        lines.append(f"| {policy} | " + " | ".join(_cell(rows[c]) for c in conditions) + " |")
    episodes = next(iter(next(iter(results.values())).values()))["episodes"]
    lines.append("")
    lines.append(f"Success over {episodes} noisy episodes per cell (mean steps of the successes); "
                 "the same starts for every policy.")
    return "\n".join(lines)


CSV_FIELDS = ("policy", "condition", "success_rate", "ci_low", "ci_high", "mean_steps",
              "median_steps", "episodes", "failures")


def write_csv(results: dict[str, dict[str, dict[str, Any]]], path: str) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for policy, rows in results.items():
            for cond, r in rows.items():
                fails = ";".join(f"{k}={v}" for k, v in r["failures"].items() if v)
                w.writerow([policy, cond, r["success_rate"], r["ci_low"], r["ci_high"],
                            r["mean_steps"], r["median_steps"], r["episodes"], fails])


def figure(results: dict[str, dict[str, dict[str, Any]]], path: str) -> None:
    """Two heat maps, policies x conditions: success rate, and mean steps of the successes."""
    policies, conditions = list(results), list(next(iter(results.values())))
    success = np.array([[results[p][c]["success_rate"] for c in conditions] for p in policies])
    steps = np.array([[np.nan if results[p][c]["mean_steps"] is None else results[p][c]["mean_steps"]
                       for c in conditions] for p in policies])
    fig = Figure(figsize=(2.0 + 1.1 * len(conditions), 1.6 + 0.45 * len(policies)),
                 layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    panels = ((success, "success", "RdYlGn", (0.0, 1.0), "{:.0%}"),
              (steps, "mean steps (successes)", "viridis_r", (None, None), "{:.0f}"))
    for ax, (values, title, cmap, (lo, hi), fmt) in zip(axes, panels, strict=True):
        im = ax.imshow(values, cmap=cmap, vmin=lo, vmax=hi, aspect="auto")
        ax.set_xticks(range(len(conditions)), conditions, rotation=40, ha="right", fontsize=8)
        ax.set_yticks(range(len(policies)), policies, fontsize=8)
        ax.set_title(title, fontsize=9)
        for (i, j), v in np.ndenumerate(values):
            if np.isfinite(v):
                ax.text(j, i, fmt.format(v), ha="center", va="center", fontsize=7)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.savefig(path, dpi=120)


def write(results: dict[str, dict[str, dict[str, Any]]], outdir: str) -> list[str]:
    """robustness.md, robustness.csv and robustness.png in `outdir`; their paths."""
    os.makedirs(outdir, exist_ok=True)
    paths = [os.path.join(outdir, f"robustness.{ext}") for ext in ("md", "csv", "png")]
    with open(paths[0], "w") as f:
        f.write(format_table(results) + "\n")
    write_csv(results, paths[1])
    figure(results, paths[2])
    return paths
