import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import sharding

CHECK = Path(__file__).with_name("sharding_check.py")


def _two_devices() -> dict:
    """The environment of a subprocess with 2 host devices, keeping the suite's XLA_FLAGS."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    return dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")


@pytest.fixture(scope="module")
def mesh():
    return sharding.data_mesh(jax.devices()[:1])


def test_mesh_axis_and_shardings(mesh):
    assert mesh.axis_names == ("data",) and sharding.num_shards(mesh) == 1
    assert sharding.batch_sharding(mesh).spec == jax.sharding.PartitionSpec("data")
    assert sharding.batch_sharding(mesh, 1).spec == jax.sharding.PartitionSpec(None, "data")
    assert sharding.replicated(mesh).is_fully_replicated


def test_pad_to_multiple(mesh):
    assert [sharding.pad_to_multiple(n, mesh) for n in (0, 1, 5)] == [1, 1, 5]
    two = jax.sharding.AbstractMesh((2,), ("data",))  # the arithmetic needs no real devices
    four = jax.sharding.AbstractMesh((4,), ("data",))
    assert [sharding.pad_to_multiple(n, two) for n in (1, 2, 5, 6)] == [2, 2, 6, 6]
    assert [sharding.pad_to_multiple(n, four) for n in (0, 3, 4, 9)] == [4, 4, 4, 12]


def test_shard_batch_places_tree(mesh):
    tree = {"x": np.arange(12.0).reshape(6, 2), "k": jax.random.split(jax.random.PRNGKey(0), 6)}
    out = sharding.shard_batch(tree, mesh)
    assert all(leaf.sharding == sharding.batch_sharding(mesh) for leaf in jax.tree.leaves(out))
    np.testing.assert_array_equal(np.asarray(out["x"]), tree["x"])
    assert sharding.shard_batch(None, mesh) is None  # nothing to place (params of a policy without any)


def test_divisibility_and_mismatch_errors():
    two = jax.sharding.AbstractMesh((2,), ("data",))
    with pytest.raises(ValueError, match=r"batch size 5 .* 2 devices"):
        sharding.check_divisible(5, two)
    sharding.check_divisible(6, two)
    with pytest.raises(ValueError, match="disagree"):
        sharding._leading_size({"a": np.zeros(3), "b": np.zeros(4)})


def test_pad_batch_repeats_last_row():
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    tree = (keys, jnp.arange(3.0))
    k5, x5 = sharding.pad_batch(tree, 5)
    np.testing.assert_array_equal(np.asarray(x5), [0, 1, 2, 2, 2])
    np.testing.assert_array_equal(np.asarray(k5[3]), np.asarray(keys[2]))
    assert sharding.pad_batch(tree, 3) is tree
    with pytest.raises(ValueError, match="size 2 < batch size 3"):
        sharding.pad_batch(tree, 2)


def test_sharded_jit_matches_jit(mesh):
    fn = lambda w, x: jnp.tanh(x @ w)
    w, x = jnp.eye(3) * 0.5, jnp.arange(12.0).reshape(4, 3)
    f = sharding.sharded_jit(fn, mesh, batch_argnums=(1,), replicated_argnums=(0,))
    out = f(w, x)
    np.testing.assert_allclose(np.asarray(out), np.asarray(jax.jit(fn)(w, x)), rtol=1e-6)
    assert out.sharding == sharding.batch_sharding(mesh)
    with pytest.raises(ValueError, match="both"):
        sharding.sharded_jit(fn, mesh, batch_argnums=(0,), replicated_argnums=(0,))


def test_maybe_initialize_distributed_is_noop_alone(monkeypatch):
    for v in ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS", "SLURM_NTASKS",
              "OMPI_COMM_WORLD_SIZE", "PMI_SIZE"):
        monkeypatch.delenv(v, raising=False)
    monkeypatch.setenv("SLURM_NTASKS", "1")  # a one-task allocation is not a distributed job
    assert sharding.maybe_initialize_distributed() is False
    assert jax.process_count() == 1


def test_two_device_evaluation_matches_one_device():
    env = _two_devices()
    proc = subprocess.run([sys.executable, str(CHECK), "60"], capture_output=True, text=True,
                          env=env, timeout=600, cwd=CHECK.parent.parent)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-2000:] + proc.stderr[-4000:]
    r = json.loads(lines[-1][len("RESULT "):])
    assert r["mesh1_devices"] == [0] and r["mesh2_devices"] == [0, 1]  # really split on 2 devices
    assert r["mesh2"] == r["mesh1"]
    # 5 episodes pad to 6 on 2 devices; the padding is dropped and the rest is unchanged.
    assert r["mesh2_padded5"] == {k: v[:5] for k, v in r["mesh1"].items()}
    # The test sees more than one kind of outcome (else identity would prove little).
    assert len(set(r["mesh1"]["steps"])) > 1 and len(set(r["mesh1"]["failure"])) > 1
    # No batch data crosses devices: the only collective allowed is the scalar "any env still
    # iterating" of MJX's vmapped solver loop.
    assert "all-gather" not in r["collectives"] and "all-to-all" not in r["collectives"]
    assert r["float"]["max_abs_diff"] <= 1e-5 and r["float"]["shape"] == [8, 20]


def _npz_leaves(path):
    with np.load(path) as f:
        return [f[f"arr_{i}"] for i in range(len(f.files))]


def _assert_leaves_close(a, b, **tol):
    la, lb = _npz_leaves(a), _npz_leaves(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(x, y, **tol)


def test_two_device_ppo_and_td3bc_match_one_device(tmp_path):
    """PPO (toy env: no MJX compile) and TD3BC on a 1- and a 2-device mesh, same seed and
    global batch: the same states within float tolerance (the split only changes the order
    of the summations), per-env leaves really split, params replicated, gradients all-reduced,
    and a killed PPO run resumed on 2 devices exactly as if uninterrupted."""
    env = _two_devices()
    proc = subprocess.run([sys.executable, str(CHECK), "agents", str(tmp_path)], capture_output=True,
                          text=True, env=env, timeout=600, cwd=CHECK.parent.parent)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-2000:] + proc.stderr[-4000:]
    r = json.loads(lines[-1][len("RESULT "):])
    tol = dict(rtol=1e-5, atol=1e-6)

    # PPO: per-env leaves split over both devices, params and optimiser states replicated.
    assert all(p == [[0, 1], False] for p in r["ppo_mesh2_per_env"])
    assert all(p == [[0, 1], True] for p in r["ppo_mesh2_params"])
    assert all(p == [[0], True] for p in r["ppo_mesh1_per_env"] + r["ppo_mesh1_params"])
    assert "all-reduce" in r["ppo_collectives"]
    mesh1, mesh2 = tmp_path / "ppo_mesh1.npz", tmp_path / "ppo_mesh2.npz"
    _assert_leaves_close(mesh2, mesh1, **tol)
    # The params really moved (else equality would prove little): leaf 0 is an actor bias.
    assert np.abs(_npz_leaves(mesh1)[0] - _npz_leaves(tmp_path / "ppo_init.npz")[0]).max() > 1e-3
    # Killed after round 1's checkpoint and resumed on 2 devices: bitwise the uninterrupted run;
    # a 1-device checkpoint resumed on 2 devices: the 1-device run within tolerance.
    for tag, ref, exact in (("resume_mesh2_mesh2", mesh2, True), ("resume_mesh1_mesh2", mesh1, False)):
        assert r[f"ppo_{tag}_first_line"].startswith("[ppo] resuming from round 1")
        if exact:
            for x, y in zip(_npz_leaves(tmp_path / f"ppo_{tag}.npz"), _npz_leaves(ref), strict=True):
                np.testing.assert_array_equal(x, y)
        else:
            _assert_leaves_close(tmp_path / f"ppo_{tag}.npz", ref, **tol)

    # TD3BC through offline_train.run: replicated state, minibatch split, gradients all-reduced
    # and no batch gathered.
    assert all(p == [[0, 1], True] for p in r["td3bc_mesh2_state"])
    assert r["td3bc_collectives"] == ["all-reduce"]
    _assert_leaves_close(tmp_path / "td3bc_mesh2.npz", tmp_path / "td3bc_mesh1.npz", **tol)
    moved = np.abs(_npz_leaves(tmp_path / "td3bc_mesh1.npz")[0] - _npz_leaves(tmp_path / "td3bc_init.npz")[0])
    assert moved.max() > 1e-3
