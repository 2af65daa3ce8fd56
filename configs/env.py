"""The docking world's config (SPEC.md §1-§5); every field is documented at its default."""

from dockjax.sim.config import default_config


def get_config():
    return default_config()
