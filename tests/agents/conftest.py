"""Shared synthetic data for the agent tests: a known linear behaviour policy a = W s + b."""

import numpy as np
import pytest


class LinearPolicyData:
    def __init__(self, obs_dim=6, act_dim=3, n=4096, seed=0):
        rng = np.random.default_rng(seed)
        self.W = rng.normal(size=(act_dim, obs_dim)).astype(np.float32) * 0.5
        self.b = rng.normal(size=(act_dim,)).astype(np.float32)
        # Non-standardised states so that the normaliser does real work.
        scale = rng.uniform(0.5, 5.0, size=obs_dim).astype(np.float32)
        shift = rng.normal(size=obs_dim).astype(np.float32) * 3.0
        self.sample_states = lambda m, r: (r.normal(size=(m, obs_dim)) * scale + shift).astype(
            np.float32
        )
        obs = self.sample_states(n, rng)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.observations = obs
        self.actions = self.policy(obs)
        self.rewards = rng.normal(size=(n,)).astype(np.float32)
        self.next_observations = self.sample_states(n, rng)
        self.terminated = np.zeros((n,), np.float32)
        self.held_out = self.sample_states(512, np.random.default_rng(seed + 1))

    def policy(self, obs):
        return obs @ self.W.T + self.b

    def transitions(self):
        from dockjax.data import transitions as table

        # The critics see the actor's observation here (no sensor noise in this data).
        n = len(self.rewards)
        returns = table.discounted_returns(self.rewards, self.terminated, np.zeros(n), 0.99)
        return table.make(
            self.observations, self.actions, self.rewards, self.next_observations,
            self.terminated, critic_observations=self.observations,
            next_critic_observations=self.next_observations, mc_returns=returns,
        )


@pytest.fixture(scope="session")
def linear_data():
    return LinearPolicyData()
