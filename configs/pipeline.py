"""The main job's config at paper scale. Until the learners land, the job is a batched
flight of the simulator: B approaches A under the position/attitude cascade."""

import ml_collections

from dockjax import flight
from dockjax.sim.config import default_config as env_config


def get_config():
    c = ml_collections.ConfigDict()
    c.env = env_config()
    c.flight = flight.default_config()
    c.seed = 0
    c.num_envs = 4096  # episodes flown side by side in one vmapped scan
    c.episode_steps = 2000  # control steps per flight (10 s at 200 Hz)
    c.chunk_steps = 200  # steps per jitted chunk between progress lines
    c.approach_speed = 0.25  # m/s: B's goal speed toward the docked pose (SPEC §6)
    return c
