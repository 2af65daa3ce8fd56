"""Comparing what two compiled programs computed the same way."""

import numpy as np


def assert_same_computation(a, b, err_msg: str = "") -> None:
    """`a` and `b` as two programs of one computation give them: integers, booleans and keys
    bit for bit, floats within a few ulps. XLA:CPU at -O0 (tests/conftest.py) may round a value
    in a vector lane and the same value in a loop's scalar tail differently, or fuse a rollout
    that records its trajectory otherwise than one that does not."""
    a, b = np.asarray(a), np.asarray(b)
    if np.issubdtype(a.dtype, np.floating):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7, err_msg=err_msg)
    else:
        np.testing.assert_array_equal(a, b, err_msg=err_msg)
