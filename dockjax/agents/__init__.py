"""Learners that share one Flax actor: behaviour cloning, TD3BC, IQL, PPO."""
