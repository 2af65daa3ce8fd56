"""Every pipeline config file under configs/ loads and passes the pipeline's checks, and the
paper's variant differs from the default only in the fields where the default departs."""

import importlib
import pathlib

import pytest

from dockjax import pipeline

CONFIGS = sorted(p.stem for p in (pathlib.Path(__file__).parents[1] / "configs").glob("*.py")
                 if p.stem not in ("__init__", "env"))


@pytest.mark.parametrize("name", CONFIGS)
def test_config_validates(name):
    c = importlib.import_module(f"configs.{name}").get_config()
    pipeline.validate(c)


def test_paper_config_departs_only_where_our_defaults_do():
    from configs import paper
    from configs import pipeline as default

    a, b = default.get_config().to_dict(), paper.get_config().to_dict()
    assert a["offline"]["td3bc"]["alpha"] == 0.25 and b["offline"]["td3bc"]["alpha"] == 2.5
    assert b["offline"]["td3bc"]["critic"]["observation"] == "noisy"
    assert b["env"]["success_bonus"] == 0.0 and b["env"]["force_error_cap"] is None
    assert (b["offline"]["td3bc"]["target_pessimism"], b["offline"]["td3bc"]["policy_noise"]) == (1.0, 0.2)
    for k in ("alpha", "lambda_scale", "critic", "target_pessimism", "policy_noise", "noise_clip"):
        b["offline"]["td3bc"][k] = a["offline"]["td3bc"][k]
    b["offline"]["iql"]["critic"] = a["offline"]["iql"]["critic"]
    for k in ("force_error_cap", "success_bonus", "fail_penalty"):
        b["env"][k] = a["env"][k]
    assert (b["finetune"]["ppo"]["anchor_coef"], b["finetune"]["ppo"]["critic_lr"]) == (0.0, 2e-6)
    assert a["finetune"]["ppo"]["anchor_coef"] > 0
    for k in ("anchor_coef", "critic_lr"):
        b["finetune"]["ppo"][k] = a["finetune"]["ppo"][k]
    assert a == b
