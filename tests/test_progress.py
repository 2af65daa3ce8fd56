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
