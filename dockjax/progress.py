"""Progress lines a person can read at a glance: a text bar, rate and ETA, one line per
chunk of work (a log file stays readable; no terminal control codes)."""

from __future__ import annotations


def bar(done: float, total: float, width: int = 20) -> str:
    """'[#######-------------]  35%' for done/total (clamped to [0, 1])."""
    frac = 0.0 if total <= 0 else min(1.0, max(0.0, done / total))
    filled = int(round(frac * width))
    return f"[{'#' * filled}{'-' * (width - filled)}] {frac:4.0%}"


def eta(seconds: float | None) -> str:
    """'1h02m', '3m07s', '42s', or '?' when the rate is not known yet."""
    if seconds is None or seconds != seconds or seconds < 0:
        return "?"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def update_rate(rate: float | None, chunk_rate: float, chunks_done: int) -> float:
    """The smoothed rate behind an ETA, after `chunks_done` chunks of this process (this one
    included). The first chunk pays for compilation, so its rate is only a pessimistic first
    guess (an ETA on screen at once, too long); the second chunk's replaces it outright, and
    later ones average in."""
    if rate is None or chunks_done <= 2:
        return chunk_rate
    return 0.5 * rate + 0.5 * chunk_rate
