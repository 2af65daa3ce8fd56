"""PPO on a tiny pure-JAX point-mass env (tests/agents/toy_env.py): no MJX compile.

Most tests share one config and one env instance, so the jitted init and training chunk
compile once for the module.
"""

import copy
import json
import logging
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dockjax import normalization, policy, sharding
from dockjax.agents import ppo
from dockjax.agents import ppo_update as pu
from dockjax.agents.networks import Actor
from dockjax.training.config import freeze

from .toy_env import PointMassEnv

ENV = PointMassEnv()
CHUNK = 10


def _config(**overrides):
    c = ppo.default_config()
    c.num_envs, c.rollout_steps = 32, 32
    c.steps_per_round = 32 * 32
    c.num_minibatches, c.update_epochs = 4, 4
    c.actor_lr = c.critic_lr = 3e-3  # the paper's 2e-6 would need millions of steps
    c.actor_hidden_sizes = (64, 64)
    c.init_log_std = -0.5
    c.rounds = 40
    c.update(overrides)
    return c


CFG = _config()


class Killed(Exception):
    pass


def _quiet(*_args, **_kwargs):
    pass


def _records(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _adam_counts(opt_state):
    adam = lambda x: isinstance(x, optax.ScaleByAdamState)
    return [int(s.count) for s in jax.tree_util.tree_leaves(opt_state, is_leaf=adam) if adam(s)]


def _progress(lines):
    """The progress lines among a run's lines (the others: resume, compile)."""
    return [m for m in lines if "ETA" in m]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run from scratch: the learning test and the resume baseline."""
    workdir = str(tmp_path_factory.mktemp("ppo_ref"))
    lines = []
    (state,), nz = ppo.train(CFG, ENV, [ppo.Run(workdir)], chunk_rounds=CHUNK,
                             print_fn=lines.append)
    return workdir, state, nz, lines


# --------------------------------------------------------------------------------------------
# GAE, the clipped objective, the KL early stop


def _gae_reference(r, v, nv, term, trunc, gamma, lam):
    t_len, b = r.shape
    adv = np.zeros_like(r)
    for i in range(b):
        nxt = 0.0
        for t in reversed(range(t_len)):
            if term[t, i]:
                adv[t, i] = r[t, i] - v[t, i]
            elif trunc[t, i]:
                adv[t, i] = r[t, i] + gamma * nv[t, i] - v[t, i]
            else:
                later = nxt if t < t_len - 1 else 0.0
                adv[t, i] = r[t, i] + gamma * nv[t, i] - v[t, i] + gamma * lam * later
            nxt = adv[t, i]
    return adv, adv + v


@pytest.mark.parametrize("lam", [1.0, 0.9])
def test_gae_matches_reference_loop(lam):
    rng = np.random.default_rng(0)
    shape = (17, 6)
    r, v, nv = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    u = rng.uniform(size=shape)
    term = (u < 0.15).astype(np.float32)
    trunc = ((u >= 0.15) & (u < 0.3)).astype(np.float32)
    adv, ret = pu.gae(r, v, nv, term, trunc, 0.95, lam)
    ref_adv, ref_ret = _gae_reference(r, v, nv, term, trunc, 0.95, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)
    # A time-out bootstraps from the terminal value; a termination does not.
    t, i = np.argwhere(trunc > 0)[0]
    nv2 = nv.copy()
    nv2[t, i] += 1.0
    adv2, _ = pu.gae(r, v, nv2, term, trunc, 0.95, lam)
    assert adv2[t, i] - adv[t, i] == pytest.approx(0.95, abs=1e-5)
    t, i = np.argwhere(term > 0)[0]
    nv2 = nv.copy()
    nv2[t, i] += 1.0
    np.testing.assert_array_equal(pu.gae(r, v, nv2, term, trunc, 0.95, lam)[0], adv)


def test_clipped_surrogate_gradient_vanishes_outside_clip():
    eps = 0.05
    grad = jax.vmap(jax.grad(lambda r, a: pu.clipped_surrogate(r, a, eps)))
    ratios = jnp.array([0.5, 0.94, 1.0, 1.04, 1.06, 2.0])
    g_pos = np.asarray(grad(ratios, jnp.ones_like(ratios)))
    g_neg = np.asarray(grad(ratios, -jnp.ones_like(ratios)))
    # A > 0: clipped (zero gradient) only above 1 + eps; below 1 - eps the min keeps r A.
    np.testing.assert_array_equal(g_pos, [1, 1, 1, 1, 0, 0])
    # A < 0: clipped only below 1 - eps.
    np.testing.assert_array_equal(g_neg, [0, 0, -1, -1, -1, -1])


def _synthetic_batch(actor_params, log_std, n=128, seed=0, logp_shift=0.0, adv_sign=None):
    rng = np.random.default_rng(seed)
    obs = jnp.asarray(rng.normal(size=(n, ENV.observation_size)), jnp.float32)
    action = jnp.asarray(rng.normal(size=(n, ENV.action_size)), jnp.float32)
    mean = Actor(ENV.action_size, (64, 64)).apply({"params": actor_params}, obs)
    logp = pu.gaussian_logp(mean, log_std, action)
    adv = rng.normal(size=n) if adv_sign is None else np.full(n, adv_sign)
    return pu.Batch(obs=obs, clean_obs=obs, action=action, old_logp=logp - logp_shift,
                     advantages=jnp.asarray(adv, jnp.float32),
                     returns=jnp.asarray(rng.normal(size=n), jnp.float32))


@pytest.mark.parametrize("adv_sign,shift,zero", [(1.0, 0.5, True), (-1.0, -0.5, True),
                                                 (1.0, 0.0, False), (1.0, -0.5, False)])
def test_actor_gradient_zero_when_clipped(adv_sign, shift, zero):
    """ratio = exp(shift) for every sample: outside the clip box on the pessimistic side the
    whole actor gradient (log sigma included) vanishes."""
    config = _config(normalize_advantages=False, entropy_coef=0.0)
    state = ppo.init(CFG, ENV, jax.random.PRNGKey(0))
    batch = _synthetic_batch(state.actor_params, state.log_std, logp_shift=shift, adv_sign=adv_sign)
    pp = {"actor": state.actor_params, "log_std": state.log_std}
    g_pp, g_cp = jax.grad(pu.loss, argnums=(1, 2), has_aux=True)(
        config, pp, state.critic_params, batch)[0]
    norm = sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree_util.tree_leaves(g_pp))
    assert (norm == 0.0) == zero
    assert sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree_util.tree_leaves(g_cp)) > 0


@pytest.fixture(scope="module")
def huge_lr_update():
    config = _config(actor_lr=1.0, critic_lr=1e-3)
    state = ppo.init(CFG, ENV, jax.random.PRNGKey(0))
    batch = _synthetic_batch(state.actor_params, state.log_std, n=256)
    fn = jax.jit(lambda s, b, train_actor: pu.update(config, s, b, jax.random.PRNGKey(1),
                                                      train_actor))
    return config, state, batch, fn


def test_kl_early_stop_skips_later_epochs(huge_lr_update):
    config, state, batch, fn = huge_lr_update
    new, m = fn(state, batch, True)
    kl, active = np.asarray(m["epoch_kl"]), np.asarray(m["epoch_active"])
    over = np.flatnonzero(kl > config.target_kl)
    assert over.size, f"the KL never exceeded the target: {kl}"
    first = over[0]
    assert first < config.update_epochs - 1, "the stop fired in the last epoch: nothing to skip"
    np.testing.assert_array_equal(active, np.arange(config.update_epochs) <= first)
    assert np.all(np.isnan(kl[first + 1:]))
    # Adam counts the updates actually applied: only those of epochs 0..first.
    applied = (first + 1) * config.num_minibatches
    assert _adam_counts(new.actor_opt_state) == [applied]
    assert _adam_counts(new.critic_opt_state) == [applied]
    assert float(m["epochs_run"]) == first + 1


def test_update_matmul_precision_reaches_its_dots_only():
    """The update's matmuls take the configured precision; the rollout's keep JAX's default."""
    state = ppo.init(CFG, ENV, jax.random.PRNGKey(0))
    config = _config(matmul_precision="BF16_BF16_F32")
    norm = normalization.identity(ENV.observation_size, ENV.action_size)
    text = str(jax.make_jaxpr(lambda s: ppo.train_round(config, ENV, norm, s))(state))
    marked, total = text.count("precision=BF16_BF16_F32"), text.count("dot_general[")
    assert 0 < marked < total  # the rollout actor's dots are not marked
    default = str(jax.make_jaxpr(lambda s: ppo.train_round(CFG, ENV, norm, s))(state))
    assert default.count("dot_general[") == total and "BF16" not in default
    with pytest.raises(ValueError, match="matmul_precision"):
        ppo.validate(_config(matmul_precision="bf16"))


def test_critic_warmup_freezes_actor_and_never_stops(huge_lr_update):
    config, state, batch, fn = huge_lr_update
    new, m = fn(state, batch, False)
    # With the actor frozen the KL stays zero, so no epoch is skipped.
    assert np.all(np.asarray(m["epoch_active"]))
    np.testing.assert_allclose(np.asarray(m["epoch_kl"]), 0.0, atol=1e-6)
    for a, b in zip(_leaves((new.actor_params, new.log_std, new.actor_opt_state)),
                    _leaves((state.actor_params, state.log_std, state.actor_opt_state)),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    assert _adam_counts(new.critic_opt_state) == [config.update_epochs * config.num_minibatches]
    assert any(not np.array_equal(a, b) for a, b in
               zip(_leaves(new.critic_params), _leaves(state.critic_params), strict=True))


def _moved_from_start(config):
    """One update on a synthetic batch (random advantages, no KL stop), the batch carrying the
    state's anchor where it has one -> (state before, state after, metrics, anchor KL of the
    updated actor's means from the starting ones)."""
    state = ppo.init(config, ENV, jax.random.PRNGKey(0))
    batch = _synthetic_batch(state.actor_params, state.log_std, n=256)
    start_mean = pu.actor_mean(state.actor_params, batch.obs)
    if state.anchor_params is not None:
        batch = batch.replace(anchor_mean=pu.actor_mean(state.anchor_params, batch.obs))
    new, m = jax.jit(lambda s, b: pu.update(config, s, b, jax.random.PRNGKey(1), True))(state, batch)
    moved = pu.anchor_kl(pu.actor_mean(new.actor_params, batch.obs), start_mean,
                         config.init_log_std)
    return state, new, m, float(moved)


def test_anchor_pulls_the_actor_back_to_the_starting_actor():
    """With anchor_coef > 0 the state keeps the starting actor and the same large update on
    the same random advantages leaves the actor's means far nearer the starting ones."""
    free = _config(actor_lr=1e-2, target_kl=None)
    free_start, _, m_free, moved_free = _moved_from_start(free)
    assert free_start.anchor_params is None and "anchor_kl" not in m_free
    pulled = _config(actor_lr=1e-2, target_kl=None, anchor_coef=100.0)
    start, new, m, moved = _moved_from_start(pulled)
    for a, b in zip(_leaves(new.anchor_params), _leaves(start.actor_params), strict=True):
        np.testing.assert_array_equal(a, b)
    assert moved_free > 0.01, moved_free  # the update does move the actor
    assert moved < 0.25 * moved_free, (moved, moved_free)
    assert 0.0 < float(m["anchor_kl"]) < moved_free
    with pytest.raises(ValueError, match="anchor_coef"):
        ppo.validate(_config(anchor_coef=-1.0))


def test_an_anchored_run_keeps_its_starting_actor_through_a_resume(tmp_path):
    """A run with the pull on logs its anchor KL, and a run killed after its first chunk and
    resumed keeps the starting actor (from its checkpoint) and ends as the uninterrupted one."""
    config = _config(anchor_coef=1.0, rounds=4)
    start = ppo.init(config, ENV, jax.random.PRNGKey(0)).actor_params
    (ref,), _ = ppo.train(config, ENV, [ppo.Run(str(tmp_path / "ref"))], chunk_rounds=2,
                          print_fn=_quiet)
    workdir, calls = str(tmp_path / "killed"), []

    def dies_after_the_first_chunk(line):
        calls.append(line)
        if len(_progress(calls)) == 2:
            raise Killed

    with pytest.raises(Killed):
        ppo.train(config, ENV, [ppo.Run(workdir)], chunk_rounds=2, print_fn=dies_after_the_first_chunk)
    lines = []
    (state,), _ = ppo.train(config, ENV, [ppo.Run(workdir)], chunk_rounds=2, print_fn=lines.append)
    assert lines[0].startswith("[ppo] resuming from round 2")
    assert all(r["anchor_kl"] > 0 for r in _records(workdir))
    assert "anchor KL" in _progress(lines)[-1]
    for a, b in zip(_leaves(state.anchor_params), _leaves(start), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_leaves(state), _leaves(ref), strict=True):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------------------------
# Starting from an offline policy, the auto-reset rollout


@pytest.fixture(scope="module")
def offline_policy(tmp_path_factory):
    rng = np.random.default_rng(3)
    obs_dim, act_dim = ENV.observation_size, ENV.action_size
    actor_params = Actor(act_dim, (64, 64)).init(jax.random.PRNGKey(7), jnp.zeros((1, obs_dim)))
    # Gentle pushes, so that some episodes leave the box and others run into the time limit.
    actor_params = jax.tree_util.tree_map(lambda x: 0.1 * x, actor_params)
    nz = normalization.Normalizer(
        obs_mean=jnp.asarray(rng.normal(size=obs_dim) * 0.2, jnp.float32),
        obs_std=jnp.asarray(rng.uniform(0.5, 2.0, size=obs_dim), jnp.float32),
        act_mean=jnp.asarray(rng.normal(size=act_dim) * 0.1, jnp.float32),
        act_std=jnp.asarray(rng.uniform(0.5, 1.5, size=act_dim), jnp.float32),
    )
    path = str(tmp_path_factory.mktemp("offline") / "td3bc.npz")
    policy.save_policy(path, actor_params["params"], nz, {"algo": "td3bc"})
    return path


def test_init_from_policy_first_mean_action_is_the_offline_actor(offline_policy):
    params, nz_file, _ = policy.load_policy(offline_policy)
    state, nz = ppo.init_from_policy(offline_policy, CFG, ENV, jax.random.PRNGKey(0))
    for a, b in zip(_leaves((nz.obs_mean, nz.obs_std, nz.act_mean, nz.act_std)),
                    _leaves((nz_file.obs_mean, nz_file.obs_std, nz_file.act_mean,
                             nz_file.act_std)), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(state.log_std, np.full(ENV.action_size, CFG.init_log_std))

    collect = jax.jit(lambda s: ppo.collect(freeze(CFG), ENV, nz, s, deterministic=True))
    _, traj = collect(state)
    expected = policy.act(params, nz_file, traj.obs)
    np.testing.assert_allclose(traj.action, expected, rtol=1e-5, atol=1e-5)

    # The sampling policy is that mean plus sigma * N(0, 1) in the normalised action space.
    sampling = ppo.make_policy()
    env_state = state.env_state
    keys = jax.random.split(jax.random.PRNGKey(5), 200)
    actions = jax.vmap(lambda k: sampling((state.actor_params, state.log_std, nz), None,
                                        env_state, k)[0])(keys)
    mean_n = nz.normalize_action(policy.act(params, nz_file, env_state.obs))
    z = (nz.normalize_action(actions) - mean_n) / np.exp(CFG.init_log_std)
    assert abs(float(z.mean())) < 0.05
    assert float(z.std()) == pytest.approx(1.0, abs=0.05)
    _check_autoreset(traj)


def _check_autoreset(traj):
    """The terminal transition is kept, the step after it starts a fresh episode."""
    ended = np.asarray(np.maximum(traj.terminated, traj.truncated)[:-1] > 0)
    assert ended.any() and np.asarray(traj.truncated).any() and np.asarray(traj.terminated).any()
    assert np.all(np.asarray(traj.valid))
    nxt, cur = np.asarray(traj.next_clean_obs[:-1]), np.asarray(traj.clean_obs[1:])
    np.testing.assert_array_equal(nxt[~ended], cur[~ended])
    # Fresh episodes start at rest inside the start box; terminal states are elsewhere.
    np.testing.assert_array_equal(cur[ended][:, 2:], 0.0)
    assert np.all(np.abs(cur[ended][:, :2]) <= ENV.start)
    assert not np.array_equal(nxt[ended], cur[ended])
    # Nothing but a time-out truncates, and only at the time limit (episodes start at t = 0).
    trunc_t = np.argwhere(np.asarray(traj.truncated) > 0)[:, 0]
    assert np.all(trunc_t == ENV.max_steps - 1)


# --------------------------------------------------------------------------------------------
# The host loop: learning, logging, export, resume


def test_ppo_learns_the_toy_task(reference):
    workdir, state, nz, lines = reference
    records = _records(workdir)
    assert [r["step"] for r in records] == list(range(CHUNK, CFG.rounds + 1, CHUNK))
    assert records[-1]["env_steps"] == CFG.rounds * CFG.steps_per_round
    first, last = records[0]["episode_return"], records[-1]["episode_return"]
    assert last > first + 8.0, (first, last)
    assert records[-1]["success_rate"] > records[0]["success_rate"] + 0.2
    # At this lr the KL stays under the paper's 0.05: the early stop must not fire.
    assert all(r["epochs_run"] == CFG.update_epochs for r in records)
    assert all(r["actor_trained"] == 1.0 for r in records)
    assert lines[0] == f"[ppo] no checkpoint yet in {workdir}, starting fresh"
    assert lines[1].startswith("[ppo] compiling the chunk program")
    assert lines[2].startswith("[ppo] compiled the chunk program")
    assert len(_progress(lines)) == len(records)
    assert "steps/s" in lines[-1] and "ETA" in lines[-1] and "100%" in lines[-1]
    # The exported policy is the final mean actor with its normaliser.
    params, nz_file, meta = policy.load_policy(os.path.join(workdir, "policy.npz"))
    assert meta["algo"] == "ppo" and meta["rounds"] == CFG.rounds
    for a, b in zip(_leaves(params), _leaves(state.actor_params), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(nz_file.obs_std, nz.obs_std)


def test_resume_after_kill_is_bitwise_identical(reference, tmp_path):
    ref_workdir, ref_state, _, _ = reference
    workdir = str(tmp_path / "killed")
    calls = []

    def dies_on_third_progress_line(line):
        calls.append(line)
        if len(_progress(calls)) == 3:  # after the round-30 metrics line, before its checkpoint
            raise Killed

    with pytest.raises(Killed):
        ppo.train(CFG, ENV, [ppo.Run(workdir)], chunk_rounds=CHUNK,
                  print_fn=dies_on_third_progress_line)
    assert [r["step"] for r in _records(workdir)] == [10, 20, 30]

    lines = []
    (state,), _ = ppo.train(CFG, ENV, [ppo.Run(workdir)], chunk_rounds=CHUNK, print_fn=lines.append)
    assert lines[0] == f"[ppo] resuming from round 20 of {CFG.rounds} ({workdir})"
    assert int(state.step) == int(ref_state.step) == CFG.rounds
    assert [r["step"] for r in _records(workdir)] == [10, 20, 30, 40]
    for a, b in zip(_leaves(state), _leaves(ref_state), strict=True):
        np.testing.assert_array_equal(a, b)
    ref, got = _records(ref_workdir), _records(workdir)
    for r, g in zip(ref, got, strict=True):
        assert r["episode_return"] == g["episode_return"]


def test_resume_refuses_a_different_config(reference):
    workdir = reference[0]
    before = _records(workdir)
    # Refused from the checkpoint's metadata alone, before anything is built or compiled.
    with pytest.raises(ValueError, match="clip_eps"):
        ppo.train(_config(clip_eps=0.2), ENV, [ppo.Run(workdir)], chunk_rounds=CHUNK,
                  print_fn=_quiet)
    with pytest.raises(ValueError, match="seed"):
        ppo.train(CFG, ENV, [ppo.Run(workdir)], seed=1, chunk_rounds=CHUNK, print_fn=_quiet)
    assert _records(workdir) == before


def test_config_product_is_checked():
    with pytest.raises(ValueError, match="steps_per_round"):
        ppo.validate(_config(num_envs=10))
    c = ppo.default_config()
    ppo.validate(c)
    assert (c.gamma, c.gae_lambda, c.clip_eps, c.target_kl, c.entropy_coef) == (
        0.99, 1.0, 0.05, 0.05, 0.005)
    assert (c.actor_lr, c.critic_lr, c.num_minibatches, c.update_epochs) == (2e-6, 2e-6, 4, 16)
    assert c.num_envs * c.rollout_steps == c.steps_per_round == 40_000
    assert c.init_log_std == -1.2 and c.rounds == 842


# --------------------------------------------------------------------------------------------
# Data parallelism (2 devices: tests/test_sharding.py, in a process with 2 host devices)


def test_state_shardings_and_mesh_checks():
    mesh = sharding.data_mesh(jax.devices()[:1])
    spec = ppo.state_shardings(mesh)
    for f in ppo.PER_ENV_FIELDS:
        assert getattr(spec, f).spec == jax.sharding.PartitionSpec(None, "data")  # (K, num_envs)
    assert spec.actor_params.is_fully_replicated and spec.rng.is_fully_replicated
    ppo.check_mesh(CFG, mesh)
    three = jax.sharding.AbstractMesh((3,), ("data",))
    with pytest.raises(ValueError, match="num_envs 32 and the minibatch size 256 .* 3 devices"):
        ppo.check_mesh(CFG, three)
    # 6 envs divide over 3 devices, and so do minibatches of 6 * 32 / 4 = 48; of 240 / 48 = 5
    # they do not.
    ppo.check_mesh(_config(num_envs=6, steps_per_round=6 * 32), three)
    with pytest.raises(ValueError, match="minibatch size 5"):
        ppo.check_mesh(_config(num_envs=6, rollout_steps=40, steps_per_round=240,
                               num_minibatches=48), three)


def test_resume_on_a_one_device_mesh_is_bitwise_the_plain_run(reference, tmp_path):
    """The reference run cut back to its round-20 checkpoint, resumed with `mesh=` a 1-device
    mesh: the restored state is placed on the mesh and the run is bit for bit the
    uninterrupted one without a mesh."""
    ref_workdir, ref_state, _, _ = reference
    workdir = tmp_path / "cut"
    shutil.copytree(ref_workdir, workdir)
    for step in (30, 40):
        shutil.rmtree(workdir / "checkpoints" / str(step))
    mesh = sharding.data_mesh(jax.devices()[:1])
    lines = []
    (state,), _ = ppo.train(CFG, ENV, [ppo.Run(str(workdir))], chunk_rounds=CHUNK,
                            print_fn=lines.append, mesh=mesh)
    assert lines[0].startswith("[ppo] resuming from round 20")
    assert [r["step"] for r in _records(str(workdir))] == [10, 20, 30, 40]
    # The run's state comes back from the mesh's program (the per-env split itself is
    # checked on 2 devices: tests/test_sharding.py).
    assert all(getattr(x.sharding, "mesh", None) == mesh for x in jax.tree_util.tree_leaves(state))
    for a, b in zip(_leaves(state), _leaves(ref_state), strict=True):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------------------------
# Runs side by side

# Few rounds: the toy task's large learning rate amplifies float-order differences (vmap
# batches the matmuls) until, after about eight rounds, an episode ends a step apart.
GROUP_CFG = _config(rounds=4)
GROUP_WARMUPS = (0, 4)  # the second run's actor stays frozen for all of its rounds
GROUP_CHUNK = 2


def _group_runs(dirs):
    return [ppo.Run(d, name=os.path.basename(d), warmup_rounds=w)
            for d, w in zip(dirs, GROUP_WARMUPS, strict=True)]


@pytest.fixture(scope="module")
def group_and_separate(tmp_path_factory):
    """The same two runs, side by side and one after another (K = 1 each)."""
    root = tmp_path_factory.mktemp("ppo_group")
    group_dirs = [str(root / f"group_w{w}") for w in GROUP_WARMUPS]
    lines = []
    grouped, _ = ppo.train(GROUP_CFG, ENV, _group_runs(group_dirs), seed=3,
                           chunk_rounds=GROUP_CHUNK, print_fn=lines.append)
    separate = []
    for w in GROUP_WARMUPS:
        cfg = _config(rounds=4, critic_warmup_rounds=w)
        separate += ppo.train(cfg, ENV, [ppo.Run(str(root / f"alone_w{w}"))], seed=3,
                              chunk_rounds=GROUP_CHUNK, print_fn=_quiet)[0]
    return group_dirs, grouped, separate, lines


def test_group_runs_are_the_separate_runs(group_and_separate):
    group_dirs, grouped, separate, lines = group_and_separate
    lines = _progress(lines)
    assert len(lines) == 4 and lines[0].startswith("[ppo group_w0]")
    assert lines[1].startswith("[ppo group_w4]")
    fresh = ppo.init(GROUP_CFG, ENV, jax.random.PRNGKey(3))
    for g, s in zip(grouped, separate, strict=True):
        assert int(g.step) == int(s.step) == GROUP_CFG.rounds
        for a, b in zip(_leaves((g.actor_params, g.critic_params, g.log_std)),
                        _leaves((s.actor_params, s.critic_params, s.log_std)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # Each run kept its own warm-up: the first trained its actor, the second never did.
    moved = lambda st: any(not np.array_equal(a, b) for a, b in
                           zip(_leaves(st.actor_params), _leaves(fresh.actor_params), strict=True))
    assert moved(grouped[0]) and not moved(grouped[1])
    for d in group_dirs:
        assert [r["step"] for r in _records(d)] == [2, 4]
        assert os.path.exists(os.path.join(d, "policy.npz"))


def test_group_killed_between_runs_resumes(group_and_separate, tmp_path):
    """Killed after the first run saved round 2 but before the second did: the checkpoints
    disagree, so the two go on together until the first is done, then the second alone, and
    they end where the uninterrupted group did."""
    _, grouped, _, _ = group_and_separate
    dirs = [str(tmp_path / f"w{w}") for w in GROUP_WARMUPS]
    calls = []

    def dies_on_second_line(line):
        calls.append(line)
        if len(_progress(calls)) == 2:
            raise Killed

    with pytest.raises(Killed):
        ppo.train(GROUP_CFG, ENV, _group_runs(dirs), seed=3, chunk_rounds=GROUP_CHUNK,
                  print_fn=dies_on_second_line)
    lines = []
    states, _ = ppo.train(GROUP_CFG, ENV, _group_runs(dirs), seed=3, chunk_rounds=GROUP_CHUNK,
                          print_fn=lines.append)
    assert lines[0].startswith("[ppo w0] resuming from round 2 of 4")
    assert lines[1].startswith("[ppo w4] no checkpoint yet")
    assert lines[2] == "[ppo] the runs stand at rounds [2, 0]: the ones behind go on in a smaller group"
    for s, g in zip(states, grouped, strict=True):
        assert int(s.step) == GROUP_CFG.rounds
        for a, b in zip(_leaves(s.actor_params), _leaves(g.actor_params), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    for d in dirs:
        assert [r["step"] for r in _records(d)] == [2, 4]


def test_group_in_halves_with_a_run_from_another_file(group_and_separate, tmp_path):
    """The baselines' schedule: run A (4 rounds) beside run B1 (2 rounds), stopped at round 2
    (`until`); then A's last 2 rounds beside B2, which starts from B1's export
    (`init_policy`). A ends where it does alone, and so does B2."""
    _, _, separate, _ = group_and_separate
    a, b1, b2 = (str(tmp_path / n) for n in ("a", "b1", "b2"))
    common = dict(seed=3, chunk_rounds=GROUP_CHUNK, print_fn=_quiet)
    ppo.train(GROUP_CFG, ENV, [ppo.Run(a, until=2), ppo.Run(b1, rounds=2)], **common)
    assert not os.path.exists(os.path.join(a, "policy.npz"))  # stopped short: continued later
    assert os.path.exists(os.path.join(b1, "policy.npz"))
    b1_policy = os.path.join(b1, "policy.npz")
    states, _ = ppo.train(GROUP_CFG, ENV, [ppo.Run(a), ppo.Run(b2, rounds=2, init_policy=b1_policy)],
                          **common)
    assert [int(st.step) for st in states] == [4, 2]
    assert [r["step"] for r in _records(a)] == [2, 4] and [r["step"] for r in _records(b2)] == [2]
    alone_b1 = str(tmp_path / "alone_b1")
    (fresh_b1,), _ = ppo.train(_config(rounds=2), ENV, [ppo.Run(alone_b1)], **common)
    (alone_b2,), _ = ppo.train(_config(rounds=2), ENV, [ppo.Run(
        str(tmp_path / "alone_b2"), init_policy=os.path.join(alone_b1, "policy.npz"))], **common)
    for got, want in ((states[0], separate[0]), (states[1], alone_b2)):
        for x, y in zip(_leaves((got.actor_params, got.critic_params, got.log_std)),
                        _leaves((want.actor_params, want.critic_params, want.log_std)), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    # B2 started from B1's actor: from a fresh one, it would be the 2-round run from scratch.
    assert not np.allclose(_leaves(states[1].actor_params)[0], _leaves(fresh_b1.actor_params)[0],
                           rtol=1e-4, atol=1e-5)


def test_runs_are_checked():
    with pytest.raises(ValueError, match="no runs"):
        ppo.train(GROUP_CFG, ENV, [], print_fn=_quiet)
    with pytest.raises(ValueError, match="critic_warmup_rounds"):
        ppo.train(GROUP_CFG, ENV, [ppo.Run("a", warmup_rounds=5)], print_fn=_quiet)
    with pytest.raises(ValueError, match=r"until = 5 must be in \[0, rounds = 4\]"):
        ppo.train(GROUP_CFG, ENV, [ppo.Run("a", until=5)], print_fn=_quiet)
    with pytest.raises(ValueError, match="task 'hover'"):
        ppo.train(GROUP_CFG, ENV, [ppo.Run("a", task="hover")], print_fn=_quiet)


def test_last_shorter_chunk_reuses_the_compiled_program(group_and_separate, tmp_path):
    """3 rounds in chunks of 2: the last chunk of 1 round runs the same program, the one
    compiled before the first chunk (a call of the jitted function would add to its cache).
    (The group fixture's runs alone compiled that program already.)"""
    cfg = _config(rounds=3)
    before = ppo._train_chunk._cache_size()
    lines, answers = [], iter([None, 0.25])  # an eval_fn with nothing to say at first
    (state,), _ = ppo.train(cfg, ENV, [ppo.Run(str(tmp_path))], seed=3, chunk_rounds=GROUP_CHUNK,
                            print_fn=lines.append, eval_fn=lambda p, n: next(answers), eval_every=1)
    assert sum(m.startswith("[ppo] compiling the chunk program") for m in lines) == 1, lines
    assert ppo._train_chunk._cache_size() == before
    assert int(state.step) == cfg.rounds
    records = _records(str(tmp_path))
    assert [r["step"] for r in records] == [2, 3]
    assert "eval/success" not in records[0] and records[1]["eval/success"] == 0.25
    assert " eval " not in _progress(lines)[0] and " eval 0.250" in _progress(lines)[1]
    nz = normalization.identity(ENV.observation_size, ENV.action_size)
    one, metrics = ppo.train_chunk(cfg, ENV, nz, ppo.stack([state]), 1, capacity=GROUP_CHUNK)
    assert int(one.step[0]) == int(state.step) + 1
    assert all(np.shape(v)[:2] == (1, 1) for v in jax.tree_util.tree_leaves(metrics))
    with pytest.raises(ValueError, match="capacity"):
        ppo.train_chunk(cfg, ENV, nz, ppo.stack([state]), GROUP_CHUNK + 1, capacity=GROUP_CHUNK)


@pytest.mark.parametrize("warmups", [[0], [0, 1]], ids=["one run", "two runs"])
def test_compile_chunk_builds_the_program_a_run_from_a_policy_calls(offline_policy, tmp_path,
                                                                    caplog, warmups):
    # A config no other test compiles (its clip), so the only compilation a run could find
    # is compile_chunk's. Its fresh actor would be 32-32; the runs start from the policy's 64-64.
    cfg = _config(rounds=2, clip_eps=0.0625 if len(warmups) == 1 else 0.0675,
                  actor_hidden_sizes=(32, 32))

    def run(config, workdir):
        ppo.train(config, ENV, [ppo.Run(str(workdir / f"w{w}"), warmup_rounds=w,
                                        init_policy=offline_policy) for w in warmups],
                  chunk_rounds=2, print_fn=_quiet)

    def chunk_compiles():
        return [r.getMessage() for r in caplog.records
                if "XLA compilation of jit(_chunk_body)" in r.getMessage()]

    ppo.compile_chunk(cfg, ENV, 2, warmups, actor_hidden_sizes=(64, 64))
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        run(cfg, tmp_path / "a")
    assert not chunk_compiles(), chunk_compiles()[0]
    if len(warmups) == 1:  # once: a run of another config compiles its chunk, so the check can fail
        # (another round count: the same XLA program, which the suite's executable cache hands
        # back, but a config that compile_chunk did not build, so the run compiles its own)
        caplog.clear()
        with caplog.at_level(logging.WARNING), jax.log_compiles():
            run(_config(rounds=3, clip_eps=cfg.clip_eps, actor_hidden_sizes=(32, 32)), tmp_path / "b")
        assert chunk_compiles()


def _relative_distance(x, y) -> float:
    """|x - y| / |y| over every leaf of two parameter trees."""
    a, b = np.concatenate([v.ravel() for v in _leaves(x)]), np.concatenate([v.ravel() for v in _leaves(y)])
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_training_seeds_side_by_side_are_each_seed_alone(group_and_separate, tmp_path):
    """Two runs of other seeds and other normalisers (two training seeds of a pipeline, each
    from its own dataset's statistics) in one call end where each does alone."""
    rng = np.random.default_rng(11)
    obs_dim, act_dim = ENV.observation_size, ENV.action_size
    identity = normalization.identity(obs_dim, act_dim)  # the group fixture's: compiled there
    nzs = [identity, identity.replace(
        obs_mean=jnp.asarray(rng.normal(size=obs_dim) * 0.2, jnp.float32),
        obs_std=jnp.asarray(rng.uniform(0.5, 2.0, size=obs_dim), jnp.float32))]
    seeds = (3, 5)
    common = dict(chunk_rounds=GROUP_CHUNK, print_fn=_quiet)
    together, _ = ppo.train(GROUP_CFG, ENV, [
        ppo.Run(str(tmp_path / f"seed{s}"), name=f"seed {s}", seed=s, normalizer=nz)
        for s, nz in zip(seeds, nzs, strict=True)], **common)
    params = lambda st: (st.actor_params, st.critic_params, st.log_std)  # noqa: E731
    apart = _relative_distance(params(together[0]), params(together[1]))
    for s, nz, got in zip(seeds, nzs, together, strict=True):
        (alone,), _ = ppo.train(GROUP_CFG, ENV, [ppo.Run(str(tmp_path / f"alone{s}"))],
                                normalizer=nz, seed=s, **common)
        # Up to float summation order: a normaliser per run is a vmapped operand, which
        # reorders the arithmetic, and Adam's 64 steps carry the differences on (single
        # weights differed by up to 3e-4); another seed is a distance of about `apart`.
        assert _relative_distance(params(got), params(alone)) < 1e-3 < 0.01 * apart
        for x, y in zip(_records(str(tmp_path / f"seed{s}")), _records(str(tmp_path / f"alone{s}")),
                        strict=True):
            assert x["step"] == y["step"] and x["episodes"] == y["episodes"]
            assert x["episode_return"] == pytest.approx(y["episode_return"], rel=1e-3, abs=1e-4)
        _, file_nz, meta = policy.load_policy(str(tmp_path / f"seed{s}" / "policy.npz"))
        np.testing.assert_array_equal(file_nz.obs_mean, nz.obs_mean)
        assert meta["seed"] == s


class _ToyWithTrueDynamics(PointMassEnv):
    """The toy env with a privileged vector in its info, as DockingEnv's true dynamics: the
    step count and a constant that its normalisation puts past the clip."""

    def _state(self, sim, *args):
        state = super()._state(sim, *args)
        priv = jnp.stack([sim.step.astype(jnp.float32), jnp.float32(50.0)])
        return state.replace(info={**state.info, "privileged": priv})

    def privileged_normalization(self):
        return np.zeros(2, np.float32), np.array([1.0, 2.0], np.float32)


def test_privileged_critic_sees_the_true_dynamics_scaled_and_clipped():
    env, config = _ToyWithTrueDynamics(), _config(critic_privileged=True)
    obs_dim = env.observation_size
    state = ppo.init(config, env, jax.random.PRNGKey(0))
    first = jax.tree_util.tree_leaves(state.critic_params)
    assert {x.shape for x in first if x.ndim == 2 and x.shape[0] != 128} == {(obs_dim + 2, 128)}
    nz = normalization.identity(obs_dim, env.action_size)
    state, traj = jax.jit(lambda s: ppo.collect(config, env, nz, s))(state)
    assert traj.privileged.shape == traj.next_privileged.shape == traj.reward.shape + (2,)
    norm = tuple(jnp.asarray(a) for a in env.privileged_normalization())
    batch, stats = ppo.make_batch(config, nz, state, traj, norm)
    flat = lambda x: np.asarray(x).reshape((-1,) + x.shape[2:])  # noqa: E731
    got = np.asarray(batch.clean_obs)
    np.testing.assert_array_equal(got[:, :obs_dim], flat(nz.normalize_obs(traj.clean_obs)))
    steps = flat(traj.privileged)[:, 0]
    assert steps.max() > ppo.PRIVILEGED_CLIP
    np.testing.assert_array_equal(got[:, obs_dim], np.minimum(steps, ppo.PRIVILEGED_CLIP))
    np.testing.assert_array_equal(got[:, obs_dim + 1], ppo.PRIVILEGED_CLIP)  # 50 / 2, clipped
    shifted = traj.replace(privileged=traj.privileged.at[..., 0].add(5.0),
                           next_privileged=traj.next_privileged.at[..., 0].add(5.0))
    _, stats_shifted = ppo.make_batch(config, nz, state, shifted, norm)
    assert float(stats_shifted["value_mean"]) != float(stats["value_mean"])
    new, m = jax.jit(lambda s: ppo.train_round(config, env, nz, s))(state)
    assert int(new.step) == 1 and np.isfinite(float(m["v_loss"]))
    with pytest.raises(ValueError, match="critic_privileged"):
        ppo.init(config, ENV, jax.random.PRNGKey(0))  # the plain toy env has none


class _ToyWithSeverity(PointMassEnv):
    """The toy env that says in its info the severity its resets and steps were given."""

    severity = 1.0

    def with_severity(self, severity):
        env = copy.copy(self)
        env.severity = severity
        return env

    def _state(self, sim, *args):
        state = super()._state(sim, *args)
        return state.replace(info={**state.info, "severity": jnp.asarray(self.severity, jnp.float32)})


def test_randomization_ramp_widens_round_by_round():
    """Round r flies an env of severity min(1, (r + 1) / ramp), its first resets included;
    an env without randomization to widen is refused."""
    env, config = _ToyWithSeverity(), _config(randomization_ramp_rounds=4)
    state = ppo.init(config, env, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(state.env_state.info["severity"], 0.25)
    nz = normalization.identity(env.observation_size, env.action_size)
    round_fn = jax.jit(lambda s: ppo.train_round(config, env, nz, s))
    for r in range(5):
        state, _ = round_fn(state)
        np.testing.assert_array_equal(state.env_state.info["severity"], min(1.0, (r + 1) / 4))
    with pytest.raises(ValueError, match="randomization_ramp_rounds"):
        ppo.init(config, ENV, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="randomization_ramp_rounds"):
        ppo.validate(_config(randomization_ramp_rounds=-1))
