"""dockjax: quadrotor aerial docking, expert data, offline RL and PPO fine-tuning in JAX/MJX."""

import contextlib as _contextlib
import sys as _sys

# MJX prints two lines to stdout at import when its optional Warp backend is missing; keep
# stdout clean for machine-read output (`python -m dockjax.evaluate --json`).
with _contextlib.redirect_stdout(_sys.stderr):
    from mujoco import mjx as _mjx  # noqa: F401

__version__ = "0.1.0"
