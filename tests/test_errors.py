"""The entry points' expected errors, each run as a user would, in a subprocess: exit code 2,
at most 3 lines on stderr that name the input, no traceback, no advice to unpickle anything.
Every case fails before anything compiles; the subprocesses of a test run side by side."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import normalization, policy
from dockjax.agents import networks
from dockjax.sim import ACTION_SIZE, OBS_SIZE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = os.path.join(ROOT, "train.py")


def _run_all(cases: dict[str, list[str]], cwd) -> dict[str, subprocess.CompletedProcess]:
    """Each case's command, started together (their time is Python and JAX importing)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    procs = {name: subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, cmd in cases.items()}
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=300)
        out[name] = subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr)
    return out


def _assert_reported(name, proc, *needles):
    err = proc.stderr
    lines = err.strip().splitlines()
    assert proc.returncode == 2, (name, proc.returncode, err[-3000:])
    assert 1 <= len(lines) <= 3, (name, lines)
    assert "Traceback" not in err, (name, err)
    assert "warp" not in err.lower(), (name, err)  # MJX's import-time notice is filtered out
    assert "pickle" not in (err + proc.stdout).lower(), (name, err)
    for needle in needles:
        assert needle in err, (name, needle, err)


def _policy_file(path):
    nz = normalization.from_data(np.random.default_rng(0).normal(size=(64, OBS_SIZE)),
                                 np.random.default_rng(1).normal(size=(64, ACTION_SIZE)))
    actor = networks.Actor(action_dim=ACTION_SIZE, hidden_sizes=(8,))
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_SIZE)))["params"]
    policy.save_policy(str(path), params, nz, {"algo": "td3bc"})
    return str(path)


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_files")
    good = _policy_file(d / "good.npz")
    raw = open(good, "rb").read()
    (d / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    (d / "text.npz").write_text("these are notes, not weights\n")
    np.savez(d / "foreign.npz", weights=np.zeros(3))
    return d


def test_evaluate_reports_input_errors_in_a_line(bad_files, tmp_path):
    ev = [sys.executable, "-m", "dockjax.evaluate", "--episodes=1"]
    d = bad_files
    cases = {
        "missing": ev + [f"--checkpoint={d / 'nowhere.npz'}"],
        "truncated": ev + [f"--checkpoint={d / 'truncated.npz'}"],
        "text": ev + [f"--checkpoint={d / 'text.npz'}"],
        "foreign": ev + [f"--checkpoint={d / 'foreign.npz'}"],
        "env_value": ev + ["--env=mass=-1"],
    }
    out = _run_all(cases, tmp_path)
    _assert_reported("missing", out["missing"], "nowhere.npz", "no such file", "exported")
    _assert_reported("truncated", out["truncated"], "truncated.npz", "truncated or corrupt")
    _assert_reported("text", out["text"], "text.npz", "not an .npz archive")
    _assert_reported("foreign", out["foreign"], "foreign.npz", "'meta'")
    _assert_reported("env_value", out["env_value"], "--env=mass=-1", "config.mass")


def test_evaluate_debug_keeps_the_traceback(bad_files, capsys):
    from dockjax import evaluate

    assert evaluate.main([f"--checkpoint={bad_files / 'nowhere.npz'}"]) == 2
    assert "nowhere.npz: no such file" in capsys.readouterr().err
    with pytest.raises(policy.PolicyFileError, match="nowhere.npz"):
        evaluate.main([f"--checkpoint={bad_files / 'nowhere.npz'}", "--debug"])
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--episodes=0"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--episodes=0" in err[0], err


def test_train_py_reports_input_errors_in_a_line(bad_files, tmp_path):
    """A config field and value, and a corrupt dataset or policy file met inside a run (each
    names the file and what to delete and rerun). The first line of stdout names the config
    train.py chose and why: on this CPU, the quick one."""
    dataset_run = tmp_path / "dataset_run"
    (dataset_run / "dataset").mkdir(parents=True)
    (dataset_run / "dataset" / "metadata.json").write_text("{ cut off")
    seeds_run = tmp_path / "seeds_run"  # seed 0's dataset cut off: that one is named
    (seeds_run / "seed_0" / "dataset").mkdir(parents=True)
    (seeds_run / "seed_0" / "dataset" / "metadata.json").write_text("{ cut off")
    policy_run = tmp_path / "policy_run"
    (policy_run / "policies").mkdir(parents=True)
    (policy_run / "policies" / "td3bc.npz").write_bytes((bad_files / "truncated.npz").read_bytes())
    tr = [sys.executable, TRAIN]
    cases = {
        "field": tr + ["--config.offline.updatez=5"],
        "value": tr + ["--config.env.mass=-1"],
        "dataset": tr + [f"--workdir={dataset_run}", "--config.stages=offline"],
        "seeds": tr + [f"--workdir={seeds_run}", "--config.stages=offline", "--config.seeds=2"],
        "policy": tr + [f"--workdir={policy_run}", "--config.stages=evaluate"],
    }
    out = _run_all(cases, tmp_path)
    _assert_reported("field", out["field"], "--config.offline.updatez",
                     "did you mean --config.offline.updates")
    _assert_reported("value", out["value"], "config.env.mass = -1.0", "--config.env.mass=")
    _assert_reported("dataset", out["dataset"], str(dataset_run / "dataset"), "metadata.json",
                     f"delete {dataset_run / 'dataset'}", "expert stage")
    _assert_reported("seeds", out["seeds"], f"delete {seeds_run / 'seed_0' / 'dataset'} and run")
    assert "seed_1" not in out["seeds"].stderr
    _assert_reported("policy", out["policy"], str(policy_run / "policies" / "td3bc.npz"),
                     "truncated or corrupt", "offline stage")
    for name in cases:
        first = out[name].stdout.splitlines()[0]
        assert first.startswith("dockjax: config configs/quick.py") and "no GPU" in first, first
    assert not (tmp_path / "runs").exists()  # nothing made for a run whose config was refused
    assert json.loads((dataset_run / "config.json").read_text())["stages"] == "offline"


@pytest.fixture(scope="module")
def train_py():
    sys.path.insert(0, ROOT)
    import train

    return train


@pytest.mark.parametrize("args,needles", [
    (["--config.finetune.ppo.lr=1e-4"], ["config.finetune.ppo has no field 'lr'", "actor_lr"]),
    (["--config.expert.episodes=many"], ["--config.expert.episodes=many", "type int"]),
    (["--workdri=x"], ["workdri", "workdir"]),
    (["--config=configs/nowhere.py"], ["--config=configs/nowhere.py: no such file", "configs/quick.py"]),
])
def test_train_py_names_the_flag_it_refuses(train_py, capsys, args, needles):
    assert train_py.main(["train.py", *args]) == 2
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, (needle, err)
    first = out.splitlines()[0]
    given = [a for a in args if a.startswith("--config=")]
    assert first == (f"dockjax: config {given[0][9:]} (given with --config)" if given
                     else first) and first.startswith("dockjax: config ")


def test_expert_data_reports_input_errors_in_a_line(tmp_path, capsys):
    out = _run_all({"episodes": [sys.executable, "-m", "dockjax.expert_data", "--out=d",
                                 "--episodes=0"]}, tmp_path)
    _assert_reported("episodes", out["episodes"], "--episodes=0")
    from dockjax import expert_data

    a_file = tmp_path / "a_file"
    a_file.write_text("")
    with pytest.raises(SystemExit) as e:
        expert_data.main([f"--out={a_file}"])
    assert e.value.code == 2 and "a file, not a folder" in capsys.readouterr().err
