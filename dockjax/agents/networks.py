"""Flax modules shared by the learners.

The `Actor` is the one policy network of the whole pipeline: BC, TD3BC, IQL and PPO all create,
read and write the same parameter pytree `{"hidden_0": ..., "hidden_1": ..., "out": ...}`, so an
offline-trained actor can be handed to PPO unchanged. It maps normalised observations to
normalised actions, with no squashing: the dataset's normalised actions are not confined to
[-1, 1], and a tanh would bias the regression toward the bounds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from dockjax.policy import layer_names

_ACTIVATIONS = {
    "relu": nn.relu,
    "leaky_relu": nn.leaky_relu,
    "tanh": nn.tanh,
    "elu": nn.elu,
    "gelu": nn.gelu,
    "silu": nn.silu,
}


# Every dense layer and LayerNorm here sums its bias (and scale) gradients over a batch's rows in
# two stages (`column_sums`), not as XLA's one column reduction: the same numbers up to float
# summation order. On an H100 with LayerNorm critics, one-stage reductions took 252 of a TD3BC
# update's 547 µs. Against the same sums as GEMMs of ones, the two stages ran a TD3BC update in
# 338 µs instead of 391, IQL's in 183 instead of 242 (BENCHMARKS.md, where an offline update's
# time goes).


def column_sums(x):
    """The sum over the rows of a (rows, features) array, in two stages: blocks of about
    sqrt(rows) rows first, then the blocks' sums. One stage leaves one output per feature to
    spread over the card; the first of two has rows / block times more. The barrier keeps XLA
    from merging the stages back into one reduction."""
    rows, features = x.shape
    block = max(d for d in range(1, math.isqrt(rows) + 1) if rows % d == 0)
    partial = jnp.sum(x.reshape(rows // block, block, features), axis=1)
    return jnp.sum(jax.lax.optimization_barrier(partial), axis=0)


@jax.custom_vjp
def _add_bias(y, bias):
    return y + bias


def _add_bias_fwd(y, bias):
    return y + bias, None


def _add_bias_bwd(_, g):
    return g, column_sums(g.reshape(-1, g.shape[-1]))


_add_bias.defvjp(_add_bias_fwd, _add_bias_bwd)


class BlockSumDense(nn.Module):
    """nn.Dense's layer (the same parameters, initialisers and forward values) whose bias
    gradient is `column_sums`'. Only the backward pass differs, up to float summation order."""

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        y = jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
        return _add_bias(y, bias)


@jax.custom_vjp
def _affine(xhat, scale, bias):
    return xhat * scale + bias


def _affine_fwd(xhat, scale, bias):
    return xhat * scale + bias, (xhat, scale)


def _affine_bwd(residuals, g):
    # LayerNorm's scale and bias gradients are sums over every row, as a dense bias's is.
    xhat, scale = residuals
    features = g.shape[-1]
    g2, x2 = g.reshape(-1, features), xhat.reshape(-1, features)
    return g * scale, column_sums(g2 * x2), column_sums(g2)


_affine.defvjp(_affine_fwd, _affine_bwd)


class BlockSumLayerNorm(nn.Module):
    """nn.LayerNorm (the same parameters and, up to rounding, forward values) whose scale and
    bias gradients are `column_sums`'."""

    @nn.compact
    def __call__(self, x):
        xhat = nn.LayerNorm(use_bias=False, use_scale=False, name="normalize")(x)
        scale = self.param("scale", nn.initializers.ones_init(), (x.shape[-1],))
        bias = self.param("bias", nn.initializers.zeros_init(), (x.shape[-1],))
        return _affine(xhat, scale, bias)


def get_activation(name: str):
    try:
        return _ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; known: {sorted(_ACTIVATIONS)}") from None


class MLP(nn.Module):
    """Dense stack; layers are named so that parameter paths are stable and readable.

    `layer_norm` puts a LayerNorm between each hidden layer and its activation (as ReBRAC and
    RLPD do in their critics): it bounds the features a critic extrapolates from, so Q cannot
    grow without bound on actions or states outside the data."""

    hidden_sizes: Sequence[int]
    out_dim: int
    activation: str = "relu"
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        act = get_activation(self.activation)
        for i, size in enumerate(self.hidden_sizes):
            x = BlockSumDense(size, name=f"hidden_{i}")(x)
            if self.layer_norm:
                x = BlockSumLayerNorm(name=f"norm_{i}")(x)
            x = act(x)
        return BlockSumDense(self.out_dim, name="out")(x)


class Actor(nn.Module):
    """Deterministic policy: normalised obs -> normalised action (linear output)."""

    action_dim: int
    hidden_sizes: Sequence[int] = (512, 256)

    @nn.compact
    def __call__(self, obs):
        x = obs
        for i, size in enumerate(self.hidden_sizes):
            x = nn.relu(BlockSumDense(size, name=f"hidden_{i}")(x))
        return BlockSumDense(self.action_dim, name="out")(x)


def actor_shapes(hidden_sizes: Sequence[int], obs_dim: int, act_dim: int):
    """A fresh `Actor`'s parameters as jax.ShapeDtypeStructs: those of every policy file of
    these layers, for compiling a program before the policy exists."""
    actor = Actor(action_dim=int(act_dim), hidden_sizes=tuple(hidden_sizes))
    return jax.eval_shape(lambda k: actor.init(k, jnp.zeros((1, int(obs_dim))))["params"],
                          jax.random.PRNGKey(0))


def actor_from_params(actor_params) -> Actor:
    """Rebuild the `Actor` definition from its parameter shapes, so that a policy file or a
    checkpoint does not need to carry the architecture separately."""
    *hidden_layers, _ = layer_names(actor_params)
    hidden = [int(actor_params[name]["kernel"].shape[-1]) for name in hidden_layers]
    act_dim = int(actor_params["out"]["kernel"].shape[-1])
    return Actor(action_dim=act_dim, hidden_sizes=tuple(hidden))


class Critic(nn.Module):
    """Q(s, a): concat(obs, action) -> scalar."""

    hidden_sizes: Sequence[int] = (512, 256)
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden_sizes, 1, layer_norm=self.layer_norm, name="mlp")(x)[..., 0]


class EnsembleCritic(nn.Module):
    """`num_critics` independent critics evaluated in one vectorised call.

    Output has a leading ensemble axis: shape (num_critics, *batch). Vectorising over parameters
    (instead of two submodules) keeps one fused kernel per layer for the twin Q of TD3/IQL.
    """

    hidden_sizes: Sequence[int] = (512, 256)
    num_critics: int = 2
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs, action):
        ensemble = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden_sizes, self.layer_norm, name="critics")(obs, action)


def first_critic(hidden_sizes, ensemble_params, obs, action, layer_norm: bool = False):
    """Q1 alone, from an `EnsembleCritic`'s parameters: TD3's actor loss needs only the first
    twin, and slicing the stacked parameters skips the second twin's forward pass."""
    params = jax.tree_util.tree_map(lambda x: x[0], ensemble_params["critics"])
    critic = Critic(hidden_sizes=tuple(hidden_sizes), layer_norm=layer_norm)
    return critic.apply({"params": params}, obs, action)


class ValueMLP(nn.Module):
    """State value V(s) -> scalar. IQL uses 512-256 ReLU; PPO uses 3x128 LeakyReLU."""

    hidden_sizes: Sequence[int] = (512, 256)
    activation: str = "relu"
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden_sizes, 1, self.activation, layer_norm=self.layer_norm,
                   name="mlp")(obs)[..., 0]

