"""dockjax: quadrotor aerial docking, expert data, offline RL and PPO fine-tuning in JAX/MJX."""

import contextlib as _contextlib
import io as _io
import os as _os
import sys as _sys

# XLA's C++ log, which JAX reads when it first logs: its errors include a "Very slow compile?
# ... file a bug" block for every MJX program that takes over a minute or two to compile on a
# CPU, which is expected here, not a bug. Level 3 keeps only fatal messages; a user who set
# TF_CPP_MIN_LOG_LEVEL (e.g. to 0) keeps theirs.
_os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

# XLA:GPU lets the independent kernels of a CUDA graph run side by side with this flag. The
# learners' updates and the simulator's step are chains of small kernels: on an H100 it took a
# TD3BC update from 394 to 338 µs and the simulator from 503 k to 539 k env-steps/s at 1000
# envs (BENCHMARKS.md). It changes when kernels run, not what they compute. XLA reads its flags
# when JAX first starts a backend, so this holds for whatever runs after `import dockjax`; a
# user's own setting of the flag in XLA_FLAGS is kept.
_CONCURRENT_GRAPHS = "--xla_gpu_graph_enable_concurrent_region"
if _CONCURRENT_GRAPHS not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {_CONCURRENT_GRAPHS}=true".strip()

# MJX prints two lines to stdout at import when its optional Warp backend is not installed,
# which dockjax does not use. Those two are dropped; anything else MJX prints (Warp present but
# broken, say) goes to stderr, keeping stdout clean for machine-read output (`--json`).
_WARP_ABSENT = ("Failed to import warp: No module named 'warp'",
                "Failed to import mujoco_warp: No module named 'warp'")
_printed = _io.StringIO()
with _contextlib.redirect_stdout(_printed):
    from mujoco import mjx as _mjx  # noqa: F401
for _line in _printed.getvalue().splitlines():
    if _line.strip() not in _WARP_ABSENT:
        print(_line, file=_sys.stderr)

__version__ = "0.1.0"
