import os
import subprocess
import sys

import pytest

from dockjax import memory_maps

LINUX = os.path.exists("/proc/self/maps")


def test_crowded_compares_the_count_with_the_limit(monkeypatch):
    monkeypatch.setattr(memory_maps, "limit", lambda: 1000)
    monkeypatch.setattr(memory_maps, "count", lambda: 600)
    assert memory_maps.crowded() and not memory_maps.crowded(0.7)


def test_without_proc_nothing_is_crowded(monkeypatch):
    monkeypatch.setattr(memory_maps, "_MAPS_FILE", "/nonexistent/maps")
    monkeypatch.setattr(memory_maps, "_LIMIT_FILE", "/nonexistent/max_map_count")
    assert memory_maps.count() == 0 and memory_maps.limit() == memory_maps.DEFAULT_LIMIT
    assert not memory_maps.crowded()


# Run alone: the test process keeps every executable it compiled (conftest), which is what is
# to be let go here.
_PROBE = """
import jax, jax.numpy as jnp
from dockjax import memory_maps

@jax.jit
def many_kernels(x):  # sorts do not fuse: a kernel each
    return sum(jnp.sort(jnp.sin(x * i)) for i in range(1, 40))

jax.block_until_ready(jax.jit(lambda x: jnp.sort(x + 1))(jnp.arange(7.0)))  # runtime set up
memory_maps.release_programs()
before = memory_maps.count()
jax.block_until_ready(many_kernels(jnp.arange(7.0)))
held = memory_maps.count()
memory_maps.release_programs()
print(before, held, memory_maps.count())
"""


@pytest.mark.skipif(not LINUX, reason="counts mappings through /proc")
def test_released_programs_give_their_mappings_back():
    """A program of many kernels adds mappings while JAX keeps it for later calls, and
    releasing the programs takes them away again."""
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                         check=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    before, held, after = map(int, out.stdout.split()[-3:])
    assert held - before >= 40, (before, held)
    assert held - after >= 0.8 * (held - before), (before, held, after)
