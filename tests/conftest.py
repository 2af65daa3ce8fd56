import os

import numpy as np
import pytest

# XLA:CPU's reading back of a large executable from JAX's persistent compilation cache can
# crash the process (SIGSEGV/SIGABRT inside deserialize_executable), so the suite does not use
# that cache unless asked: DOCKJAX_TEST_CACHE_DIR=DIR shares compiled programs across runs of
# the suite on a developer's machine, at that risk. Within one run, tests share compiled
# programs through session fixtures and the in-memory cache below.
_CACHE = os.environ.get("DOCKJAX_TEST_CACHE_DIR", "")
# Workers side by side (pyproject's addopts): on a GPU each would otherwise take most of its memory.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
# Compiling is most of the suite's time on a CPU, and its programs run on tiny batches: XLA:CPU's
# older emitters compile an env program in 8 s instead of 13 s on 2 cores, with fewer kernels
# and the same results, and LLVM's -O0 takes the whole suite from 575 s (-O1) to 462 s on 2
# cores. At -O0 two programs of one computation can differ in the last bits, so tests compare
# their floats within a few ulps (tests/numerics.py). Set for the workers and every subprocess a
# test starts, after a developer's own XLA_FLAGS.
_FAST_COMPILE = ("--xla_cpu_use_fusion_emitters=false --xla_llvm_disable_expensive_passes=true "
                 "--xla_backend_optimization_level=0")
if _FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()
if _CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")

import jax  # noqa: E402

from dockjax import memory_maps  # noqa: E402

if _CACHE:
    jax.config.update("jax_compilation_cache_dir", _CACHE)


# True while a test marked `optimized` runs: its programs compile at LLVM's -O1 (not under
# DOCKJAX_TEST_CACHE_DIR, which leaves the compile alone). That is for the few tests whose time
# goes into running a program thousands of times rather than into compiling it: the critics'
# three training tests take 16 s at -O1 and 41 s at -O0 on 2 cores, while whole files of other
# tests run 2-35 % slower at -O1 (test_evaluate, test_amp, test_brax_contract, the offline
# learners').
_OPTIMIZED = [False]


def _keep_executables_in_memory() -> dict:
    """XLA executables kept for the test process under the key JAX's persistent cache would
    file them by, so that a program traced again (a new closure, another env object of the same
    config) reuses the executable compiled first, as the persistent cache would, without its
    round trip through serialization; returns the dict that keeps them (an unused one,
    changing nothing, where JAX's internals differ)."""
    try:
        from jax._src import cache_key, compiler
        compile_fresh = compiler.backend_compile_and_load
    except (ImportError, AttributeError):
        return {}
    kept = {}
    fresh = [0]

    def compile_and_load(backend, module, executable_devices, options, host_callbacks):
        if _OPTIMIZED[0]:
            options.executable_build_options.debug_options.xla_backend_optimization_level = 1
        if host_callbacks:  # callbacks are baked into the executable: never shared
            return compile_fresh(backend, module, executable_devices, options, host_callbacks)
        try:
            key = cache_key.get(module, np.array(list(executable_devices)), options, backend)
        except Exception:  # a module the key cannot be computed for: compile as usual
            return compile_fresh(backend, module, executable_devices, options, host_callbacks)
        if key not in kept:
            fresh[0] += 1
            # The kept ones go first when crowded (memory_maps says why). Counting the mappings
            # reads /proc/self/maps, about 30 ms at 20,000 of them, so every 8th compile asks:
            # 8 env programs add some 16,000 mappings, which 40 % of the limit leaves room for.
            if fresh[0] % 8 == 0 and memory_maps.crowded(0.4):
                kept.clear()
            kept[key] = compile_fresh(backend, module, executable_devices, options, host_callbacks)
        return kept[key]

    compiler.backend_compile_and_load = compile_and_load
    return kept


_KEPT = {} if _CACHE else _keep_executables_in_memory()


@pytest.fixture(autouse=True)
def _optimization_level(request):
    _OPTIMIZED[0] = request.node.get_closest_marker("optimized") is not None
    yield
    _OPTIMIZED[0] = False


@pytest.fixture(autouse=True)
def _room_for_programs():
    """After a test, every compiled program goes once the worker holds half the memory
    mappings Linux allows a process: XLA:CPU maps each kernel in pages of its own, and past
    the limit the next compile aborts the worker. Later tests compile again what they need."""
    yield
    if memory_maps.crowded():
        _KEPT.clear()
        memory_maps.release_programs()


# Files whose compiles take minutes on a CPU go to the workers first, so that the run does not
# end waiting on one of them started last.
SLOW_FIRST = ("test_runner.py", "test_notebook.py", "test_sharding.py", "test_brax_contract.py",
              "test_evaluate.py", "test_ppo.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))  # stable: order kept within


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker a core, at most four (each holds its own compiled programs)."""
    return max(1, min(os.cpu_count() or 1, 4))
