"""A bad config named before any work, and the warnings a run gives."""

import os
import subprocess
import sys

import pytest

from configs import quick
from dockjax.pipeline import checks
from tests.pipeline.tiny import tiny


@pytest.mark.parametrize("field,value,needle", [
    ("stages", "expert,train", "config.stages"),
    ("expert.episodes", 0, "config.expert.episodes"),
    ("offline.algos", ("td3bc", "sac"), "config.offline.algos"),
    ("env.ctrl_dt", -1.0, "config.env.ctrl_dt = -1.0"),
    ("env.solver_ls_iterations", 0, "config.env.solver_ls_iterations = 0: must be an integer >= 1"),
    ("expert.policy.approach_speed", 0.0, "config.expert.policy.approach_speed = 0.0"),
    ("finetune.ppo.num_minibatches", 7, "config.finetune.ppo: steps_per_round"),
    ("baselines.runs", ("ppo_scratch", "sac"), "config.baselines.runs"),
    ("baselines.predock_fraction", 1.5, "config.baselines.predock_fraction"),
    ("offline.td3bc.matmul_precision", "tf32", "config.offline.td3bc.matmul_precision"),
    ("seeds", 0, "config.seeds = 0: must be an integer >= 1"),
    ("offline.td3bc.alpha", -5.0, "config.offline.td3bc.alpha = -5.0: must be a number >= 0"),
    ("offline.td3bc.target_pessimism", 1.5, "config.offline.td3bc.target_pessimism = 1.5"),
    ("offline.iql.expectile", 1.0, "config.offline.iql.expectile = 1.0: must be a number in"),
    ("offline.bc.lr", 0.0, "config.offline.bc.lr = 0.0: must be a number > 0"),
    ("offline.td3bc.critic.reward_scale", -1.0, "config.offline.td3bc.critic.reward_scale = -1.0"),
])
def test_bad_config_names_the_field(field, value, needle):
    c = tiny()
    c.offline.algos = ("td3bc", "iql", "bc")
    checks.validate(c)  # the learners' own defaults pass
    *head, last = field.split(".")
    node = c
    for h in head:
        node = node[h]
    node[last] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        checks.validate(c)


def test_an_expert_that_rarely_docks_is_said_so():
    c = quick.get_config()
    assert checks.few_dockings(15, 16, c.env) is None
    assert checks.few_dockings(2, 16, c.env) is None  # 12.5 %: enough to learn from
    line = checks.few_dockings(1, 16, c.env)
    assert line.startswith("[expert] warning: only 1 of 16 episodes docked;")
    assert "randomized" not in line
    c.env.randomization.enabled = True
    assert "randomized dynamics" in checks.few_dockings(0, 16, c.env)


def test_train_py_rejects_a_bad_value_before_any_work(tmp_path):
    """`python train.py` with a value out of range exits with the field's path and its range,
    without a traceback and without creating the workdir."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    workdir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, os.path.join(root, "train.py"), f"--workdir={workdir}",
         "--config.env.solver_ls_iterations=0",
         # A field whose default is None still takes a flag (else flag parsing fails first).
         "--config.offline.td3bc.matmul_precision=BF16_BF16_F32",
         "--config.finetune.ppo.matmul_precision=BF16_BF16_F32"],
        capture_output=True, text=True, cwd=root, timeout=300)
    assert proc.returncode != 0
    assert "config.env.solver_ls_iterations = 0: must be an integer >= 1" in proc.stderr + proc.stdout
    assert "Traceback" not in proc.stderr
    assert not workdir.exists()
