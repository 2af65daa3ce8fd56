"""dockjax: quadrotor aerial docking, expert data, offline RL and PPO fine-tuning in JAX/MJX."""

__version__ = "0.1.0"
