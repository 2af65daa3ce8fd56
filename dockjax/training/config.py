"""A learner config as `jit` sees it, and the one field that changes numbers on a GPU."""

from __future__ import annotations

import contextlib

import jax
import ml_collections

# Values of a learner config's `matmul_precision` (jax.default_matmul_precision's names).
# "bfloat16" is JAX's name for Precision.DEFAULT, which a GPU already runs as TF32; the
# dot-algorithm preset "BF16_BF16_F32" is what asks for bfloat16 operands (float32 storage
# and accumulation), at twice TF32's tensor-core rate.
MATMUL_PRECISIONS = (None, "bfloat16", "tensorfloat32", "float32", "BF16_BF16_F32")


def matmul_precision_field(default: str | None = None) -> ml_collections.FieldReference:
    """A learner config's `matmul_precision` [D]: the precision of its float32 matmuls on a GPU
    (one of MATMUL_PRECISIONS; None: JAX's default). The CPU computes in float32 whatever it
    says, and a learner's rollout (the physics) keeps JAX's default."""
    return ml_collections.FieldReference(default, field_type=str)


def freeze(config) -> ml_collections.FrozenConfigDict:
    # Frozen configs are hashable, so they can be static jit arguments and hit the compile cache.
    if isinstance(config, ml_collections.FrozenConfigDict):
        return config
    return ml_collections.FrozenConfigDict(config)


def check_matmul_precision(config, where: str = "config") -> None:
    value = config.get("matmul_precision")
    if value not in MATMUL_PRECISIONS:
        raise ValueError(f"{where}.matmul_precision = {value!r}: one of {MATMUL_PRECISIONS}")


def matmul_precision_scope(config):
    # Read when a program is traced: the config is a static jit argument, so each precision
    # compiles its own program.
    value = config.get("matmul_precision")
    return jax.default_matmul_precision(value) if value else contextlib.nullcontext()
