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
