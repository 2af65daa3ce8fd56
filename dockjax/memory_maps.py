"""How close this process is to the kernel's limit on memory mappings.

XLA:CPU loads each kernel of an executable into pages of its own: one MJX env program holds
about 2,000 mappings while it is alive. Linux ends a process that asks for more than
`vm.max_map_count` (65,530 by default) with an abort from inside the next compile, so a long
CPU process that keeps every program it compiled (a notebook, the pipeline, a test run) must let
old ones go before it gets there. On a GPU the kernels live on the device and the count stays
low; where `/proc` is missing (not Linux) nothing is ever crowded.
"""

from __future__ import annotations

import gc

import jax

_LIMIT_FILE = "/proc/sys/vm/max_map_count"
_MAPS_FILE = "/proc/self/maps"
DEFAULT_LIMIT = 65530


def count() -> int:
    """The mappings this process holds now (0 where /proc cannot tell)."""
    try:
        with open(_MAPS_FILE, "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def limit() -> int:
    try:
        with open(_LIMIT_FILE) as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return DEFAULT_LIMIT


def crowded(fraction: float = 0.5) -> bool:
    """Whether the process holds more than `fraction` of the mappings it may hold: past half,
    one more stage's programs could reach the limit."""
    return count() > fraction * limit()


def release_programs() -> None:
    """Drops every compiled program JAX keeps for later calls, so that their pages go back;
    what is called again compiles again."""
    jax.clear_caches()
    gc.collect()
