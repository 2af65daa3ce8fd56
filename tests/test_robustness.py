"""The robustness suite's outputs from given results: the table, the CSV and the figure say what
each cell holds (the suite flown in the env: tests/test_evaluate.py)."""

import csv

from dockjax import robustness


def _summary(success, steps, episodes=1000, **failures):
    return {"success_rate": success, "ci_low": success - 0.01, "ci_high": min(1.0, success + 0.01),
            "mean_steps": steps, "median_steps": steps, "episodes": episodes,
            "failures": {"tilt": 0, "crash": 0, "collision": 0, "timeout": 0, **failures}}


def _results():
    return {
        "expert": {"nominal": _summary(0.944, 969.0), "gusts 2 m/s": _summary(0.0, None, timeout=1000)},
        "td3bc_ppo": {"nominal": _summary(0.985, 783.4),
                      "gusts 2 m/s": _summary(0.076, 768.0, collision=900, tilt=24)},
    }


def test_table_has_a_row_per_policy_and_a_cell_per_condition():
    lines = robustness.format_table(_results()).splitlines()
    assert lines[0] == "| policy | nominal | gusts 2 m/s |"
    assert lines[2] == "| expert | 94.4% (969) | 0.0% (-) |"  # no success: no steps to average
    assert lines[3] == "| td3bc_ppo | 98.5% (783) | 7.6% (768) |"
    assert "1000 noisy episodes per cell" in lines[-1]


def test_csv_keeps_every_cell_with_its_interval_and_the_failures_that_happened(tmp_path):
    path = tmp_path / "robustness.csv"
    robustness.write_csv(_results(), str(path))
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["policy"], r["condition"]) for r in rows] == [
        ("expert", "nominal"), ("expert", "gusts 2 m/s"),
        ("td3bc_ppo", "nominal"), ("td3bc_ppo", "gusts 2 m/s")]
    last = rows[-1]
    assert float(last["success_rate"]) == 0.076 and float(last["ci_low"]) < 0.076
    assert last["failures"] == "tilt=24;collision=900"  # the failures that happened, no zeros
    assert rows[1]["mean_steps"] == ""  # None: no successes


def test_write_gives_the_table_the_csv_and_a_figure(tmp_path):
    md, csv_path, png = robustness.write(_results(), str(tmp_path / "out"))
    assert open(md).read() == robustness.format_table(_results()) + "\n"
    assert sum(1 for _ in open(csv_path)) == 1 + 4
    assert open(png, "rb").read(4) == b"\x89PNG"
