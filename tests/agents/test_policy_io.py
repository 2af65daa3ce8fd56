import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import normalization
from dockjax.agents import networks, policy_io


@pytest.fixture()
def policy(linear_data):
    nz = normalization.from_data(linear_data.observations, linear_data.actions)
    actor = networks.Actor(action_dim=3, hidden_sizes=(32, 16))
    params = jax.jit(actor.init)(jax.random.PRNGKey(0), jnp.zeros((1, 6)))["params"]
    return params, nz


def test_policy_roundtrip_identical_actions(policy, linear_data, tmp_path):
    params, nz = policy
    path = str(tmp_path / "policy.npz")
    policy_io.save_policy(path, params, nz, {"algo": "td3bc", "step": 7})
    loaded, nz2, meta = policy_io.load_policy(path, obs_dim=6, act_dim=3)
    assert meta["algo"] == "td3bc" and meta["step"] == 7
    assert nz2.eps == nz.eps
    a = policy_io.actor_apply(params, nz, linear_data.held_out)
    b = policy_io.actor_apply(loaded, nz2, linear_data.held_out)
    assert a.shape == (512, 3)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # actor_apply is eq. (9) around the actor: raw -> normalised -> actor -> raw.
    obs_n = nz.normalize_obs(linear_data.held_out)
    manual = nz.denormalize_action(networks.Actor(3, (32, 16)).apply({"params": params}, obs_n))
    np.testing.assert_allclose(a, manual, rtol=1e-6)
    single = policy_io.actor_apply(loaded, nz2, linear_data.held_out[0])
    np.testing.assert_allclose(single, b[0], rtol=1e-5, atol=1e-6)


def test_save_policy_makes_its_folder(policy, tmp_path):
    # A run of the baselines stage alone has no policies/ folder until its first export.
    params, nz = policy
    path = str(tmp_path / "new" / "policies" / "p.npz")
    policy_io.save_policy(path, params, nz, {"algo": "ppo"})
    assert policy_io.load_policy(path, obs_dim=6, act_dim=3)[2]["algo"] == "ppo"


def _rewrite(path, out, **changes):
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    for k, v in changes.items():
        k = k.replace("__", "/")
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with open(out, "wb") as f:
        f.write(buf.getvalue())


def test_policy_file_errors_name_the_key(policy, tmp_path):
    params, nz = policy
    path = str(tmp_path / "policy.npz")
    policy_io.save_policy(path, params, nz, {})
    bad = str(tmp_path / "bad.npz")

    _rewrite(path, bad, actor__hidden_1__kernel=np.zeros((32, 17), np.float32))
    with pytest.raises(ValueError, match="actor/hidden_1/kernel"):
        policy_io.load_policy(bad)

    _rewrite(path, bad, normalizer__act_std=None)
    with pytest.raises(ValueError, match="normalizer/act_std"):
        policy_io.load_policy(bad)

    _rewrite(path, bad, actor__out__bias=None)
    with pytest.raises(ValueError, match="actor/out/bias"):
        policy_io.load_policy(bad)

    with pytest.raises(ValueError, match="actor/hidden_0/kernel"):
        policy_io.load_policy(path, obs_dim=7)
    with pytest.raises(ValueError, match="actor/out/kernel"):
        policy_io.load_policy(path, act_dim=8)


def test_policy_file_refuses_pickled_objects(policy, tmp_path):
    params, nz = policy
    path = str(tmp_path / "policy.npz")
    policy_io.save_policy(path, params, nz, {})
    bad = str(tmp_path / "bad.npz")
    _rewrite(path, bad, meta=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(ValueError):
        policy_io.load_policy(bad)
