"""The AMP discriminator on a toy transition distribution, and PPO+AMP on the point-mass env."""

import json
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import normalization, rollout
from dockjax.agents import amp, ppo

from .toy_env import PointMassEnv

OBS_DIM = 4
DRIFT = np.array([0.5, -0.5, 0.25, 0.0], np.float32)


def _disc_config(**overrides):
    c = amp.default_config()
    c.hidden_sizes = (64, 64)
    c.lr = 1e-3  # the default 1e-4 is tuned for long runs, not a test budget
    c.batch_size = 256
    c.update(overrides)
    return c


def _expert_pairs(rng, n):
    # Expert motion: a fixed drift. Off-centre, scaled states so the normaliser matters.
    s = (rng.normal(size=(n, OBS_DIM)) * 2.0 + 1.0).astype(np.float32)
    return s, s + DRIFT


def _random_pairs(rng, n):
    s = (rng.normal(size=(n, OBS_DIM)) * 2.0 + 1.0).astype(np.float32)
    return s, (rng.normal(size=(n, OBS_DIM)) * 2.0 + 1.0).astype(np.float32)


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(0)
    config = _disc_config()
    expert = amp.make_expert(*_expert_pairs(rng, 8192))
    policy = tuple(jnp.asarray(x) for x in _random_pairs(rng, 8192))
    state0 = amp.init(config, jax.random.PRNGKey(0), OBS_DIM, obs_mean=np.ones(OBS_DIM),
                      obs_std=np.full(OBS_DIM, 2.0))
    fn = jax.jit(lambda s, k: amp.update_many(config, s, expert, policy, k, 500))
    state, metrics = fn(state0, jax.random.PRNGKey(1))
    return config, state0, state, metrics


def test_discriminator_separates_expert_from_random(trained):
    config, state0, state, metrics = trained
    rng = np.random.default_rng(1)  # held-out samples
    e, r = _expert_pairs(rng, 2048), _random_pairs(rng, 2048)
    d_e = float(amp.discriminate(config, state, *e).mean())
    d_r = float(amp.discriminate(config, state, *r).mean())
    # The gradient penalty keeps D smooth, so it stops short of the +-1 targets.
    assert d_e > 0.3 and d_r < -0.3 and d_e - d_r > 0.8, (d_e, d_r)
    s_e = float(amp.style_reward(config, state, *e).mean())
    s_r = float(amp.style_reward(config, state, *r).mean())
    assert s_e > s_r + 0.3, (s_e, s_r)
    assert int(state.step) == 500 and float(metrics["disc_acc"]) > 0.9
    # Untrained, D cannot tell them apart.
    d0 = float(amp.discriminate(config, state0, *e).mean() - amp.discriminate(config, state0, *r).mean())
    assert abs(d0) < 0.5


def test_style_reward_formula(trained):
    config, _, state, _ = trained
    rng = np.random.default_rng(2)
    pairs = _random_pairs(rng, 64)
    d = np.asarray(amp.discriminate(config, state, *pairs))
    expected = np.maximum(0.0, 1.0 - 0.25 * (d - 1.0) ** 2)
    np.testing.assert_allclose(amp.style_reward(config, state, *pairs), expected, rtol=1e-6, atol=1e-6)
    assert np.all((expected >= 0) & (expected <= 1))


def test_gradient_penalty_nonzero_finite_and_weighted(trained):
    config, state0, state, _ = trained
    rng = np.random.default_rng(3)
    e = tuple(jnp.asarray(x) for x in _expert_pairs(rng, 256))
    p = tuple(jnp.asarray(x) for x in _random_pairs(rng, 256))
    loss = jax.jit(lambda st, e, p: amp.loss(config, st.params, st, e, p))
    for st in (state0, state):
        total, m = loss(st, e, p)
        gp = float(m["disc_gp"])
        assert np.isfinite(gp) and gp > 0.0
        assert float(total) == pytest.approx(float(m["disc_ls_loss"]) + 0.5 * config.gp_weight * gp,
                                             rel=1e-5)
    # The penalty is on expert inputs only: by hand for one sample via jax.grad of D.
    x = amp._inputs(state, e[0][:1], e[1][:1])
    g = jax.grad(lambda x: amp._apply(config, state.params, x).sum())(x)
    _, m1 = loss(state, (e[0][:1], e[1][:1]), (p[0][:1], p[1][:1]))
    assert float(m1["disc_gp"]) == pytest.approx(float(jnp.sum(g**2)), rel=1e-5)


def test_reward_mix_and_hook(trained):
    config, _, state, _ = trained
    rng = np.random.default_rng(4)
    task = rng.normal(size=(5, 3)).astype(np.float32)
    style = rng.uniform(size=(5, 3)).astype(np.float32)
    np.testing.assert_allclose(amp.mix_rewards(config, task, style),
                               config.task_weight * task + config.style_weight * style, rtol=1e-6)
    c2 = _disc_config(task_weight=0.3, style_weight=2.0)
    np.testing.assert_allclose(amp.mix_rewards(c2, task, style), 0.3 * task + 2.0 * style, rtol=1e-6)

    # The hook scores with the D the rollout faced, then updates it.
    s, s_next = _expert_pairs(rng, 15)

    # Only the fields the hook reads, shaped (T, B, ...).
    empty = {k: None for k in rollout.Trajectory.__dataclass_fields__}
    traj = rollout.Trajectory(**empty).replace(
        reward=jnp.asarray(task), clean_obs=jnp.asarray(s.reshape(5, 3, OBS_DIM)),
        next_clean_obs=jnp.asarray(s_next.reshape(5, 3, OBS_DIM)))
    hook = amp.RewardHook(_disc_config(updates_per_round=2))
    expert = amp.make_expert(*_expert_pairs(rng, 64))
    new, rewards, m = jax.jit(hook)(state, expert, traj, jax.random.PRNGKey(0))
    expected = 0.5 * task + 0.5 * np.asarray(amp.style_reward(config, state, traj.clean_obs,
                                                              traj.next_clean_obs))
    np.testing.assert_allclose(rewards, expected, rtol=1e-5, atol=1e-6)
    assert int(new.step) == int(state.step) + 2
    assert {"amp/d_expert", "amp/d_policy", "amp/disc_gp", "amp/style_reward"} <= set(m)
    assert hash(hook) == hash(amp.RewardHook(_disc_config(updates_per_round=2)))


# --------------------------------------------------------------------------------------------
# PPO with the AMP hook on the toy env


ENV = PointMassEnv()


def _toy_expert(n, seed=0):
    """A proportional controller v = clip(-2 p): the toy env's own dynamics, one step."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1.0, 1.0, size=(n, 2)).astype(np.float32)
    v = np.clip(-2.0 * p, -1.0, 1.0)
    v_next = np.clip(-2.0 * (p + ENV.dt * v), -1.0, 1.0)
    return np.concatenate([p, v], 1), np.concatenate([p + ENV.dt * v, v_next], 1)


def _ppo_amp_case():
    """A 4-round PPO config on the point mass, and the AMP hook's arguments for `train`."""
    c = ppo.default_config()
    c.num_envs, c.rollout_steps, c.steps_per_round = 16, 16, 256
    c.num_minibatches, c.update_epochs = 1, 1
    c.actor_lr = c.critic_lr = 3e-3
    c.actor_hidden_sizes = (32, 32)
    c.critic_hidden_sizes = (32, 32)
    c.rounds = 4
    dc = _disc_config(hidden_sizes=(32, 32), batch_size=64, updates_per_round=3)
    aux = amp.init(dc, jax.random.PRNGKey(2), ENV.observation_size)
    return c, dict(reward_hook=amp.RewardHook(dc), hook_aux=aux,
                   hook_data=amp.make_expert(*_toy_expert(1024)))


def test_ppo_with_amp_runs_logs_and_checkpoints(tmp_path):
    c, hook_kw = _ppo_amp_case()
    workdir = str(tmp_path / "ppo_amp")
    kw = dict(chunk_rounds=2, print_fn=lambda *_: None, **hook_kw)
    (state,), _ = ppo.train(c, ENV, [ppo.Run(workdir)], **kw)
    assert int(state.step) == 4 and int(state.aux.step) == 4 * 3
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    assert [r["step"] for r in records] == [2, 4]
    for r in records:
        for k in ("amp/d_expert", "amp/d_policy", "amp/disc_gp", "amp/disc_loss", "amp/style_reward",
                  "amp/mixed_reward", "reward_mean"):
            assert np.isfinite(r[k]), (k, r)
        assert 0.0 <= r["amp/style_reward"] <= 1.0
    # The discriminator state is checkpointed: a second call resumes at the end, unchanged.
    (again,), _ = ppo.train(c, ENV, [ppo.Run(workdir)], **kw)
    for a, b in zip(jax.tree_util.tree_leaves(again.aux), jax.tree_util.tree_leaves(state.aux),
                    strict=True):
        np.testing.assert_array_equal(a, b)


def test_runs_with_and_without_the_hook_side_by_side(tmp_path):
    """ppo.train with the AMP hook on in one run of two: each run is the one it is alone, the
    one without the hook exactly as if no hook existed (rewards, RNG, no hook state, no
    amp/ metrics), and its checkpoint resumes without a hook."""
    c, hook_kw = _ppo_amp_case()
    quiet = dict(chunk_rounds=2, print_fn=lambda *_: None)
    dirs = [str(tmp_path / "plain"), str(tmp_path / "amp")]
    grouped, _ = ppo.train(c, ENV, [ppo.Run(dirs[0], hooked=False), ppo.Run(dirs[1])], **hook_kw,
                           **quiet)
    (plain,), _ = ppo.train(c, ENV, [ppo.Run(str(tmp_path / "alone_plain"))], **quiet)
    (with_amp,), _ = ppo.train(c, ENV, [ppo.Run(str(tmp_path / "alone_amp"))], **hook_kw, **quiet)
    assert grouped[0].aux is None and int(grouped[1].aux.step) == 4 * 3
    for got, want in ((grouped[0], plain), (grouped[1], with_amp)):
        for a, b in zip(jax.tree_util.tree_leaves((got.actor_params, got.critic_params, got.aux)),
                        jax.tree_util.tree_leaves((want.actor_params, want.critic_params, want.aux)),
                        strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # The hook changed the AMP run, so the check above can tell the two apart.
    assert not np.allclose(jax.tree_util.tree_leaves(plain.actor_params)[0],
                           jax.tree_util.tree_leaves(with_amp.actor_params)[0])
    records = [json.loads(x) for x in open(os.path.join(dirs[0], "metrics.jsonl"))]
    assert records and not any(k.startswith("amp/") for r in records for k in r)
    first_amp = json.loads(open(os.path.join(dirs[1], "metrics.jsonl")).readline())
    assert any(k.startswith("amp/") for k in first_amp)
    (again,), _ = ppo.train(c, ENV, [ppo.Run(dirs[0])], **quiet)  # a plain checkpoint: resumes at its end
    assert int(again.step) == 4 and again.aux is None


def _own_hook(seed: int) -> dict:
    """A run's own expert pairs and discriminator state, as a training seed of its own has."""
    c, hook_kw = _ppo_amp_case()
    dc = hook_kw["reward_hook"].config
    return dict(hook_aux=amp.init(dc, jax.random.PRNGKey(10 + seed), ENV.observation_size),
                hook_data=amp.make_expert(*_toy_expert(1024, seed=seed)))


def test_runs_with_their_own_hook_data_side_by_side(tmp_path):
    """Two AMP runs (two training seeds), each with its own expert pairs and discriminator, in
    one program: each is the run it is alone with that data. A run without the hook beside
    them carries a stand-in."""
    c, hook_kw = _ppo_amp_case()
    hook = hook_kw["reward_hook"]
    quiet = dict(chunk_rounds=2, print_fn=lambda *_: None)
    own = [_own_hook(1), _own_hook(2)]
    runs = [ppo.Run(str(tmp_path / f"amp{i}"), seed=i, **own[i]) for i in (0, 1)]
    grouped, _ = ppo.train(c, ENV, runs + [ppo.Run(str(tmp_path / "plain"), hooked=False)],
                           reward_hook=hook, **quiet)
    alone = [ppo.train(c, ENV, [ppo.Run(str(tmp_path / f"alone{i}"), seed=i)], reward_hook=hook,
                       **own[i], **quiet)[0][0] for i in (0, 1)]
    for got, want in zip(grouped[:2], alone, strict=True):
        for a, b in zip(jax.tree_util.tree_leaves((got.actor_params, got.aux)),
                        jax.tree_util.tree_leaves((want.actor_params, want.aux)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # The two data sets trained two different discriminators, so the check above tells them apart.
    d0, d1 = (jax.tree_util.tree_leaves(x.aux.params)[0] for x in alone)
    assert not np.allclose(d0, d1)
    assert grouped[2].aux is None
    bad = dict(own[1], hook_data=amp.make_expert(*_toy_expert(512, seed=2)))
    with pytest.raises(ValueError, match="hook data has shapes"):
        ppo.train(c, ENV, [runs[0], ppo.Run(str(tmp_path / "bad"), **bad)], reward_hook=hook,
                  **quiet)


def test_compile_chunk_builds_the_program_of_runs_with_the_hook_on_some(tmp_path, caplog):
    """From shapes alone, the program `train` calls for a run without the hook beside one with
    it (the baselines' PPO beside AMP): the runs then compile no chunk of their own."""
    c, hook_kw = _ppo_amp_case()
    c.clip_eps = 0.0731  # a config no other test compiles: no executable of another to find
    c.rounds = 2
    shapes = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                                    (hook_kw["hook_aux"], hook_kw["hook_data"]))
    eps = normalization.identity(ENV.observation_size, ENV.action_size).eps  # train's, given none
    ppo.compile_chunk(c, ENV, 2, [0, 0], eps=eps, reward_hook=hook_kw["reward_hook"],
                      hook_aux=shapes[0], hook_data=shapes[1], hook_on=[False, True])
    runs = [ppo.Run(str(tmp_path / "plain"), hooked=False), ppo.Run(str(tmp_path / "amp"))]
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        ppo.train(c, ENV, runs, chunk_rounds=2, print_fn=lambda *_: None, **hook_kw)
    compiles = [r.getMessage() for r in caplog.records
                if "XLA compilation of jit(_chunk_body)" in r.getMessage()]
    assert not compiles, compiles[0]


def test_compile_chunk_builds_the_program_of_runs_with_their_own_hook_data(tmp_path, caplog):
    """From shapes alone, the program `train` calls for two runs with their own expert pairs
    (two seeds' AMP): the runs then compile no chunk of their own."""
    c, hook_kw = _ppo_amp_case()
    c.clip_eps = 0.0737  # a config no other test compiles: no executable of another to find
    c.rounds = 2
    own = [_own_hook(1), _own_hook(2)]
    as_shapes = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), t)
    pairs = ppo.PerRunHookData(as_shapes(jax.tree_util.tree_map(
        lambda *x: np.stack(x), *[o["hook_data"] for o in own])))
    eps = normalization.identity(ENV.observation_size, ENV.action_size).eps
    ppo.compile_chunk(c, ENV, 2, [0, 0], eps=eps, reward_hook=hook_kw["reward_hook"],
                      hook_aux=as_shapes(own[0]["hook_aux"]), hook_data=pairs)
    runs = [ppo.Run(str(tmp_path / f"amp{i}"), seed=i, **own[i]) for i in (0, 1)]
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        ppo.train(c, ENV, runs, chunk_rounds=2, print_fn=lambda *_: None,
                  reward_hook=hook_kw["reward_hook"])
    compiles = [r.getMessage() for r in caplog.records
                if "XLA compilation of jit(_chunk_body)" in r.getMessage()]
    assert not compiles, compiles[0]
