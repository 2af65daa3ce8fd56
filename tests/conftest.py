import os

# XLA:CPU's reading back of a large executable from JAX's persistent compilation cache can
# crash the process (SIGSEGV/SIGABRT inside deserialize_executable), so the suite does not use
# that cache unless asked: DOCKJAX_TEST_CACHE_DIR=DIR shares compiled programs across runs of
# the suite on a developer's machine, at that risk. Within one run, tests share compiled
# programs through session fixtures.
_CACHE = os.environ.get("DOCKJAX_TEST_CACHE_DIR", "")
os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
if _CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")

import jax  # noqa: E402

if _CACHE:
    jax.config.update("jax_compilation_cache_dir", _CACHE)
