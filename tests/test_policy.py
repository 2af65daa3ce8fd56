"""The policy: its actor acts as the learners' Actor does, its file round-trips and refuses
what is not one, and its env-config hash counts the physics and leaves the reward out."""

import ast
import io
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import normalization, policy
from dockjax.agents import networks
from dockjax.sim import config as env_config

OBS, ACT = 6, 3


@pytest.fixture(scope="module")
def states():
    rng = np.random.default_rng(0)
    scale, shift = rng.uniform(0.5, 5.0, OBS), rng.normal(size=OBS) * 3.0
    draw = lambda n: (rng.normal(size=(n, OBS)) * scale + shift).astype(np.float32)
    return draw(4096), draw(512)


@pytest.fixture(scope="module")
def actor(states):
    train, _ = states
    acts = np.random.default_rng(1).normal(size=(len(train), ACT)).astype(np.float32) * 2.0 + 1.0
    nz = normalization.from_data(train, acts)
    net = networks.Actor(action_dim=ACT, hidden_sizes=(32, 16))
    params = jax.jit(net.init)(jax.random.PRNGKey(0), jnp.zeros((1, OBS)))["params"]
    return params, nz


def test_act_is_the_learners_actor_around_the_normaliser(actor, states):
    params, nz = actor
    held_out = states[1]
    a = policy.act(params, nz, held_out)
    assert a.shape == (512, ACT)
    obs_n = nz.normalize_obs(jnp.asarray(held_out))
    manual = nz.denormalize_action(networks.Actor(ACT, (32, 16)).apply({"params": params}, obs_n))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(manual))
    single = policy.act(params, nz, held_out[0])
    np.testing.assert_allclose(single, a[0], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="not an Actor parameter tree"):
        policy.actor_mean({"hidden_0": params["hidden_0"]}, obs_n)


def test_sample_draws_around_act_with_its_sigma(actor, states):
    params, nz = actor
    obs = states[1][0]
    log_std = jnp.full((ACT,), -0.5)
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    draws = jax.vmap(lambda k: policy.sample(params, nz, log_std, obs, k))(keys)
    to_n = lambda a: (np.asarray(a) - np.asarray(nz.act_mean)) / (np.asarray(nz.act_std) + nz.eps)
    np.testing.assert_allclose(to_n(draws).mean(0), to_n(policy.act(params, nz, obs)), atol=0.05)
    np.testing.assert_allclose(to_n(draws).std(0), np.exp(-0.5), rtol=0.06)
    again = policy.sample(params, nz, log_std, obs, keys[0])
    np.testing.assert_array_equal(np.asarray(again), np.asarray(draws[0]))


def test_policy_roundtrip_identical_actions(actor, states, tmp_path):
    params, nz = actor
    path = str(tmp_path / "policy.npz")
    policy.save_policy(path, params, nz, {"algo": "td3bc", "step": 7})
    loaded, nz2, meta = policy.load_policy(path, obs_dim=OBS, act_dim=ACT)
    assert meta["algo"] == "td3bc" and meta["step"] == 7 and "env_config_sha256" not in meta
    assert nz2.eps == nz.eps
    np.testing.assert_array_equal(np.asarray(policy.act(params, nz, states[1])),
                                  np.asarray(policy.act(loaded, nz2, states[1])))


def test_save_policy_makes_its_folder_and_records_the_env(actor, tmp_path):
    # A run of the baselines stage alone has no policies/ folder until its first export.
    params, nz = actor
    path = str(tmp_path / "new" / "policies" / "p.npz")
    cfg = env_config.default_config()
    policy.save_policy(path, params, nz, {"algo": "ppo"}, env_config=cfg)
    meta = policy.load_policy(path, obs_dim=OBS, act_dim=ACT)[2]
    assert meta["algo"] == "ppo"
    assert meta["env_config_sha256"] == policy.env_config_hash(cfg)
    assert policy.recorded_env_hash(path, meta) == policy.env_config_hash(cfg)


def test_env_hash_counts_physics_not_reward_or_the_noise_switch(tmp_path):
    base = env_config.default_config()
    h = policy.env_config_hash(base)
    assert h == policy.env_config_hash(base.to_dict())
    for field, value in (("mass", 2.7), ("solver_iterations", 4), ("noise_pos_std", 0.01),
                         ("task", "predock")):
        other = env_config.default_config()
        other[field] = value
        assert policy.env_config_hash(other) != h, field
    for field, value in (("alpha_force", 0.25), ("success_bonus", 0.0), ("noise", True)):
        other = env_config.default_config()
        other[field] = value
        assert policy.env_config_hash(other) == h, field
    # Randomization's fields count only while it is on (off, a nominal episode ignores them).
    other = env_config.default_config()
    other.wind_drag, other.randomization.mass_b = 0.5, (0.5, 2.0)
    assert policy.env_config_hash(other) == h
    without = {k: v for k, v in base.to_dict().items()
               if k not in ("randomization", "max_latency_steps", "wind_drag", "gust_tau",
                            "gust_length_scale", "drift_tau")}
    assert policy.env_config_hash(without) == h  # a config from before they existed
    # So do the thrust estimator's: off (rate 0), its bounds change nothing.
    est = env_config.default_config()
    est.thrust_scale_limits = (0.8, 1.5)
    assert policy.env_config_hash(est) == h
    assert policy.env_config_hash({k: v for k, v in base.to_dict().items()
                                   if k not in ("thrust_estimation_rate", "thrust_scale_limits")}) == h
    est.thrust_estimation_rate = 20.0
    assert policy.env_config_hash(est) != h
    # The paper's mixer is a config from before the field existed; the other one is not.
    assert policy.env_config_hash({k: v for k, v in base.to_dict().items() if k != "mixer"}) == h
    mixed = env_config.default_config()
    mixed.mixer = "yaw_last"
    assert policy.env_config_hash(mixed) != h
    other.randomization.enabled = True
    randomized = policy.env_config_hash(other)
    assert randomized != h
    other.randomization.mass_b = (0.9, 1.1)
    assert policy.env_config_hash(other) != randomized
    # A file that records no hash is judged by the env config in the JSON beside it.
    path = tmp_path / "old.npz"
    (tmp_path / "old.json").write_text('{"env": {"mass": 3.0}}')
    assert policy.recorded_env_hash(str(path), {}) == policy.env_config_hash({"mass": 3.0})
    assert policy.recorded_env_hash(str(tmp_path / "none.npz"), {}) is None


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


def test_policy_file_errors_name_the_key(actor, tmp_path):
    params, nz = actor
    path = str(tmp_path / "policy.npz")
    policy.save_policy(path, params, nz, {})
    bad = str(tmp_path / "bad.npz")

    _rewrite(path, bad, actor__hidden_1__kernel=np.zeros((32, 17), np.float32))
    with pytest.raises(policy.PolicyFileError, match="actor/hidden_1/kernel"):
        policy.load_policy(bad)

    _rewrite(path, bad, normalizer__act_std=None)
    with pytest.raises(ValueError, match="normalizer/act_std"):
        policy.load_policy(bad)

    _rewrite(path, bad, actor__out__bias=None)
    with pytest.raises(ValueError, match="actor/out/bias"):
        policy.load_policy(bad)

    with pytest.raises(ValueError, match="actor/hidden_0/kernel"):
        policy.load_policy(path, obs_dim=7)
    with pytest.raises(ValueError, match="actor/out/kernel"):
        policy.load_policy(path, act_dim=8)


def test_policy_file_refuses_pickled_objects(actor, tmp_path):
    params, nz = actor
    path = str(tmp_path / "policy.npz")
    policy.save_policy(path, params, nz, {})
    bad = str(tmp_path / "bad.npz")
    _rewrite(path, bad, meta=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(ValueError):
        policy.load_policy(bad)


def test_the_policy_and_data_layers_import_no_learner():
    """policy, data, evaluate, export and the expert data stand below the learners."""
    root = pathlib.Path(__file__).parents[1] / "dockjax"
    files = [root / "policy.py", root / "evaluate.py", root / "export.py", root / "expert_data.py",
             *sorted((root / "data").glob("*.py"))]
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.startswith("dockjax.agents") for n in names), (f.name, names)
