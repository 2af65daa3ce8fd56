"""The seeds' folders and configs, and where a killed run resumes."""

import json
import os

from dockjax.pipeline import layout, runner
from tests.pipeline.tiny import tiny


def test_seed_layout_and_resume_point(tmp_path):
    """One seed: the run's own config and folder. N seeds: seed I at config.seed + I in
    WORKDIR/seed_I, its config otherwise the one-seed run's; the resume point is the first
    (stage, seed) WORKDIR/timings.jsonl does not record as finished."""
    c = tiny()
    assert layout.seed_configs(c, "W") == [(c, "W")]
    c.seeds, c.seed, c.expert.dataset_dir = 3, 7, "/data/ds"
    got = layout.seed_configs(c, "W")
    assert [w for _, w in got] == [os.path.join("W", f"seed_{i}") for i in range(3)]
    assert [(x.seed, x.seeds, x.expert.dataset_dir) for x, _ in got] == [
        (7 + i, 1, os.path.join("/data/ds", f"seed_{i}")) for i in range(3)]
    mine, run = got[0][0].to_dict(), c.to_dict()
    run["seeds"], run["expert"]["dataset_dir"] = 1, mine["expert"]["dataset_dir"]
    assert mine == run
    stages = ["expert", "offline", "finetune"]
    assert runner.resume_point(str(tmp_path), stages, 2) == (0, ("expert", 0))
    with open(tmp_path / "timings.jsonl", "w") as f:
        for stage, seed in (("expert", 0), ("expert", 1), ("offline", 0)):
            f.write(json.dumps({"stage": stage, "seed": seed, "seconds": 1.0}) + "\n")
        f.write(json.dumps({"stage": "offline", "seconds": 1.0}) + "\n")  # a one-seed run's line
    assert runner.resume_point(str(tmp_path), stages, 2) == (3, ("offline", 1))
    assert runner.resume_point(str(tmp_path), stages[:1], 2) == (2, None)
