"""Summaries of a JAX profiler trace (perfetto JSON), shared by the profiling benches: the GPU's
busy time, its kernels by time, and its time by source region, from the `op_name` metadata
(jax.named_scope labels) that the compiled HLO gives each kernel."""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re


def trace_events(trace_dir: str) -> tuple[list[dict], dict[int, str]]:
    """The newest trace's events and its process names by pid."""
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not paths:
        raise SystemExit(f"no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(paths[-1]) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    return events, names


def busy(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals (kernels on several streams overlap)."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if s > end:
            total, end = total + (e - s), e
        elif e > end:
            total, end = total + (e - end), e
    return total


def kernels(events, names, process: str = r"/device:GPU") -> tuple[list[dict], dict]:
    """The kernel events of the busiest line (tid) of the processes matching `process`: the
    profiler repeats a GPU's work at several levels, and the kernels' line has the most events."""
    pids = {p for p, n in names.items() if re.search(process, n)}
    found = [e for e in events if e.get("ph") == "X" and e.get("pid") in pids and "dur" in e]
    if not found:
        raise SystemExit(f"no events of a process matching {process!r} in the trace; "
                         f"processes: {sorted(set(names.values()))}")
    per_line = collections.Counter((e["pid"], e["tid"]) for e in found)
    line = per_line.most_common(1)[0][0]
    lines = {f"{names.get(p, p)} / {t}": n for (p, t), n in per_line.most_common(6)}
    return [e for e in found if (e["pid"], e["tid"]) == line], lines


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its op_name metadata, from a compiled module's text."""
    return {m.group(1): m.group(2) for m in
            re.finditer(r"%([\w.\-]+) = [^\n]*?metadata=\{[^}\n]*?op_name=\"([^\"]*)\"", hlo_text)}


def hlo_name(event: dict) -> str:
    # GPU kernels carry their HLO op in args; a kernel name is a fallback (dots become _ there).
    return event.get("args", {}).get("hlo_op") or event["name"]


def by_scope(found: list[dict], ops: dict[str, str], scopes: tuple[str, ...]) -> dict[str, float]:
    """Kernel time (µs) per source region: the innermost of `scopes` named in the kernel's
    op_name path, "other" when none is, "unmapped" when the kernel has no op_name."""
    out = collections.Counter()
    for e in found:
        name = hlo_name(e)
        path = ops.get(name) or ops.get(re.sub(r"_(\d+)$", r".\1", name))
        if path is None:
            out["unmapped"] += e["dur"]
            continue
        # A scope inside a transformed function reads e.g. vmap(policy) or transpose(jvp(update)).
        parts = [re.sub(r"^(?:\w+\()+(\w+)\)+$", r"\1", p) for p in path.split("/")]
        hits = [p for p in parts if p in scopes]
        out[hits[-1] if hits else "other"] += e["dur"]
    return dict(out)


def summarise(found: list[dict], per: int, top: int) -> dict:
    """Span, busy time and kernel count per unit of work (`per` updates, rounds...), and the
    `top` kernels by time."""
    start = min(e["ts"] for e in found)
    end = max(e["ts"] + e["dur"] for e in found)
    total = busy([(e["ts"], e["ts"] + e["dur"]) for e in found])
    acc = collections.defaultdict(lambda: [0, 0.0])
    for e in found:
        acc[e["name"]][0] += 1
        acc[e["name"]][1] += e["dur"]
    rows = sorted(acc.items(), key=lambda kv: -kv[1][1])
    return {"span_us_per": (end - start) / per, "busy_us_per": total / per,
            "kernels_per": len(found) / per,
            "top": [{"kernel": k, "per": c / per, "us_per": d / per, "share": d / total}
                    for k, (c, d) in rows[:top]]}


def source(kernel: str, ops: dict[str, str], width: int = 90) -> str:
    """The end of a kernel's op_name path (the source region it computes), "" when unmapped."""
    path = ops.get(kernel) or ops.get(re.sub(r"_(\d+)$", r".\1", kernel)) or ""
    return path if len(path) <= width else "..." + path[-width:]


def print_kernels(top: list[dict], per_name: str, unit: str = "us", scale: float = 1.0) -> None:
    """The `summarise` top kernels as a markdown table; times are µs times `scale`, in `unit`.
    Rows that carry a "source" (`source`, the kernel's region) get that column too."""
    sourced = any("source" in r for r in top)
    extra = " source |" if sourced else ""
    print(f"\n| kernel | per {per_name} | {unit} per {per_name} | share of busy |{extra}")
    print("|---|---:|---:|---:|" + ("---|" if sourced else ""))
    for r in top:
        tail = f" `{r.get('source', '')}` |" if sourced else ""
        print(f"| `{r['kernel'][:70]}` | {r['per']:.2f} | {r['us_per'] * scale:.2f} | "
              f"{r['share']:.1%} |{tail}")
