import jax
import jax.numpy as jnp
import numpy as np

from dockjax import normalization, policy
from dockjax.agents import iql, offline_train
from dockjax.data import transitions as table


def test_default_config():
    c = iql.default_config()
    assert (c.expectile, c.beta, c.batch_size, c.tau, c.gamma, c.max_weight) == (
        0.7, 3.0, 1024, 0.005, 0.99, 100.0)
    assert c.actor_lr == c.critic_lr == c.value_lr == 3e-4


def test_expectile_loss_by_hand():
    diffs = jnp.array([1.0, -2.0])
    assert np.isclose(float(iql.expectile_loss(diffs, 0.7)), (0.7 * 1 + 0.3 * 4) / 2)
    # tau = 0.5 is half the MSE; the loss is asymmetric otherwise.
    assert np.isclose(float(iql.expectile_loss(diffs, 0.5)), 0.5 * (1 + 4) / 2)
    assert np.isclose(float(iql.expectile_loss(jnp.array([-1.0]), 0.9)), 0.1)
    assert np.isclose(float(iql.expectile_loss(jnp.array([1.0]), 0.9)), 0.9)


def test_awr_weights_are_clipped():
    w = iql.awr_weights(jnp.array([-1.0, 0.0, 0.1, 1e4]), 3.0, 100.0)
    np.testing.assert_allclose(w, [np.exp(-3.0), 1.0, np.exp(0.3), 100.0], rtol=1e-6)


def test_iql_learns_policy_and_value(linear_data):
    c = iql.default_config()
    c.hidden_sizes, c.batch_size = (32, 32), 256
    c.actor_lr = c.critic_lr = c.value_lr = 1e-3
    nz = normalization.from_data(linear_data.observations, linear_data.actions)
    tr = table.normalize(linear_data.transitions(), nz)
    state = iql.init(c, jax.random.PRNGKey(0), linear_data.obs_dim, linear_data.act_dim, nz)
    state, m = offline_train.train_chunk(iql.update, c, state, tr, 500)
    assert set(m) >= {"value_loss", "critic_loss", "actor_loss", "q_mean"}
    assert all(np.isfinite(float(v)) for v in m.values())
    # Deterministic data: every action is the behaviour action, so AWR still clones it.
    pred = policy.act(state.actor_params, nz, linear_data.held_out)
    rel = np.mean((np.asarray(pred) - linear_data.policy(linear_data.held_out)) ** 2)
    assert rel / np.var(linear_data.actions) < 0.02
