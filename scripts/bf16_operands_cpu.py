"""Does TD3BC still learn with bfloat16 GEMM operands? A CPU study, ahead of a GPU visit.

`matmul_precision=BF16_BF16_F32` asks a GPU for bfloat16 operands with float32 accumulation in
every matmul of the update. The CPU ignores that dot algorithm, so on the CPU the option trains
in float32 and says nothing about learning. Here the rounding is done by hand instead: while
the chunk is traced, `jax.lax.dot_general` (what Flax's Dense calls) is replaced by a version
that rounds both operands to bfloat16 and multiplies in float32, and whose backward pass rounds
the cotangent and the saved operands the same way, which is what the GPU does in all three GEMMs
of a layer. Products of two bfloat16 values are exact in float32, so only the summation order
differs from the card's.

One variant per process (the jit cache does not see the patch):

    python scripts/bf16_operands_cpu.py --dataset DIR --out DIR --variant float32|bf16 \
        [--updates 20000 --batch 256 --seed 0]

It trains TD3BC as `configs/pipeline_alpha025.py` sets it up (alpha 0.25), at `--batch`, and
exports `DIR/td3bc_VARIANT.npz`; evaluate it with `python -m dockjax.evaluate --checkpoint=...
--episodes=N --noise --json`. The CPU scale (64 episodes, batch
256, 20k updates) is that of `policies/td3bc_a025_cpu_64ep.npz`, not the paper's.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp


def _round(x):
    return x.astype(jnp.bfloat16).astype(jnp.float32)


@functools.cache
def _bf16_operand_dot(dimension_numbers, orig):
    dot = lambda a, b: orig(a, b, dimension_numbers, precision=jax.lax.Precision.HIGHEST)

    @jax.custom_vjp
    def f(lhs, rhs):
        return dot(_round(lhs), _round(rhs))

    def fwd(lhs, rhs):
        lr, rr = _round(lhs), _round(rhs)
        return dot(lr, rr), (lr, rr)

    def bwd(res, g):
        # The backward GEMMs of the same dot, on the rounded operands and a rounded cotangent.
        _, vjp = jax.vjp(dot, *res)
        return vjp(_round(g))

    f.defvjp(fwd, bwd)
    return f


@contextlib.contextmanager
def bf16_operands():
    """While active, `jax.lax.dot_general` of float32 arrays uses bfloat16 operands."""
    orig = jax.lax.dot_general

    def patched(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, **kw):
        if lhs.dtype == jnp.float32 and rhs.dtype == jnp.float32 and not kw:
            dn = tuple(tuple(tuple(d) for d in part) for part in dimension_numbers)
            return _bf16_operand_dot(dn, orig)(lhs, rhs)
        return orig(lhs, rhs, dimension_numbers, precision=precision,
                    preferred_element_type=preferred_element_type, **kw)

    jax.lax.dot_general = patched
    try:
        yield
    finally:
        jax.lax.dot_general = orig


def _self_check():
    # The patched dot must equal the float32 dot of rounded operands, forward and backward.
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(k1, (64, 33))
    w = jax.random.normal(k2, (33, 17))
    g = jax.random.normal(k3, (64, 17))
    dn = (((1,), (0,)), ((), ()))
    with bf16_operands():
        y, vjp = jax.vjp(lambda a, b: jax.lax.dot_general(a, b, dn), x, w)
        dx, dw = vjp(g)
    hi = jax.lax.Precision.HIGHEST
    assert jnp.allclose(y, jnp.dot(_round(x), _round(w), precision=hi), atol=1e-5)
    assert jnp.allclose(dx, jnp.dot(_round(g), _round(w).T, precision=hi), atol=1e-5)
    assert jnp.allclose(dw, jnp.dot(_round(x).T, _round(g), precision=hi), atol=1e-5)
    assert not jnp.allclose(y, jnp.dot(x, w, precision=hi), atol=1e-5)  # it did round


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--variant", choices=("float32", "bf16"), required=True)
    p.add_argument("--updates", type=int, default=20_000)
    p.add_argument("--chunk", type=int, default=1_000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    for name in ("updates", "chunk", "batch"):
        if getattr(a, name) < 1:
            p.error(f"--{name} = {getattr(a, name)}: must be >= 1")

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # configs/
    from configs import pipeline_alpha025
    from dockjax import data
    from dockjax.agents import offline_train, policy_io

    _self_check()
    cfg = pipeline_alpha025.get_config().offline.td3bc
    cfg.batch_size = a.batch
    transitions, normalizer, _ = data.load_transitions_to_device(a.dataset, observation="noisy")
    os.makedirs(a.out, exist_ok=True)
    scope = bf16_operands() if a.variant == "bf16" else contextlib.nullcontext()
    t0 = time.perf_counter()
    with scope:
        state = offline_train.run("td3bc", cfg, transitions, normalizer,
                                  os.path.join(a.out, f"run_{a.variant}"), a.updates, a.chunk,
                                  seed=a.seed, print_fn=lambda m: print(m, flush=True))
    info = {"algo": "td3bc", "variant": a.variant, "config": cfg.to_dict(), "seed": a.seed,
            "updates": int(state.step), "dataset": os.path.abspath(a.dataset),
            "dataset_transitions": int(transitions.observations.shape[0]),
            "train_seconds": time.perf_counter() - t0, "device": jax.devices()[0].device_kind,
            "note": "bf16: operands of every training matmul rounded to bfloat16 by hand "
                    "(scripts/bf16_operands_cpu.py); evaluation runs in float32"}
    path = os.path.join(a.out, f"td3bc_{a.variant}.npz")
    policy_io.save_policy(path, state.actor_params, normalizer, info)
    with open(path[:-4] + ".json", "w") as f:
        json.dump(info, f, indent=2)
    print("exported", path, f"{info['train_seconds']:.0f} s")


if __name__ == "__main__":
    main()
