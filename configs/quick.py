"""A small config that finishes on a 2-core CPU in a few minutes."""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    c.num_envs = 16
    c.episode_steps = 400
    c.chunk_steps = 100
    return c
