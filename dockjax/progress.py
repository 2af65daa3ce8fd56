"""Progress lines a person can read at a glance: a text bar, rate and ETA, one line per
chunk of work (a log file stays readable; no terminal control codes)."""

from __future__ import annotations

import collections
import contextlib
import time
from collections.abc import Callable

import jax
import numpy as np

from dockjax import memory_maps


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


@contextlib.contextmanager
def compiling(what: str, log: Callable[[str], None] | None = print):
    """'compiling WHAT ...' before the block and 'compiled WHAT in N s' after it, so that a
    long compile (MJX programs take minutes on a CPU) is not a silent pause. `log` None: quiet."""
    if log is None:
        yield
        return
    log(f"compiling {what} ...")
    t0 = time.perf_counter()
    yield
    log(f"compiled {what} in {time.perf_counter() - t0:.1f} s")


def _signature(args) -> tuple:
    """What a compiled program is keyed on: the tree and each leaf's shape, dtype and weak type
    (a compiled executable refuses any other). Placement is left out: these programs run on
    the default device (a sharded caller passes its own jitted wrapper, which has no `lower`)."""
    leaves, tree = jax.tree.flatten(args)
    return tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__)),
                        bool(getattr(x, "weak_type", False))) for x in leaves)


_COMPILED: collections.OrderedDict = collections.OrderedDict()


def compiled(jitted, args: tuple, what: str, log: Callable[[str], None] | None = print,
             static_argnums: tuple[int, ...] = ()):
    """`jitted`, its program for `args` compiled here, between `compiling`'s lines: a function
    of the same arguments that runs that executable for arguments like `args` (the same static
    ones, traced ones of the same types) and calls `jitted` itself for any other. The
    executable is kept, so asking again for the same types gives it back without a line.
    `log` None, or a function that cannot be lowered (a sharded wrapper), gives `jitted`
    itself: its first call compiles, silently."""
    if log is None or not hasattr(jitted, "lower"):
        return jitted
    static = tuple(sorted(static_argnums))
    traced = lambda a: tuple(x for i, x in enumerate(a) if i not in static)
    key = (id(jitted), tuple(args[i] for i in static), _signature(traced(args)))
    hit = _COMPILED.get(key)
    if hit is None or hit[0] is not jitted:  # an id can be reused once its function is gone
        with compiling(what, log):
            hit = (jitted, jitted.lower(*args).compile())
        _COMPILED[key] = hit
        # A bound like jit's own caches, and a CPU process's room for mappings (memory_maps).
        while len(_COMPILED) > 32 or (len(_COMPILED) > 1 and memory_maps.crowded()):
            _COMPILED.popitem(last=False)
    _COMPILED.move_to_end(key)
    exe = hit[1]

    def call(*a):
        same = (len(a) == len(args) and all(a[i] == args[i] for i in static)
                and _signature(traced(a)) == key[2])
        return exe(*traced(a)) if same else jitted(*a)

    return call
