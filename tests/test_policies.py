"""Every policy shipped under policies/ loads without pickle, fits the env, carries the
provenance it claims (a JSON beside it whose digest matches the file), is listed in
policies/MANIFEST.json with the right digests, and was trained in today's physics."""

import hashlib
import json
import pathlib

import numpy as np
import pytest

from dockjax import policy
from dockjax.sim import config as env_config
from dockjax.sim.env import ACTION_SIZE, OBS_SIZE

FOLDER = pathlib.Path(__file__).parents[1] / "policies"
POLICIES = sorted(FOLDER.glob("*.npz"))
MANIFEST = FOLDER / "MANIFEST.json"
CONTROLLER_OPTIONS = ("thrust_estimation_rate", "thrust_scale_limits", "mixer")
REQUIRED = ("algo", "command", "commit", "seed", "config", "dataset", "device", "sha256",
            "evaluation", "env", "env_config_sha256")


def _sha256(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _manifest() -> dict:
    return json.loads(MANIFEST.read_text())["files"]


def test_some_policy_is_shipped():
    assert POLICIES, "policies/ holds no policy"


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: p.name)
def test_policy_and_provenance(path):
    meta = json.loads(path.with_suffix(".json").read_text())
    missing = [k for k in REQUIRED if k not in meta]
    assert not missing, f"{path.name}: provenance lacks {missing}"
    assert meta["sha256"] == _sha256(path)
    assert meta["env_config_sha256"] == policy.env_config_hash(meta["env"])
    params, norm, _ = policy.load_policy(str(path), obs_dim=OBS_SIZE, act_dim=ACTION_SIZE)
    assert np.all(np.isfinite(np.asarray(norm.obs_std))) and np.all(np.asarray(norm.obs_std) > 0)
    conditions = {k: v for k, v in meta["evaluation"].items() if isinstance(v, dict)}
    assert conditions, f"{path.name}: its evaluation holds no condition"  # beside e.g. "seconds"
    for res in conditions.values():
        assert 0.0 <= res["success_rate"] <= 1.0 and res["ci_low"] <= res["success_rate"] <= res["ci_high"]


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: p.name)
def test_policy_was_trained_in_todays_env(path):
    """The env-config hash leaves out what does not change an episode's outcome (the reward's
    weights, noise on or off), so a policy trained under the earlier reward still matches; a
    policy trained under randomized airframes matches in its nominal world."""
    trained = json.loads(path.with_suffix(".json").read_text())["env"]
    today = env_config.default_config()
    for option in CONTROLLER_OPTIONS:  # the config's choice of controller, not the physics
        if option in trained:
            today[option] = type(today[option])(trained[option])
    assert policy.env_config_hash(trained, nominal=True) == policy.env_config_hash(today, nominal=True), (
        f"{path.name} was trained in another env: retrain it or take it out of policies/")
    if not trained["randomization"]["enabled"]:
        assert policy.env_config_hash(trained) == policy.env_config_hash(today)


def test_the_randomized_fine_tune_was_trained_in_configs_robust_env():
    from configs import robust
    meta = json.loads((FOLDER / "td3bc_ppo_robust.json").read_text())
    env = env_config.merge(env_config.default_config(), robust.get_config().env)
    assert policy.env_config_hash(meta["env"]) == policy.env_config_hash(env), (
        "policies/td3bc_ppo_robust.npz was trained in another env than configs/robust.py's: retrain it")


def test_manifest_lists_every_file_with_its_digest():
    listed = _manifest()
    present = {p.name for p in FOLDER.iterdir() if p.is_file() and p != MANIFEST}
    assert set(listed) == present, (
        f"not in the manifest: {sorted(present - set(listed))}; "
        f"listed but absent: {sorted(set(listed) - present)}")
    wrong = [name for name, entry in listed.items() if entry["sha256"] != _sha256(FOLDER / name)]
    assert not wrong, f"sha256 in policies/MANIFEST.json does not match {wrong}"


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: p.name)
def test_manifest_entry_agrees_with_the_policy_json(path):
    entry, meta = _manifest()[path.name], json.loads(path.with_suffix(".json").read_text())
    assert entry["env_config_sha256"] == policy.env_config_hash(meta["env"])
    assert entry["command"] == meta["command"] and entry["commit"] == meta["commit"]
    for cond in ("noise_off", "noise_on"):
        assert entry["metrics"][cond]["success_rate"] == meta["evaluation"][cond]["success_rate"]
