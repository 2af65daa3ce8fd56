"""The main job's stages end to end on tiny settings, then a rerun that skips them all."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from configs import quick  # noqa: E402
from dockjax import pipeline  # noqa: E402


def _tiny():
    c = quick.get_config()
    c.env.max_steps = 300  # episodes time out early: this tests the plumbing, not docking
    c.expert.episodes = 3
    c.expert.chunk = 2  # two chunks, the last one padded
    c.offline.updates = 60
    c.offline.chunk_updates = 30
    c.offline.td3bc.batch_size = 64
    p = c.finetune.ppo
    p.num_envs, p.rollout_steps, p.steps_per_round, p.rounds, p.update_epochs = 4, 10, 40, 1, 1
    c.eval.episodes = 3
    c.report.heatmap_episodes = 2
    c.report.box_scales, c.report.noise_scales = (0.5, 1.0), (0.0, 1.0)
    return c


def test_pipeline_runs_and_resumes(tmp_path):
    logs = []
    out = pipeline.run(_tiny(), str(tmp_path), log=logs.append)
    for f in ("dataset/data/metadata.json", "policies/td3bc.npz", "policies/td3bc.json",
              "policies/td3bc_ppo.npz", "policies/td3bc_ppo.json",
              "eval.json", "table4.md", "table4.csv", "config.json", "figures/fig7_noise.png",
              "figures/fig8_force.png", "figures/fig9_alignment.png", "figures/fig6_finetune.png",
              "figures/robustness_td3bc_ppo.png"):
        assert (tmp_path / f).exists(), f
    meta = json.loads((tmp_path / "policies/td3bc.json").read_text())
    assert meta["updates"] == 60 and meta["seed"] == 0 and "evaluation" in meta
    table = (tmp_path / "table4.md").read_text()
    assert "TD3BC" in table and "Expert" in table and "65%" in table and "TD3BC+PPO" in table
    results = json.loads((tmp_path / "eval.json").read_text())
    assert results["expert"]["noise_on"]["episodes"] == 3
    assert set(out["timings"]) == set(pipeline.STAGES)

    # Started again on the same workdir, every stage finds its output and skips.
    mtime = os.path.getmtime(tmp_path / "policies/td3bc.npz")
    logs2 = []
    pipeline.run(_tiny(), str(tmp_path), log=logs2.append)
    assert any("dataset found" in m for m in logs2)
    assert any("policy found" in m for m in logs2)
    assert sum("skipped" in m for m in logs2) >= 4
    assert os.path.getmtime(tmp_path / "policies/td3bc.npz") == mtime
    assert json.loads((tmp_path / "eval.json").read_text()) == results


@pytest.mark.parametrize("field,value,needle", [
    ("stages", "expert,train", "config.stages"),
    ("expert.episodes", 0, "config.expert.episodes"),
    ("offline.algos", ("td3bc", "sac"), "config.offline.algos"),
    ("env.ctrl_dt", -1.0, "config.ctrl_dt"),
])
def test_bad_config_names_the_field(field, value, needle):
    c = _tiny()
    *head, last = field.split(".")
    node = c
    for h in head:
        node = node[h]
    node[last] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        pipeline.validate(c)
