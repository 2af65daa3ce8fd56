"""The hand-rounded bfloat16 operands of scripts/bf16_operands_cpu.py: the study's method."""

import importlib.util
import os

import flax.linen as nn
import jax
import jax.numpy as jnp

_PATH = os.path.join(os.path.dirname(__file__), "..", "..", "scripts", "bf16_operands_cpu.py")
_spec = importlib.util.spec_from_file_location("bf16_operands_cpu", _PATH)
study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study)


def test_patched_dot_rounds_operands_forward_and_backward():
    study._self_check()


def test_flax_dense_gradients_use_rounded_operands_and_patch_is_undone():
    before = jax.lax.dot_general
    layer = nn.Dense(7)
    x = jax.random.normal(jax.random.PRNGKey(1), (32, 5))
    params = layer.init(jax.random.PRNGKey(2), x)
    loss = lambda p, x: jnp.sum(jnp.sin(layer.apply(p, x)))
    with study.bf16_operands():
        g_bf16 = jax.jit(jax.grad(loss))(params, x)
    assert jax.lax.dot_general is before
    g_f32 = jax.grad(loss)(params, x)
    # The reference: the same layer by hand, the cotangent and both operands rounded.
    r = study._round
    w, b = params["params"]["kernel"], params["params"]["bias"]
    hi = jax.lax.Precision.HIGHEST
    y = jnp.dot(r(x), r(w), precision=hi) + b
    dw = jnp.dot(r(x).T, r(jnp.cos(y)), precision=hi)
    assert jnp.allclose(g_bf16["params"]["kernel"], dw, atol=1e-5)
    assert not jnp.allclose(g_f32["params"]["kernel"], dw, atol=1e-5)
