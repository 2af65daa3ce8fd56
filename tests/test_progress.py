from dockjax import progress


def test_bar_fills_with_the_fraction():
    assert progress.bar(0, 10, width=10) == "[----------]   0%"
    assert progress.bar(5, 10, width=10) == "[#####-----]  50%"
    assert progress.bar(12, 10, width=10) == "[##########] 100%"  # clamped
    assert progress.bar(1, 0, width=4) == "[----]   0%"


def test_eta_units():
    assert [progress.eta(x) for x in (None, float("nan"), -1, 42, 187, 3725)] == [
        "?", "?", "?", "42s", "3m07s", "1h02m"]
