"""Sim-to-sim: an exported ONNX policy in the C engine against MJX from the same starts, and
the CLI's refusals. The MJX side evaluates a 16-16 actor on 6 episodes of 150 steps, the
program of test_evaluate's side-by-side test, so that it is a compilation-cache hit there."""

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import export, normalization, policy, sim2sim
from dockjax.agents import networks
from dockjax.sim import host

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

STEPS, EPISODES, SEED = 150, 6, 2


@pytest.fixture(scope="module")
def spinner_onnx(tmp_path_factory):
    """An actor that rolls B at 1.6 (1 + x) rad/s, x B's offset from its docked pose (start
    box +-0.15 m): every episode tips B over, the sooner the further out it started."""
    actor = networks.Actor(action_dim=8, hidden_sizes=(16, 16))
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 42)))["params"]
    params = jax.tree.map(jnp.zeros_like, params)
    params["hidden_0"]["kernel"] = params["hidden_0"]["kernel"].at[24, 0].set(1.0)
    params["hidden_0"]["bias"] = params["hidden_0"]["bias"].at[0].set(1.0)
    params["hidden_1"]["kernel"] = params["hidden_1"]["kernel"].at[0, 0].set(1.0)
    params["out"]["kernel"] = params["out"]["kernel"].at[0, 5].set(1.6)
    folder = tmp_path_factory.mktemp("spinner")
    ckpt, out = str(folder / "spinner.npz"), str(folder / "spinner.onnx")
    policy.save_policy(ckpt, params, normalization.identity(42, 8), {"algo": "bc"})
    export.export(ckpt, "onnx", out)
    return out


@pytest.fixture(scope="module")
def spinner_npz(spinner_onnx):
    return spinner_onnx[:-5] + ".npz"


def test_c_engine_and_mjx_end_each_episode_alike(spinner_onnx):
    """Same starts, same noise stream: each episode ends with the same cause in both engines,
    within two control steps of each other."""
    config = host.make_config()
    h = sim2sim.host_run(spinner_onnx, config, EPISODES, SEED, 1.0, STEPS)
    m = sim2sim.mjx_run(spinner_onnx, config, EPISODES, SEED, 1.0, STEPS)
    assert not np.asarray(m["timeout"]).any() and len(set(np.asarray(m["steps"]))) > 1
    np.testing.assert_array_equal(h["failure"], m["failure"])
    assert np.abs(h["steps"] - m["steps"]).max() <= 2, (h["steps"], m["steps"])
    p = sim2sim.paired(h, m)
    assert p["same_outcome"] == EPISODES and p["both_succeeded"] == 0


def test_episodes_split_over_workers_fly_as_in_one_process(spinner_onnx):
    """Two worker processes (each with its share of the starts) give every episode's outcome
    of the one-process flight, bit for bit."""
    config = host.make_config()
    one = sim2sim.host_run(spinner_onnx, config, EPISODES, SEED, 1.0, STEPS, workers=1)
    two = sim2sim.host_run(spinner_onnx, config, EPISODES, SEED, 1.0, STEPS, workers=2)
    assert set(one) == set(two)
    for k in one:
        np.testing.assert_array_equal(two[k], one[k], err_msg=k)
    assert len(set(np.asarray(one["steps"]))) > 1  # the episodes differ: the order is checked


def test_paired_counts():
    a = {"success": np.array([1, 1, 0, 0, 1]), "steps": np.array([900, 800, 40, 2000, 700])}
    b = {"success": np.array([1, 0, 1, 0, 1]), "steps": np.array([910, 60, 950, 2000, 690])}
    p = sim2sim.paired(a, b)
    assert (p["same_outcome"], p["both_succeeded"], p["only_first"], p["only_second"]) == (3, 2, 1, 1)
    assert p["mean_step_difference"] == 0.0  # (-10 + 10) / 2
    assert p["mcnemar_p"] == 1.0  # one discordant episode each way


def test_mcnemar_exact_values():
    assert sim2sim.mcnemar_p(0, 0) == 1.0
    assert sim2sim.mcnemar_p(0, 5) == pytest.approx(2 / 32)  # 5 of 5 one way: 2 * 0.5**5
    assert sim2sim.mcnemar_p(3, 8) == pytest.approx(2 * (1 + 11 + 55 + 165) / 2048)
    assert sim2sim.mcnemar_p(8, 3) == sim2sim.mcnemar_p(3, 8)


def test_cli_host_only_json(spinner_onnx, capsys):
    assert sim2sim.main([f"--onnx={spinner_onnx}", "--episodes=2", f"--steps={STEPS}", "--no-mjx",
                         "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["host"]["episodes"] == 2 and r["host"]["failures"]["tilt"] == 2 and "mjx" not in r
    assert r["provenance"]["format"] == export.FORMAT and r["env_fields_not_known_here"] == []


@pytest.mark.parametrize("case", ["missing", "not_onnx", "foreign_onnx"])
def test_cli_refuses_bad_files(case, tmp_path, capsys):
    path = tmp_path / "p.onnx"
    if case == "not_onnx":
        path.write_bytes(b"\x00\x01 not a protobuf")
    elif case == "foreign_onnx":
        import onnx
        from onnx import TensorProto, helper

        graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g",
                                  [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                                  [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
        onnx.save(helper.make_model(graph), str(path))
    assert sim2sim.main([f"--onnx={path}", "--episodes=1", "--no-mjx"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err
    assert {"missing": "no such file", "not_onnx": "not an ONNX file",
            "foreign_onnx": "not a dockjax policy"}[case] in err


def _mjx_figure(n):
    from dockjax import evaluate

    return evaluate.summarize({"success": np.zeros(n), "steps": np.full(n, 60),
                               "failure": np.ones(n), "timeout": np.zeros(n)})


def test_report_check_writes_the_exports_and_the_comparison(spinner_npz, tmp_path):
    logs = []
    config = host.make_config({"max_steps": 200})
    r = sim2sim.report_check(str(tmp_path), "td3bc_ppo", spinner_npz, config, _mjx_figure(2), 7,
                             logs.append)
    assert sorted(os.listdir(tmp_path / "deploy")) == ["sim2sim.json", "td3bc_ppo.c", "td3bc_ppo.h",
                                                       "td3bc_ppo.onnx"]
    assert r["host"]["failures"]["tilt"] == 2 and r["host_within_mjx_ci"]
    assert json.loads((tmp_path / "deploy" / "sim2sim.json").read_text()) == r
    assert sim2sim.report_check(str(tmp_path), "td3bc_ppo", spinner_npz, config, _mjx_figure(2), 7,
                                logs.append) == r  # found: not run again
    assert "found: skipped" in logs[-1]


def test_report_check_without_onnx_exports_c_only(spinner_npz, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    logs = []
    assert sim2sim.report_check(str(tmp_path), "td3bc_ppo", spinner_npz, host.make_config(),
                                _mjx_figure(2), 7, logs.append) is None
    assert sorted(os.listdir(tmp_path / "deploy")) == ["td3bc_ppo.c", "td3bc_ppo.h"]
    assert "dockjax[deploy]" in logs[-1]
