"""Runs stacked on a leading axis, and each run taken back out of the stack as it was."""

import jax
import jax.numpy as jnp
import numpy as np

from dockjax.training import side_by_side
from tests.training import toys


def _runs(k):
    return [toys.toy(step=i + 1, w=0.5 * i).replace(scratch=jnp.asarray([i, -i], jnp.int8))
            for i in range(k)]


def _assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_stack_puts_the_runs_on_a_leading_axis():
    runs = _runs(3)
    stacked = side_by_side.stack(runs)
    assert jax.tree.structure(stacked) == jax.tree.structure(runs[0])
    for j, x in enumerate(jax.tree.leaves(stacked)):
        for i, run in enumerate(runs):
            leaf = jax.tree.leaves(run)[j]
            assert x.shape == (3, *leaf.shape) and x.dtype == leaf.dtype
            np.testing.assert_array_equal(np.asarray(x[i]), np.asarray(leaf))


def test_take_gives_back_each_run_exactly():
    for k in (1, 2, 4):
        runs = _runs(k)
        stacked = side_by_side.stack(runs)
        for i, run in enumerate(runs):
            _assert_same(side_by_side.take(stacked, i), run)


def test_take_compiles_one_program_for_every_run():
    # A structure no other test stacks, so that its programs are this test's own.
    stacked = side_by_side.stack([{"only_here": jnp.full((5,), i, jnp.float32)} for i in range(3)])
    before = side_by_side.take._cache_size()
    for i in range(3):
        side_by_side.take(stacked, i)
    assert side_by_side.take._cache_size() - before == 1
