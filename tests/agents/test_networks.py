import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from dockjax import normalization
from dockjax.agents import networks


def test_normalizer_matches_eq9():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(1000, 3)) * [1.0, 10.0, 0.0] + [5.0, -2.0, 7.0]
    act = rng.normal(size=(1000, 2))
    nz = normalization.Normalizer.from_data(obs, act, eps=1e-3)
    expected = (obs - obs.mean(0)) / (obs.std(0) + 1e-3)
    np.testing.assert_allclose(nz.normalize_obs(jnp.asarray(obs, jnp.float32)), expected,
                               rtol=1e-4, atol=1e-4)
    # A constant dimension must not blow up: eps keeps the divisor positive.
    assert np.all(np.isfinite(np.asarray(nz.normalize_obs(jnp.asarray(obs, jnp.float32)))))
    a = jnp.asarray(act[:10], jnp.float32)
    np.testing.assert_allclose(nz.denormalize_action(nz.normalize_action(a)), a, atol=1e-5)


def test_identity_normalizer_is_exact():
    nz = normalization.identity(4, 2)
    x = jnp.arange(8.0).reshape(2, 4)
    np.testing.assert_array_equal(nz.normalize_obs(x), x)
    np.testing.assert_array_equal(nz.denormalize_action(x[:, :2]), x[:, :2])


def test_actor_is_linear_output_without_squashing():
    actor = networks.Actor(action_dim=8, hidden_sizes=(16, 8))
    params = jax.jit(actor.init)(jax.random.PRNGKey(0), jnp.zeros((1, 5)))["params"]
    assert set(params) == {"hidden_0", "hidden_1", "out"}
    assert params["hidden_0"]["kernel"].shape == (5, 16)
    big = actor.apply({"params": params}, 1e3 * jnp.ones((3, 5)))
    assert big.shape == (3, 8)
    assert float(jnp.max(jnp.abs(big))) > 1.0  # a tanh head could never exceed 1
    rebuilt = networks.actor_from_params(params)
    assert rebuilt.hidden_sizes == (16, 8) and rebuilt.action_dim == 8


def test_twin_critics_are_independent():
    critic = networks.EnsembleCritic(hidden_sizes=(16, 16))
    obs, act = jnp.ones((4, 5)), jnp.ones((4, 2))
    params = jax.jit(critic.init)(jax.random.PRNGKey(0), obs, act)["params"]
    q = critic.apply({"params": params}, obs, act)
    assert q.shape == (2, 4)
    assert not np.allclose(q[0], q[1])


def test_value_nets():
    v = networks.ValueMLP(hidden_sizes=(16, 16))
    p = jax.jit(v.init)(jax.random.PRNGKey(0), jnp.zeros((1, 5)))["params"]
    assert v.apply({"params": p}, jnp.zeros((7, 5))).shape == (7,)


def test_first_critic_is_the_ensembles_first_twin():
    critic = networks.EnsembleCritic(hidden_sizes=(16, 8), num_critics=2)
    obs = jax.random.normal(jax.random.PRNGKey(1), (7, 5))
    act = jax.random.normal(jax.random.PRNGKey(2), (7, 3))
    params = critic.init(jax.random.PRNGKey(0), obs, act)["params"]
    q = critic.apply({"params": params}, obs, act)
    np.testing.assert_allclose(networks.first_critic((16, 8), params, obs, act), q[0], rtol=1e-5, atol=1e-6)
    assert not np.allclose(q[0], q[1])  # the twins differ, so the slice picked the first


class _FlaxMLP(nn.Module):
    """Our MLP written with Flax's own nn.Dense and nn.LayerNorm: the reference."""

    hidden_sizes: tuple
    out_dim: int
    layer_norm: bool

    @nn.compact
    def __call__(self, x):
        for i, size in enumerate(self.hidden_sizes):
            x = nn.Dense(size, name=f"hidden_{i}")(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"norm_{i}")(x)
            x = nn.relu(x)
        return nn.Dense(self.out_dim, name="out")(x)


class _FlaxCritic(nn.Module):
    layer_norm: bool

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        return _FlaxMLP((16, 8), 1, self.layer_norm, name="mlp")(x)[..., 0]


@pytest.mark.parametrize("rows", [1, 7, 33, 64, 4096])
def test_column_sums_are_the_sums_over_rows(rows):
    """Whatever the rows factor into (a prime count leaves blocks of one row), the two-stage sum
    is the plain one up to float summation order."""
    x = jax.random.normal(jax.random.PRNGKey(rows), (rows, 12)) + 3.0
    np.testing.assert_allclose(networks.column_sums(x), jnp.sum(x, axis=0), rtol=1e-5)
    np.testing.assert_allclose(jax.jit(networks.column_sums)(x), np.sum(np.asarray(x, np.float64), axis=0),
                               rtol=1e-5)


@pytest.mark.parametrize("layer_norm", [False, True], ids=["plain", "layer-norm"])
def test_block_summed_layers_match_flax_dense_and_layer_norm(layer_norm):
    """Our layers sum their bias and LayerNorm-scale gradients in two stages; against nn.Dense and
    nn.LayerNorm they keep the parameters (names, shapes, initial values), the forward values
    and the gradients: only the order of the sums differs."""
    obs = jax.random.normal(jax.random.PRNGKey(1), (33, 5))
    act = jax.random.normal(jax.random.PRNGKey(2), (33, 3))
    ours, ref = networks.Critic(hidden_sizes=(16, 8), layer_norm=layer_norm), _FlaxCritic(layer_norm)
    p_ref = ref.init(jax.random.PRNGKey(0), obs, act)["params"]
    p_ours = ours.init(jax.random.PRNGKey(0), obs, act)["params"]
    assert jax.tree_util.tree_structure(p_ref) == jax.tree_util.tree_structure(p_ours)
    for a, b in zip(jax.tree_util.tree_leaves(p_ref), jax.tree_util.tree_leaves(p_ours), strict=True):
        np.testing.assert_array_equal(a, b)
    # Non-zero biases, so that a dropped or misplaced bias would show in the outputs.
    p = jax.tree_util.tree_map(lambda x: x + 0.1, p_ref)

    def loss(model, params, o, a):
        return jnp.sum(jnp.sin(model.apply({"params": params}, o, a)))

    np.testing.assert_allclose(ours.apply({"params": p}, obs, act), ref.apply({"params": p}, obs, act),
                               rtol=1e-6, atol=1e-6)
    g_ref = jax.grad(loss, argnums=(1, 2, 3))(ref, p, obs, act)
    g_ours = jax.grad(loss, argnums=(1, 2, 3))(ours, p, obs, act)
    for a, b in zip(jax.tree_util.tree_leaves(g_ref), jax.tree_util.tree_leaves(g_ours), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    sums = [x for path, x in jax.tree_util.tree_flatten_with_path(g_ref[0])[0]
            if "bias" in jax.tree_util.keystr(path) or "scale" in jax.tree_util.keystr(path)]
    assert len(sums) == (4 if layer_norm else 0) + 3
    assert all(float(jnp.max(jnp.abs(b))) > 0 for b in sums)  # the sums compared are real
    # The twins, vmapped over their parameters, take the same path.
    twins = networks.EnsembleCritic(hidden_sizes=(16, 8), layer_norm=layer_norm)
    pt = twins.init(jax.random.PRNGKey(0), obs, act)["params"]
    g_twins = jax.grad(lambda q: jnp.sum(jnp.sin(twins.apply({"params": q}, obs, act))))(pt)
    g_first = jax.grad(loss, argnums=1)(
        ref, jax.tree_util.tree_map(lambda x: x[0], pt["critics"]), obs, act)
    for a, b in zip(jax.tree_util.tree_leaves(g_first),
                    jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[0], g_twins["critics"])),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
