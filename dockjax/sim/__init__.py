"""The docking world: MJCF builder, thrust-omega controller, per-env true dynamics, and the
MJX env."""

from dockjax.sim.config import default_config, parse_overrides, validate
from dockjax.sim.dynamics import Dynamics
from dockjax.sim.env import ACTION_SIZE, FAILURE_NAMES, OBS_SIZE, DockingEnv, SimState, State

__all__ = [
    "ACTION_SIZE",
    "Dynamics",
    "FAILURE_NAMES",
    "OBS_SIZE",
    "DockingEnv",
    "SimState",
    "State",
    "default_config",
    "parse_overrides",
    "validate",
]
