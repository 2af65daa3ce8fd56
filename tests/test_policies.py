"""Every policy shipped under policies/ loads without pickle, fits the env, and carries the
provenance it claims: a JSON beside it whose digest matches the file."""

import hashlib
import json
import pathlib

import numpy as np
import pytest

from dockjax.agents import policy_io
from dockjax.sim.env import ACTION_SIZE, OBS_SIZE

POLICIES = sorted((pathlib.Path(__file__).parents[1] / "policies").glob("*.npz"))
REQUIRED = ("algo", "command", "commit", "seed", "config", "dataset", "device", "sha256", "evaluation")


def test_some_policy_is_shipped():
    assert POLICIES, "policies/ holds no policy"


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: p.name)
def test_policy_and_provenance(path):
    meta = json.loads(path.with_suffix(".json").read_text())
    missing = [k for k in REQUIRED if k not in meta]
    assert not missing, f"{path.name}: provenance lacks {missing}"
    assert meta["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    params, norm, _ = policy_io.load_policy(str(path), obs_dim=OBS_SIZE, act_dim=ACTION_SIZE)
    assert np.all(np.isfinite(np.asarray(norm.obs_std))) and np.all(np.asarray(norm.obs_std) > 0)
    conditions = {k: v for k, v in meta["evaluation"].items() if isinstance(v, dict)}
    assert conditions, f"{path.name}: its evaluation holds no condition"  # beside e.g. "seconds"
    for res in conditions.values():
        assert 0.0 <= res["success_rate"] <= 1.0 and res["ci_low"] <= res["success_rate"] <= res["ci_high"]
