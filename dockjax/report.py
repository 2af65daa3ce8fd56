"""Figures and Table 4 of the report (SPEC.md §9; paper Figs. 5-9, Table 4).

Every function takes numpy (or jax) arrays, writes one file and returns its path. Figures are
drawn on a bare `matplotlib.figure.Figure` with the Agg canvas: no pyplot state, no screen,
and safe to call from several threads or after anything else has picked a backend.

Trajectories are `dockjax.rollout.Trajectory` or anything with the same attributes, shaped
(T, B, ...); only the `valid` steps of the chosen episode are drawn.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

# The default config's control period (200 Hz, SPEC.md §1); callers with another pass env.dt.
DT = 0.005
SUCCESS_DEPTH = 0.115
SUCCESS_LATERAL = 0.02

# Observation layout (dockjax.sim.env): each body's block starts at its base.
OBS_BASE = {"A": 0, "B": 24}
AXES = ("x", "y", "z")

FAILED = "x"  # the paper's mark for a method that never docked
# Paper Table 4: algorithm -> (success rate, mean steps); None: not given.
PAPER_TABLE4: dict[str, tuple[Any, Any]] = {
    "Expert": (0.40, None),
    "TD3BC": (0.65, 980),
    "IQL": (0.60, 990),
    "TD3BC+PPO": (0.95, 890),
    "PPO": (FAILED, FAILED),
    "PPO CL": (FAILED, FAILED),
    "AMP CL": (FAILED, FAILED),
}
TABLE4_COLUMNS = ("type", "algorithm", "noise", "success_rate", "ci_low", "ci_high", "mean_steps",
                  "paper_success", "paper_steps")


# Plumbing.
def _figure(rows: int = 1, cols: int = 1, size: tuple[float, float] = (7.0, 4.0), **kw):
    fig = Figure(figsize=size, constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _save(fig: Figure, path: str | os.PathLike) -> str:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, format="png")
    return str(path)


def _episode(traj, episode: int) -> np.ndarray:
    """Indices of the valid steps of one episode (a prefix: the rollout freezes at the end)."""
    valid = np.asarray(traj.valid, bool)
    if valid.ndim != 2:
        raise ValueError(f"traj.valid must be (T, B); got shape {valid.shape}")
    if not 0 <= episode < valid.shape[1]:
        raise ValueError(f"episode {episode} out of range for a batch of {valid.shape[1]}")
    steps = np.flatnonzero(valid[:, episode])
    if steps.size == 0:
        raise ValueError(f"episode {episode} has no valid steps")
    return steps


def _pick(array, steps: np.ndarray, episode: int) -> np.ndarray:
    return np.asarray(array)[steps, episode]


# Figures of one episode.
def fig7_noise(traj, episode: int, path: str | os.PathLike, dt: float = DT,
               bodies: tuple[str, ...] = ("B", "A")) -> str:
    """Fig. 7: observed (noisy) vs true position and velocity of each body over time."""
    steps = _episode(traj, episode)
    obs, clean = _pick(traj.obs, steps, episode), _pick(traj.clean_obs, steps, episode)
    t = steps * dt  # obs at step t is the state before action t
    quantities = (("position error (m)", 0), ("velocity (m/s)", 3))
    fig, axes = _figure(len(bodies) * 2, 3, size=(11.0, 2.2 * len(bodies) * 2), sharex=True)
    for b, body in enumerate(bodies):
        for q, (label, offset) in enumerate(quantities):
            row = 2 * b + q
            for k, axis in enumerate(AXES):
                ax, i = axes[row, k], OBS_BASE[body] + offset + k
                ax.plot(t, obs[:, i], lw=0.6, color="tab:orange", alpha=0.8, label="observed")
                ax.plot(t, clean[:, i], lw=1.2, color="tab:blue", label="true")
                ax.set_title(f"{body} {axis}", fontsize=9)
                if k == 0:
                    ax.set_ylabel(label, fontsize=8)
                ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(f"Sensor noise: observed vs true states (episode {episode})")
    return _save(fig, path)


def fig8_force(traj, episode: int, path: str | os.PathLike, f_target: float = 1.0,
               dt: float = DT) -> str:
    """Fig. 8: contact force on A along the docking axis (+y) vs the desired f_yd."""
    steps = _episode(traj, episode)
    wrench = _pick(traj.contact_wrench, steps, episode)
    t = (steps + 1) * dt  # the wrench is measured after step t's physics
    fig, axes = _figure(size=(7.0, 3.5))
    ax = axes[0, 0]
    in_contact = np.any(wrench != 0.0, axis=1)
    if in_contact.any():
        ax.fill_between(t, 0, 1, where=in_contact, transform=ax.get_xaxis_transform(),
                        color="0.85", step="mid", label="in contact")
    ax.plot(t, wrench[:, 1], lw=1.0, color="tab:blue", label="$f_y$")
    ax.axhline(f_target, ls="--", color="tab:red", label=f"$f_{{yd}}$ = {f_target:g} N")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("force (N)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(f"Contact force along the docking axis (episode {episode})")
    return _save(fig, path)


def fig9_alignment(traj, episode: int, path: str | os.PathLike, success_depth: float = SUCCESS_DEPTH,
                   success_lateral: float = SUCCESS_LATERAL, dt: float = DT) -> str:
    """Fig. 9: lateral offset d_xz and insertion depth δ over time, with the success bounds."""
    steps = _episode(traj, episode)
    depth, lateral = _pick(traj.depth, steps, episode), _pick(traj.lateral, steps, episode)
    t = (steps + 1) * dt  # measured after step t's physics
    fig, axes = _figure(2, 1, size=(7.0, 5.0), sharex=True)
    top, bottom = axes[0, 0], axes[1, 0]
    top.plot(t, lateral, color="tab:blue", label="$d_{xz}$")
    top.axhline(success_lateral, ls="--", color="tab:red", label=f"success: $\\leq$ {success_lateral:g} m")
    top.set_ylabel("$d_{xz}$ (m)")
    bottom.plot(t, depth, color="tab:green", label="$\\delta$")
    bottom.axhline(success_depth, ls="--", color="tab:red", label=f"success: $\\geq$ {success_depth:g} m")
    bottom.axhline(0.0, color="0.5", lw=0.8)  # the barrel mouth
    bottom.set_ylabel("$\\delta$ (m)")
    bottom.set_xlabel("time (s)")
    inside = (depth >= success_depth) & (lateral <= success_lateral)
    if inside.any():
        for ax in (top, bottom):
            ax.axvline(t[np.argmax(inside)], color="0.4", ls=":", label="first inside")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    top.set_title(f"Alignment during docking (episode {episode})")
    return _save(fig, path)


# Figures of the training runs.
def _curve(ax, steps, values, label=None, color=None):
    """A line for 1-D values; mean and a ±1 std band for (seeds, points)."""
    steps, values = np.asarray(steps), np.asarray(values, float)
    if values.ndim == 1:
        return ax.plot(steps, values, label=label, color=color)
    mean, std = values.mean(0), values.std(0)
    (line,) = ax.plot(steps, mean, label=label, color=color)
    ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    return [line]


def fig5_curves(curves: dict[str, tuple[Any, Any]], path: str | os.PathLike) -> str:
    """Fig. 5: return vs environment steps of each online run; values (N,) or (seeds, N)."""
    fig, axes = _figure(size=(7.0, 4.0))
    ax = axes[0, 0]
    for name, (steps, returns) in curves.items():
        _curve(ax, steps, returns, label=name)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=8, loc="best")
    ax.set_title("Online training")
    return _save(fig, path)


def fig6_finetune(steps, reward, entropy, path: str | os.PathLike) -> str:
    """Fig. 6: reward and policy entropy while PPO fine-tunes the offline policy."""
    fig, axes = _figure(2, 1, size=(7.0, 5.0), sharex=True)
    _curve(axes[0, 0], steps, reward, color="tab:blue")
    axes[0, 0].set_ylabel("reward")
    _curve(axes[1, 0], steps, entropy, color="tab:purple")
    axes[1, 0].set_ylabel("policy entropy")
    axes[1, 0].set_xlabel("environment steps")
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
    axes[0, 0].set_title("Offline-to-online fine-tuning")
    return _save(fig, path)


def robustness_heatmap(grid, x_labels, y_labels, path: str | os.PathLike,
                       x_title: str = "start-box scale", y_title: str = "noise level",
                       title: str = "Success rate") -> str:
    """Success rate per condition: grid[i, j] for y_labels[i], x_labels[j], in [0, 1]."""
    grid = np.asarray(grid, float)
    if grid.shape != (len(y_labels), len(x_labels)):
        raise ValueError(f"grid shape {grid.shape} != (len(y_labels), len(x_labels)) = "
                         f"({len(y_labels)}, {len(x_labels)})")
    fig, axes = _figure(size=(1.2 * len(x_labels) + 2.5, 0.8 * len(y_labels) + 1.8))
    ax = axes[0, 0]
    image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", origin="lower", aspect="auto")
    for (i, j), v in np.ndenumerate(grid):
        # Dark text on the bright end of viridis, light text on the dark end.
        ax.text(j, i, "-" if np.isnan(v) else f"{100 * v:.0f}%", ha="center", va="center",
                fontsize=9, color="black" if v > 0.6 else "white")
    ax.set_xticks(range(len(x_labels)), [str(x) for x in x_labels])
    ax.set_yticks(range(len(y_labels)), [str(y) for y in y_labels])
    ax.set_xlabel(x_title)
    ax.set_ylabel(y_title)
    ax.set_title(title)
    fig.colorbar(image, ax=ax, label="success rate")
    return _save(fig, path)


# Table 4.
def _key(name: str) -> str:
    return "".join(ch for ch in str(name).upper() if ch.isalnum() or ch == "+")


_PAPER_BY_KEY = {_key(k): v for k, v in PAPER_TABLE4.items()}


def paper_numbers(algorithm: str) -> tuple[Any, Any]:
    """The paper's (success rate, mean steps) for an algorithm name, spacing and case aside;
    (None, None) for one the paper did not run."""
    return _PAPER_BY_KEY.get(_key(algorithm), (None, None))


def table4_row(type_: str, algorithm: str, summary: dict[str, Any], noise: Any) -> dict[str, Any]:
    """A Table 4 row from a `dockjax.evaluate.summarize` result."""
    success, steps = paper_numbers(algorithm)
    return {"type": type_, "algorithm": algorithm, "noise": noise,
            "success_rate": summary["success_rate"], "ci_low": summary["ci_low"],
            "ci_high": summary["ci_high"], "mean_steps": summary["mean_steps"],
            "paper_success": success, "paper_steps": steps}


def _with_paper(row: dict[str, Any]) -> dict[str, Any]:
    success, steps = paper_numbers(row.get("algorithm", ""))
    row = dict(row)
    if row.get("paper_success") is None:
        row["paper_success"] = success
    if row.get("paper_steps") is None:
        row["paper_steps"] = steps
    return row


def _pct(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "-"
    return v if isinstance(v, str) else f"{100 * float(v):.0f}%"


def _steps(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "-"
    return v if isinstance(v, str) else f"{float(v):.0f}"


def _noise(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "on" if v else "off"
    if v is None:
        return "-"
    return f"{float(v):g}" if isinstance(v, (int, float, np.number)) else str(v)


def _csv_value(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    return str(v)


def write_table4(rows: list[dict[str, Any]], path_md: str | os.PathLike,
                 path_csv: str | os.PathLike) -> tuple[str, str]:
    """Table 4: ours next to the paper's numbers, as markdown (formatted) and CSV (raw values).

    Missing paper_success / paper_steps are filled in from PAPER_TABLE4 by algorithm name;
    "x" marks a method that never docked in the paper, "-" a number it does not give.
    """
    rows = [_with_paper(r) for r in rows]
    lines = [
        "| Type | Algorithm | Noise | Success | 95% CI | Mean steps | Paper success | Paper steps |",
        "|---|---|---|---:|---|---:|---:|---:|",
    ]
    for r in rows:
        ci = ("-" if r.get("ci_low") is None
              else f"[{_pct(r['ci_low'])}, {_pct(r.get('ci_high'))}]")
        lines.append(
            f"| {r.get('type', '-')} | {r.get('algorithm', '-')} | {_noise(r.get('noise'))} "
            f"| {_pct(r.get('success_rate'))} | {ci} | {_steps(r.get('mean_steps'))} "
            f"| {_pct(r['paper_success'])} | {_steps(r['paper_steps'])} |"
        )
    return _write_md_csv(lines, path_md, path_csv, TABLE4_COLUMNS,
                         [[_csv_value(r.get(c)) for c in TABLE4_COLUMNS] for r in rows])


def _write_md_csv(lines: list[str], path_md, path_csv, columns, values) -> tuple[str, str]:
    """The markdown `lines` and a CSV of `columns` and `values` (one list a row); their paths."""
    path_md, path_csv = Path(path_md), Path(path_csv)
    for p in (path_md, path_csv):
        p.parent.mkdir(parents=True, exist_ok=True)
    path_md.write_text("\n".join(lines) + "\n")
    with path_csv.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows(values)
    return str(path_md), str(path_csv)


# Table 4 across training seeds.
SEEDS_COLUMNS = ("type", "algorithm", "noise", "seeds", "success_rate", "ci_low", "ci_high",
                 "mean_steps", "steps_ci_low", "steps_ci_high", "success_per_seed",
                 "steps_per_seed", "paper_success", "paper_steps")


def _finite(values) -> np.ndarray:
    """The values that are numbers: a seed without the row, or whose policy never docked (no
    mean steps), gives None or NaN and is left out."""
    out = [float(v) for v in values if v is not None and np.isfinite(float(v))]
    return np.asarray(out, float)


def t_interval(values, confidence: float = 0.95) -> tuple[float | None, float | None, float | None]:
    """(mean, low, high) of per-seed figures: the Student-t interval mean ± t s / sqrt(n), s
    the sample standard deviation (n - 1), t the (1 + confidence) / 2 quantile at n - 1
    degrees of freedom. Non-numbers are left out; one value has no interval (None, None)
    and none no mean either."""
    from scipy import stats

    x = _finite(values)
    if x.size == 0:
        return None, None, None
    mean = float(x.mean())
    if x.size < 2:
        return mean, None, None
    half = float(stats.t.ppf(0.5 + confidence / 2, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size))
    return mean, mean - half, mean + half


def across_seeds(per_seed: list[list[dict[str, Any]]], confidence: float = 0.95) -> list[dict[str, Any]]:
    """Table 4 rows across training seeds from each seed's rows (`table4_row`'s), matched by
    (algorithm, noise), in the first seed's order (a row only a later seed has comes after).

    Each row keeps the type and the paper's numbers, and has `seeds` (how many seeds have the
    row), `success_per_seed` and `steps_per_seed` (each seed's, None where it lacks the row
    or never docked), `success_rate` and `mean_steps` (their means over the seeds),
    `ci_low`/`ci_high` (success's t-interval, `t_interval`, clipped to [0, 1], the range of a
    rate) and `steps_ci_low`/`steps_ci_high` (that of steps); None where undefined.
    """
    keys, first = [], {}
    for rows in per_seed:
        for r in rows:
            key = (r["algorithm"], _noise(r.get("noise")))
            if key not in first:
                keys.append(key)
                first[key] = r
    by_seed = [{(r["algorithm"], _noise(r.get("noise"))): r for r in rows} for rows in per_seed]
    out = []
    for key in keys:
        mine = [rows.get(key) for rows in by_seed]
        success = [None if r is None else r.get("success_rate") for r in mine]
        steps = [None if r is None else r.get("mean_steps") for r in mine]
        s_mean, s_low, s_high = t_interval(success, confidence)
        m_mean, m_low, m_high = t_interval(steps, confidence)
        clip = lambda v: None if v is None else min(1.0, max(0.0, v))  # noqa: E731
        row = {k: first[key].get(k) for k in ("type", "algorithm", "noise", "paper_success",
                                               "paper_steps")}
        row.update(seeds=sum(r is not None for r in mine), success_rate=s_mean, ci_low=clip(s_low),
                   ci_high=clip(s_high), mean_steps=m_mean, steps_ci_low=m_low,
                   steps_ci_high=m_high, success_per_seed=success, steps_per_seed=steps)
        out.append(_with_paper(row))
    return out


def _pct1(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "-"
    return f"{100 * float(v):.1f}%"


def _interval(low, high, fmt) -> str:
    return "-" if low is None or high is None else f"[{fmt(low)}, {fmt(high)}]"


def _per_seed_csv(values) -> str:
    return ";".join("" if v is None else str(v) for v in values)


def write_table4_seeds(rows: list[dict[str, Any]], path_md: str | os.PathLike,
                       path_csv: str | os.PathLike) -> tuple[str, str]:
    """Table 4 across seeds (`across_seeds`' rows) beside the paper's numbers: markdown
    (formatted; "-" where a number is undefined, as the interval of one seed) and CSV (raw
    values, each seed's separated by ";", empty where a seed has none)."""
    n = max((len(r["success_per_seed"]) for r in rows), default=0)
    lines = [
        f"| Type | Algorithm | Noise | Success, mean of {n} seeds | 95% CI over seeds (t) "
        "| Mean steps | 95% CI over seeds (t) | Success per seed | Mean steps per seed "
        "| Paper success | Paper steps |",
        "|---|---|---|---:|---|---:|---|---|---|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.get('type', '-')} | {r.get('algorithm', '-')} | {_noise(r.get('noise'))} "
            f"| {_pct1(r['success_rate'])} | {_interval(r['ci_low'], r['ci_high'], _pct1)} "
            f"| {_steps(r['mean_steps'])} "
            f"| {_interval(r['steps_ci_low'], r['steps_ci_high'], _steps)} "
            f"| {', '.join(_pct1(v) for v in r['success_per_seed'])} "
            f"| {', '.join(_steps(v) for v in r['steps_per_seed'])} "
            f"| {_pct(r['paper_success'])} | {_steps(r['paper_steps'])} |")
    return _write_md_csv(lines, path_md, path_csv, SEEDS_COLUMNS,
                         [[_per_seed_csv(r[c]) if c.endswith("_per_seed") else _csv_value(r.get(c))
                           for c in SEEDS_COLUMNS] for r in rows])


def seed_spread(rows: list[dict[str, Any]], path: str | os.PathLike) -> str:
    """The spread over seeds of each row of `across_seeds`: each seed's success (left) and
    mean steps (right) as a dot, the mean as a bar with the t-interval as its error bar."""
    fig, axes = _figure(1, 2, size=(11.0, 0.45 * len(rows) + 1.6), sharey=True)
    y = np.arange(len(rows))[::-1]  # the table's first row on top
    panels = ((axes[0, 0], "success_rate", "success_per_seed", "ci_low", "ci_high", 100.0,
               "success (%)"),
              (axes[0, 1], "mean_steps", "steps_per_seed", "steps_ci_low", "steps_ci_high", 1.0,
               "mean steps of the docked episodes"))
    for ax, mean_key, seed_key, low_key, high_key, scale, label in panels:
        for yi, r in zip(y, rows, strict=True):
            values = _finite(r[seed_key]) * scale
            ax.plot(values, np.full(values.shape, yi), "o", color="tab:blue", alpha=0.6, ms=5)
            if r[mean_key] is None:
                continue
            mean = r[mean_key] * scale
            err = None
            if r[low_key] is not None:
                err = [[mean - r[low_key] * scale], [r[high_key] * scale - mean]]
            ax.errorbar([mean], [yi], xerr=err, fmt="|", color="black", ms=14, capsize=4, lw=1.2)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3, axis="x")
    axes[0, 0].set_yticks(y, [f"{r['algorithm']} ({_noise(r.get('noise'))})" for r in rows])
    n = max((len(r["success_per_seed"]) for r in rows), default=0)
    fig.suptitle(f"Table 4 over {n} seeds: each seed (dots), the mean and its 95% t-interval")
    return _save(fig, path)
