"""Runs side by side: their states stacked on a leading axis, the shape one vmapped program
takes, and one run's state taken back out of the stack."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp


@jax.jit
def stack(states: Sequence):
    """The runs' states (pytrees of one structure) as one pytree of (K, ...) leaves (one
    program for the whole tree: leaf by leaf, each leaf's shape would compile an op of its
    own)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


@jax.jit
def take(stacked, j):
    """Run `j` of a stack. `j` is traced: one program for every run, not one compile a run
    (each a gather over the whole state); being traced, it is not checked: a `j` past the
    stack gives its last run, as JAX clamps indices."""
    return jax.tree.map(lambda x: x[j], stacked)
