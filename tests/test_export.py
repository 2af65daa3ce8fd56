"""The exported policy (ONNX, and C compiled here with the system's cc) against the JAX actor
on observations from real closed-loop episodes, its metadata, and the refusals of bad input."""

import hashlib
import json
import os
import pathlib
import shutil
import subprocess

import jax
import numpy as np
import pytest

from dockjax import export, normalization, policy
from dockjax.sim import host

ROOT = pathlib.Path(__file__).parents[1]
POLICY = ROOT / "policies" / "td3bc_ppo.npz"  # the shipped fine-tuned actor
TOL = 1e-5  # action units, on real observations
SATURATION = 25.0  # how far `_saturating` pushes observations out
EPISODES = 16


@pytest.fixture(scope="module")
def shipped():
    policy, (params, norm) = export.deployed_policy(str(POLICY))
    reference = jax.jit(lambda o: export.reference_actions(params, norm, policy.act_low,
                                                           policy.act_high, o))
    return policy, reference


@pytest.fixture(scope="module")
def episodes(shipped):
    """Every observation the JAX actor saw flying noisy episodes on the host simulator."""
    _, reference = shipped
    config = host.make_config()
    b_pos, keys = host.mjx_starts(config, 11, EPISODES)
    out, obs = host.run_episodes(config, reference, b_pos, keys, 1.0, record_obs=True)
    return out, obs


def test_observations_come_from_docking_episodes(episodes):
    out, obs = episodes
    assert obs.shape[0] >= 10_000 and obs.shape[1] == 42
    assert out.success.sum() >= 1  # the episodes reach the barrel and hold there
    assert (np.abs(obs[:, 18:24]).sum(1) > 0).mean() > 0.05  # and a part of them is in contact


def _saturating(obs: np.ndarray) -> np.ndarray:
    """Real observations pushed far out, so that the box clips some actions."""
    return (obs[::50] * SATURATION).astype(np.float32)


def _cases(obs: np.ndarray):
    """(observations, tolerance): float32 rounding grows with the pre-activations, which grow
    with the input, so the pushed-out ones get TOL times their scale."""
    return ((obs, TOL), (_saturating(obs), TOL * SATURATION))


def test_onnx_matches_the_jax_actor(shipped, episodes, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    policy, reference = shipped
    path = str(tmp_path / "policy.onnx")
    export.export(str(POLICY), "onnx", path)
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    (inp,), (outp,) = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.shape, outp.name, outp.shape) == ("obs", ["batch", 42], "action", ["batch", 8])
    for obs, tol in _cases(episodes[1]):
        got = session.run(None, {"obs": obs})[0]
        want = np.asarray(reference(obs))
        assert got.dtype == np.float32 and got.shape == (len(obs), 8)
        assert np.abs(got - want).max() <= tol
    clipped = (want == policy.act_low) | (want == policy.act_high)
    assert clipped.any() and np.all((got >= policy.act_low) & (got <= policy.act_high))


HARNESS = r"""
#include <stdio.h>
#include "policy.h"
int main(int argc, char **argv) {
    FILE *in = fopen(argv[1], "rb"), *out = fopen(argv[2], "wb");
    float obs[DOCKJAX_POLICY_OBS_DIM], act[DOCKJAX_POLICY_ACT_DIM];
    if (argc != 3 || !in || !out) return 1;
    while (fread(obs, sizeof obs, 1, in) == 1) {
        dockjax_policy(obs, act);
        fwrite(act, sizeof act, 1, out);
    }
    return fclose(out) != 0;
}
"""


def test_c_matches_the_jax_actor(shipped, episodes, tmp_path):
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine")
    _, reference = shipped
    written = export.export(str(POLICY), "c", str(tmp_path / "policy.c"))
    assert sorted(os.path.basename(p) for p in written) == ["policy.c", "policy.h"]
    (tmp_path / "main.c").write_text(HARNESS)
    exe = tmp_path / "policy_test"
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror", "-o", str(exe),
                    str(tmp_path / "main.c"), str(tmp_path / "policy.c")], check=True,
                   capture_output=True)
    for obs, tol in _cases(episodes[1]):
        (tmp_path / "obs.bin").write_bytes(np.ascontiguousarray(obs, np.float32).tobytes())
        subprocess.run([str(exe), str(tmp_path / "obs.bin"), str(tmp_path / "act.bin")], check=True)
        got = np.fromfile(tmp_path / "act.bin", np.float32).reshape(-1, 8)
        assert got.shape == (len(obs), 8)
        assert np.abs(got - np.asarray(reference(obs))).max() <= tol


def test_c_sources_stand_alone(tmp_path):
    export.export(str(POLICY), "c", str(tmp_path / "p.c"))
    source, header = (tmp_path / "p.c").read_text(), (tmp_path / "p.h").read_text()
    assert [line for line in source.splitlines() if line.startswith("#include")] == ['#include "p.h"']
    assert "#include" not in header
    declared = [line for line in header.splitlines() if line.startswith(("void", "int", "float"))]
    assert declared == ["void dockjax_policy(const float obs[42], float act[8]);"]
    for word in ("malloc", "double", "static float", "math.h"):
        assert word not in source, word
    assert "static const float w0[21504]" in source  # 42 x 512, a const array


def test_onnx_metadata_carries_the_provenance(tmp_path):
    onnx = pytest.importorskip("onnx")
    path = str(tmp_path / "p.onnx")
    export.export(str(POLICY), "onnx", path)
    model = onnx.load(path)
    assert [(o.domain, o.version) for o in model.opset_import] == [("", export.OPSET)]
    meta = {p.key: p.value for p in model.metadata_props}
    side = json.loads(POLICY.with_suffix(".json").read_text())
    assert meta["training_commit"] == side["commit"]
    assert meta["env_config_sha256"] == policy.env_config_hash(side["env"])
    assert json.loads(meta["env_config"]) == side["env"]
    assert meta["checkpoint_sha256"] == hashlib.sha256(POLICY.read_bytes()).hexdigest()
    assert json.loads(str(np.load(POLICY)["meta"]))["init_policy_file"] in meta["normalizer_source"]
    assert meta["format"] == export.FORMAT and meta["normalizer_eps"] == "0.001"


def _small_policy(path, obs_dim):
    rng = np.random.default_rng(0)
    params = {"hidden_0": {"kernel": rng.normal(size=(obs_dim, 4)), "bias": np.zeros(4)},
              "out": {"kernel": rng.normal(size=(4, 8)), "bias": np.zeros(8)}}
    policy.save_policy(str(path), params, normalization.identity(obs_dim, 8), {"algo": "bc"})


@pytest.mark.parametrize("case", ["not_a_policy", "other_obs_size", "missing_folder", "bad_format",
                                  "wrong_suffix", "missing_file"])
def test_bad_input_is_one_line_and_writes_nothing(case, tmp_path, capsys):
    ckpt, fmt, out = str(POLICY), "onnx", str(tmp_path / "p.onnx")
    if case == "not_a_policy":
        ckpt = str(tmp_path / "notes.npz")
        pathlib.Path(ckpt).write_text("not a policy")
    elif case == "other_obs_size":
        ckpt = str(tmp_path / "small.npz")
        _small_policy(ckpt, 40)
    elif case == "missing_folder":
        out = str(tmp_path / "no" / "such" / "p.onnx")
    elif case == "bad_format":
        fmt = "tflite"
    elif case == "wrong_suffix":
        fmt = "c"
    else:
        ckpt = str(tmp_path / "absent.npz")
    before = set(os.listdir(tmp_path))
    assert export.main([f"--checkpoint={ckpt}", f"--format={fmt}", f"--out={out}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    needle = {"not_a_policy": "not a dockjax policy", "other_obs_size": "40-d observations",
              "missing_folder": "does not exist", "bad_format": "--format=tflite",
              "wrong_suffix": ".c path", "missing_file": "no such file"}[case]
    assert needle in err, err
    assert set(os.listdir(tmp_path)) == before  # nothing half-written
