from dockjax import progress


def test_bar_fills_with_the_fraction():
    assert progress.bar(0, 10, width=10) == "[----------]   0%"
    assert progress.bar(5, 10, width=10) == "[#####-----]  50%"
    assert progress.bar(12, 10, width=10) == "[##########] 100%"  # clamped
    assert progress.bar(1, 0, width=4) == "[----]   0%"


def test_eta_units():
    assert [progress.eta(x) for x in (None, float("nan"), -1, 42, 187, 3725)] == [
        "?", "?", "?", "42s", "3m07s", "1h02m"]


def test_rate_after_compilation():
    # The first chunk (with compilation) gives a guess at once; the second replaces it.
    first = progress.update_rate(None, 10.0, 1)
    assert first == 10.0
    second = progress.update_rate(first, 100.0, 2)
    assert second == 100.0
    assert progress.update_rate(second, 50.0, 3) == 75.0


def test_compiled_announces_the_compile_and_runs_the_program():
    import functools

    import jax
    import jax.numpy as jnp
    import numpy as np

    traces = []

    @functools.partial(jax.jit, static_argnums=(1,))
    def scaled(x, k):
        traces.append(x.shape)  # once a trace
        return x * k

    lines = []
    x = jnp.arange(3.0)
    fn = progress.compiled(scaled, (x, 2), "the scaling program", lines.append, static_argnums=(1,))
    assert lines[0] == "compiling the scaling program ..."
    assert lines[1].startswith("compiled the scaling program in ") and lines[1].endswith(" s")
    np.testing.assert_array_equal(fn(x + 1, 2), [2.0, 4.0, 6.0])
    assert traces == [(3,)]  # the call ran the executable compiled above, not a new trace
    # Asked again for the same types: the same executable, no lines.
    again = progress.compiled(scaled, (x + 5, 2), "the scaling program", lines.append, static_argnums=(1,))
    assert len(lines) == 2
    np.testing.assert_array_equal(again(x, 2), [0.0, 2.0, 4.0])
    # Other arguments (a shape, a static value) go to the jitted function, which traces them.
    np.testing.assert_array_equal(fn(jnp.ones(2), 2), [2.0, 2.0])
    np.testing.assert_array_equal(fn(x, 3), [0.0, 3.0, 6.0])
    assert traces == [(3,), (2,), (3,)]
    # Quiet without a log: the jitted function itself.
    assert progress.compiled(scaled, (x, 2), "quiet", None, static_argnums=(1,)) is scaled
