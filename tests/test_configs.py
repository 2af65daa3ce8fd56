"""Every pipeline config file under configs/ loads and passes the pipeline's checks, and the
alpha departure differs from the paper-scale default in that one field only."""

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


def test_alpha_config_changes_only_alpha():
    from configs import pipeline as paper
    from configs import pipeline_alpha025 as low

    a, b = paper.get_config().to_dict(), low.get_config().to_dict()
    assert a["offline"]["td3bc"]["alpha"] == 2.5 and b["offline"]["td3bc"]["alpha"] == 0.25
    b["offline"]["td3bc"]["alpha"] = 2.5
    assert a == b
