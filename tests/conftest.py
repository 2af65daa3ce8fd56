import os

import numpy as np

# XLA:CPU's reading back of a large executable from JAX's persistent compilation cache can
# crash the process (SIGSEGV/SIGABRT inside deserialize_executable), so the suite does not use
# that cache unless asked: DOCKJAX_TEST_CACHE_DIR=DIR shares compiled programs across runs of
# the suite on a developer's machine, at that risk. Within one run, tests share compiled
# programs through session fixtures and the in-memory cache below.
_CACHE = os.environ.get("DOCKJAX_TEST_CACHE_DIR", "")
os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
if _CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")

import jax  # noqa: E402

if _CACHE:
    jax.config.update("jax_compilation_cache_dir", _CACHE)


def _keep_executables_in_memory() -> bool:
    """XLA executables kept for the test process under the key JAX's persistent cache would
    file them by, so that a program traced again (a new closure, another env object of the same
    config) reuses the executable compiled first, as the persistent cache would, without its
    round trip through serialization. False, changing nothing, where JAX's internals differ."""
    try:
        from jax._src import cache_key, compiler
        compile_fresh = compiler.backend_compile_and_load
    except (ImportError, AttributeError):
        return False
    kept = {}

    def compile_and_load(backend, module, executable_devices, options, host_callbacks):
        if host_callbacks:  # callbacks are baked into the executable: never shared
            return compile_fresh(backend, module, executable_devices, options, host_callbacks)
        try:
            key = cache_key.get(module, np.array(list(executable_devices)), options, backend)
        except Exception:  # a module the key cannot be computed for: compile as usual
            return compile_fresh(backend, module, executable_devices, options, host_callbacks)
        if key not in kept:
            kept[key] = compile_fresh(backend, module, executable_devices, options, host_callbacks)
        return kept[key]

    compiler.backend_compile_and_load = compile_and_load
    return True


if not _CACHE:
    _keep_executables_in_memory()
