"""Behaviour cloning's init and update against a reference computation of its loss and of
Adam's first step. (Its fit of a linear policy is in test_td3bc.py, next to TD3BC's.)"""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import struct

from dockjax.agents import bc
from dockjax.agents.networks import Actor


def _config(**over):
    c = bc.default_config()
    c.hidden_sizes, c.lr = (16, 8), 1e-3
    c.update(over)
    return ml_collections.FrozenConfigDict(c)


@struct.dataclass
class Batch:
    """What BC reads of a batch of transitions."""

    observations: jax.Array
    actions: jax.Array


def _batch(linear_data, n=64):
    return Batch(jnp.asarray(linear_data.observations[:n]), jnp.asarray(linear_data.actions[:n]))


def test_init_builds_the_configured_actor(linear_data):
    state = bc.init(_config(), jax.random.PRNGKey(0), linear_data.obs_dim, linear_data.act_dim)
    shapes = {k: v["kernel"].shape for k, v in state.actor_params.items()}
    assert shapes == {"hidden_0": (6, 16), "hidden_1": (16, 8), "out": (8, 3)}
    assert int(state.step) == 0
    # The learning rate does not enter the parameters; the key does.
    other_lr = bc.init(_config(lr=0.1), jax.random.PRNGKey(0), 6, 3)
    other_key = bc.init(_config(), jax.random.PRNGKey(1), 6, 3)
    for a, b in zip(jax.tree.leaves(state.actor_params), jax.tree.leaves(other_lr.actor_params),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(state.actor_params["out"]["kernel"], other_key.actor_params["out"]["kernel"])


def test_update_is_one_adam_step_on_the_mse(linear_data):
    config = _config()
    batch = _batch(linear_data)
    state = bc.init(config, jax.random.PRNGKey(0), linear_data.obs_dim, linear_data.act_dim)
    actor = Actor(action_dim=linear_data.act_dim, hidden_sizes=(16, 8))

    def mse(params):
        pred = actor.apply({"params": params}, batch.observations)
        return jnp.mean((pred - batch.actions) ** 2)

    loss_and_grad = jax.jit(jax.value_and_grad(mse))
    ref_loss, ref_grad = loss_and_grad(state.actor_params)
    new, metrics = jax.jit(bc.update, static_argnums=0)(config, state, batch)
    assert float(metrics["bc_mse"]) == pytest.approx(float(ref_loss), rel=1e-5)
    assert int(new.step) == 1
    # Adam's first step moves each parameter by lr against its gradient's sign.
    for old, upd, g in zip(jax.tree.leaves(state.actor_params), jax.tree.leaves(new.actor_params),
                           jax.tree.leaves(ref_grad), strict=True):
        big = np.abs(np.asarray(g)) > 1e-4
        np.testing.assert_allclose(np.asarray(upd - old)[big], -config.lr * np.sign(g)[big],
                                   rtol=1e-3)
    # ...and it lowers the loss on the batch it was taken on.
    assert float(loss_and_grad(new.actor_params)[0]) < float(ref_loss)
