"""The fine-tune's and the baselines' stages: which runs train side by side, from what, and the
programs compiled ahead for them (ppo.train and its compile replaced by recorders)."""

import json
import os
import shutil

import jax
import numpy as np
import pytest

from dockjax import data
from dockjax.pipeline import assess, checks, layout, online, plan
from dockjax.sim import DockingEnv
from tests.pipeline.tiny import seed_at, tiny


def _fake_metrics_and_export(workdir, rounds, steps_per_round, export_path, first_round=1):
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "metrics.jsonl"), "a") as f:
        for r in range(first_round, rounds + 1):
            f.write(json.dumps({"step": r, "env_steps": r * steps_per_round,
                                "episode_return": float(r)}) + "\n")
    if export_path is not None:
        with open(export_path, "wb") as f:
            f.write(b"policy")


def _baselines_case(tmp_path, monkeypatch):
    """The baselines stage's config and dataset, with ppo.train replaced by a recorder that
    writes what the pipeline reads back."""
    import numpy as np

    from dockjax import data
    from dockjax.agents import ppo
    from tests.data.synthetic import SEEDS, make_traj

    ds = tmp_path / "dataset"
    data.write_minari(ds, make_traj(np.random.default_rng(0)), SEEDS)
    calls = []

    def fake_train(config, env, runs, normalizer=None, reward_hook=None, hook_data=None, **_):
        assert normalizer is None  # each fresh run brings its seed's dataset's
        rounds = [r.rounds for r in runs]
        until = [r.rounds if r.until is None else r.until for r in runs]
        calls.append({"dirs": [os.path.relpath(r.workdir, tmp_path) for r in runs],
                      "tasks": [r.task for r in runs], "rounds": rounds, "until": until,
                      "init": [r.init_policy for r in runs], "hooked": [r.hooked for r in runs],
                      "hook": reward_hook, "seeds": [r.seed for r in runs],
                      "pairs": None if hook_data is None else hook_data.obs.shape[0],
                      "own": [r.hook_data for r in runs], "own_aux": [r.hook_aux for r in runs],
                      "noise": env.config.noise, "env_task": env.config.task,
                      "means": [None if r.normalizer is None else np.asarray(r.normalizer.obs_mean)
                                for r in runs], "lr": config.actor_lr, "aux": _.get("hook_aux")})
        for i, r in enumerate(runs):
            path = os.path.join(r.workdir, "metrics.jsonl")
            done = len(open(path).readlines()) if os.path.exists(path) else 0
            _fake_metrics_and_export(r.workdir, until[i], config.steps_per_round,
                                     r.export if until[i] == rounds[i] else None, done + 1)
        return [None] * len(runs), normalizer

    monkeypatch.setattr(ppo, "train", fake_train)
    c = tiny()
    c.baselines.runs = plan.BASELINES
    c.baselines.ppo.rounds = c.finetune.ppo.rounds = 10
    c.baselines.predock_fraction = 0.3
    c.baselines.amp_max_transitions = 20
    os.makedirs(tmp_path / "policies")
    checks.validate(c)
    return c, ds, calls


def _two_seeds(tmp_path, c) -> list:
    """config c at two seeds, laid out as pipeline.run does, each with its own dataset."""
    from tests.data.synthetic import SEEDS, make_traj

    c.seeds = 2
    seeds = []
    for i, (ci, wi) in enumerate(layout.seed_configs(c, str(tmp_path))):
        ds = os.path.join(wi, "dataset")
        data.write_minari(ds, make_traj(np.random.default_rng(10 + i)), SEEDS)
        os.makedirs(os.path.join(wi, "policies"))
        seeds.append(seed_at(ci, wi, ds, index=i))
    return seeds


def test_baselines_side_by_side_wiring(tmp_path, monkeypatch):
    """The three baselines in one program, in two halves (scratch's first 30 % beside the two
    pre-dock stages, then the rest beside the two docking stages, each from its pre-dock
    stage's policy), with AMP's hook on in its own runs only."""
    import numpy as np

    from dockjax import data
    from dockjax.agents import amp
    from dockjax.sim import DockingEnv

    c, ds, calls = _baselines_case(tmp_path, monkeypatch)
    [paths] = online.stage_baselines([seed_at(c, tmp_path, ds)], DockingEnv(c.env), lambda _: None)
    assert sorted(paths) == sorted(plan.BASELINES) and all(os.path.exists(p) for p in paths.values())
    scratch, cl, am = "baselines/ppo_scratch", "baselines/ppo_curriculum", "baselines/amp_curriculum"
    assert [(g["dirs"], g["tasks"], g["rounds"], g["until"], g["hooked"]) for g in calls] == [
        ([scratch, cl + "/stage1", am + "/stage1"], ["dock", "predock", "predock"], [10, 3, 3], [3, 3, 3],
         [False, False, True]),
        ([scratch, cl + "/stage2", am + "/stage2"], ["dock"] * 3, [10, 7, 7], [10, 7, 7],
         [False, False, True])]
    assert calls[0]["init"] == [None] * 3
    init2 = calls[1]["init"]
    assert init2[0] is None and init2[1].endswith(cl + "/stage1.npz")
    assert init2[2].endswith(am + "/stage1.npz")
    stats = data.read_stats(ds)
    for g in calls:
        assert g["noise"] and g["env_task"] == "dock" and g["lr"] == c.baselines.ppo.actor_lr
        assert isinstance(g["hook"], amp.RewardHook) and g["pairs"] == 20
        assert g["seeds"] == [c.seed] * 3
        for i, mean in zip(g["init"], g["means"], strict=True):  # fresh: the dataset's statistics
            assert (mean is None) == (i is not None)
            if mean is not None:
                np.testing.assert_allclose(mean, stats["obs_mean"], rtol=1e-6)
    meta = json.loads(open(paths["ppo_scratch"][:-4] + ".json").read())
    assert meta["trained_with"] == list(plan.BASELINES)
    spr = c.baselines.ppo.steps_per_round
    curves = assess.baseline_curves(str(tmp_path))
    for label in ("PPO", "PPO CL", "AMP CL"):  # scratch over both halves; the curricula's two stages
        np.testing.assert_array_equal(curves[label][0], spr * np.arange(1, 11))
    np.testing.assert_array_equal(curves["PPO CL"][1], [1, 2, 3, 1, 2, 3, 4, 5, 6, 7])
    # A second call finds every policy and trains nothing.
    calls.clear()
    online.stage_baselines([seed_at(c, tmp_path, ds)], DockingEnv(c.env), lambda _: None)
    assert calls == []


def test_baselines_compile_job_builds_the_program_the_stage_calls(tmp_path, monkeypatch):
    """The job's program takes what the stage's two halves pass `ppo.train`: three runs with
    task flags, AMP's hook on in its run alone, its expert pairs and discriminator state of
    the stage's shapes, the dataset normaliser's eps; none once every baseline is exported."""
    from dockjax import data
    from dockjax.agents import amp, ppo
    from dockjax.sim import DockingEnv

    c, ds, calls = _baselines_case(tmp_path, monkeypatch)
    jobs = []
    monkeypatch.setattr(ppo, "compile_chunk", lambda *args, **kw: jobs.append((args, kw)))
    seed, env = seed_at(c, tmp_path, ds), DockingEnv(c.env)
    online.baselines_compile_job([seed], env)()
    online.stage_baselines([seed], env, lambda _: None)
    (cfg, job_env, chunk, warmups), kw = jobs[0]
    assert cfg == c.baselines.ppo and job_env == env.variant(noise=bool(c.baselines.noise))
    assert chunk == c.finetune.chunk_rounds and warmups == [c.baselines.ppo.critic_warmup_rounds] * 3
    assert kw["tasked"] and not kw["per_run"] and kw["eps"] == data.read_normalizer(ds).eps
    for call in calls:  # both halves: one program
        assert kw["hook_on"] == call["hooked"] and kw["reward_hook"] == call["hook"]
        assert isinstance(kw["hook_data"], amp.ExpertData)
        assert kw["hook_data"].obs.shape == (call["pairs"], env.observation_size)
        shapes = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype), tree)  # noqa: E731
        assert shapes(kw["hook_aux"]) == shapes(call["aux"])
    assert online.baselines_compile_job([seed], env) is None


def test_baselines_compile_job_of_two_seeds_stacks_their_pairs(tmp_path, monkeypatch):
    """Two seeds with AMP: one program for all six runs, each seed's normaliser and expert
    pairs its own (stacked along the runs), the hook on in the AMP runs."""
    from dockjax.agents import ppo

    c, _, calls = _baselines_case(tmp_path, monkeypatch)
    jobs = []
    monkeypatch.setattr(ppo, "compile_chunk", lambda *args, **kw: jobs.append((args, kw)))
    seeds, env = _two_seeds(tmp_path, c), DockingEnv(c.env)
    online.baselines_compile_job(seeds, env)()
    online.stage_baselines(seeds, env, lambda _: None)
    (_, _, _, warmups), kw = jobs[0]
    assert len(warmups) == 6 and kw["per_run"] and kw["tasked"]
    pairs = kw["hook_data"]
    assert isinstance(pairs, ppo.PerRunHookData)
    for call in calls:  # both halves: one program
        assert kw["hook_on"] == call["hooked"] and kw["reward_hook"] == call["hook"]
        own = [d for d in call["own"] if d is not None]
        assert pairs.data.obs.shape == (6, *own[0].obs.shape)
        shapes = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype), tree)  # noqa: E731
        assert shapes(kw["hook_aux"]) == shapes(next(a for a in call["own_aux"] if a is not None))


def test_baselines_without_amp_leave_the_hook_out(tmp_path, monkeypatch):
    """Scratch alone: one half, no pre-dock stage beside it, no hook."""
    from dockjax.sim import DockingEnv

    c, ds, calls = _baselines_case(tmp_path, monkeypatch)
    c.baselines.runs = ("ppo_scratch",)
    online.stage_baselines([seed_at(c, tmp_path, ds)], DockingEnv(c.env), lambda _: None)
    assert [(g["dirs"], g["rounds"], g["until"], g["hook"]) for g in calls] == [
        (["baselines/ppo_scratch"], [10], [10], None)]


def test_finetune_warmup_ablation(tmp_path, monkeypatch):
    """With the ablation on, the fine-tune runs twice from the same policy, side by side in
    one program, differing only in the critic warm-up, and both rows reach the table."""
    from dockjax.agents import ppo
    from dockjax.sim import DockingEnv

    calls = []

    def fake_train(config, env, runs, **_):
        assert not calls, "one call for both runs"
        for r in runs:
            calls.append((r.warmup_rounds, config.rounds, r.init_policy, r.workdir))
            with open(r.export, "wb") as f:
                f.write(b"policy")
        return [None] * len(runs), None

    monkeypatch.setattr(ppo, "train", fake_train)
    c = tiny()
    c.finetune.ppo.rounds = c.baselines.ppo.rounds = 10
    c.finetune.warmup_ablation_rounds = 3
    checks.validate(c)
    os.makedirs(tmp_path / "policies")
    src = tmp_path / "policies" / "td3bc.npz"
    src.write_bytes(b"offline")
    [paths] = online.stage_finetune([seed_at(c, tmp_path, policies={"td3bc": str(src)})],
                                    DockingEnv(c.env), lambda _: None)
    assert sorted(paths) == ["td3bc_ppo", "td3bc_ppo_warmup"]
    assert [k[:3] for k in calls] == [(0, 10, str(src)), (3, 10, str(src))]
    assert calls[0][3] != calls[1][3]  # separate run folders, so neither resumes the other
    meta = json.loads((tmp_path / "policies" / "td3bc_ppo_warmup.json").read_text())
    assert meta["config"]["critic_warmup_rounds"] == 3
    assert meta["trained_with"] == ["td3bc_ppo", "td3bc_ppo_warmup"]
    assert plan.DISPLAY["td3bc_ppo_warmup"] == "TD3BC+PPO, critic warm-up"
    c.finetune.warmup_ablation_rounds = 10
    with pytest.raises(ValueError, match="warmup_ablation_rounds"):
        checks.validate(c)


def test_baselines_of_two_seeds_train_side_by_side(tmp_path, monkeypatch):
    """Both seeds' baselines share one program a half, each run with its seed and its seed's
    dataset statistics, in its seed's folder; each seed's AMP runs with its own expert pairs
    and discriminator, and one seed after the other where the seeds' pair counts differ."""
    c, _, calls = _baselines_case(tmp_path, monkeypatch)
    c.baselines.runs = ("ppo_scratch", "ppo_curriculum")
    seeds = _two_seeds(tmp_path, c)
    env = DockingEnv(c.env)
    paths = online.stage_baselines(seeds, env, lambda _: None)
    half1 = [f"seed_{i}/baselines/{d}" for i in (0, 1) for d in ("ppo_scratch", "ppo_curriculum/stage1")]
    assert [g["dirs"] for g in calls] == [half1, [d.replace("stage1", "stage2") for d in half1]]
    for g in calls:
        assert g["seeds"] == [0, 0, 1, 1] and g["tasks"][0] == "dock"
        for run, mean in enumerate(g["means"]):
            if mean is not None:  # a fresh actor: its seed's dataset's statistics
                want = data.read_stats(seeds[run // 2].dataset)["obs_mean"]
                np.testing.assert_allclose(mean, want, rtol=1e-6)
    assert not np.allclose(calls[0]["means"][0], calls[0]["means"][2])
    assert paths[1]["ppo_scratch"] == os.path.join(seeds[1].workdir, "policies", "ppo_scratch.npz")
    meta = json.loads(open(paths[1]["ppo_curriculum"][:-4] + ".json").read())
    assert meta["seed"] == 1 and meta["trained_with"] == [
        "ppo_scratch seed 0", "ppo_curriculum seed 0", "ppo_scratch seed 1", "ppo_curriculum seed 1"]
    calls.clear()
    for s in seeds:
        s.config.baselines.runs = plan.BASELINES
    amp_dirs = [f"seed_{i}/baselines/amp_curriculum/stage1" for i in (0, 1)]
    online.stage_baselines(seeds, env, lambda _: None)
    assert [g["dirs"] for g in calls] == [amp_dirs, [d.replace("stage1", "stage2") for d in amp_dirs]]
    for g in calls:  # no shared pairs: each run its seed's own, of one shape
        assert g["seeds"] == [0, 1] and g["pairs"] is None and g["hook"] is not None
        own = [(d.obs, d.next_obs) for d in g["own"]]
        assert own[0][0].shape == own[1][0].shape == (c.baselines.amp_max_transitions, env.observation_size)
        assert not np.allclose(own[0][0], own[1][0])
        clean = [data.load_transitions(s.dataset, observation="clean")[0].observations for s in seeds]
        for (obs, _), rows in zip(own, clean, strict=True):  # drawn from its own seed's dataset
            assert all(any(np.array_equal(o, r) for r in rows) for o in np.asarray(obs))
        assert all(a is not None for a in g["own_aux"])
    calls.clear()
    for s in seeds:
        for name in ("stage1.npz", "stage2"):
            p = os.path.join(s.workdir, "baselines", "amp_curriculum", name)
            shutil.rmtree(p) if os.path.isdir(p) else os.remove(p)
        os.remove(os.path.join(s.workdir, "policies", "amp_curriculum.npz"))
    seeds[1].config.baselines.amp_max_transitions -= 1  # the seeds' pair counts now differ
    online.stage_baselines(seeds, env, lambda _: None)
    assert [g["dirs"] for g in calls] == [[f"seed_{i}/baselines/amp_curriculum/{h}"]
                                          for i in (0, 1) for h in ("stage1", "stage2")]
    assert [g["seeds"] for g in calls] == [[0], [0], [1], [1]] and all(g["pairs"] for g in calls)


def test_finetune_of_two_seeds_is_one_program(tmp_path, monkeypatch):
    """Both seeds' fine-tunes and ablations in one call, each from its seed's offline policy
    under its seed; the program compiled ahead takes one normaliser per run. A seed whose
    runs are done sits out, and then the runs left share one normaliser again."""
    from dockjax.agents import ppo

    calls, compiles = [], []

    def fake_train(config, env, runs, **_):
        calls.append([(os.path.relpath(r.workdir, tmp_path), r.name, r.seed, r.init_policy,
                       r.warmup_rounds) for r in runs])
        for r in runs:
            with open(r.export, "wb") as f:
                f.write(b"policy")
        return [None] * len(runs), None

    monkeypatch.setattr(ppo, "train", fake_train)
    monkeypatch.setattr(ppo, "compile_chunk", lambda *args, **kw: compiles.append((args[3], kw)))
    c = tiny()
    c.finetune.ppo.rounds = c.baselines.ppo.rounds = 10
    c.finetune.warmup_ablation_rounds = 3
    seeds = _two_seeds(tmp_path, c)
    for s in seeds:
        s.policies["td3bc"] = os.path.join(s.workdir, "policies", "td3bc.npz")
        open(s.policies["td3bc"], "wb").write(b"offline")
    env = DockingEnv(c.env)
    online.finetune_compile_job(seeds, env)()
    sizes = tuple(c.offline.td3bc.hidden_sizes)  # the offline actor's layers, not a fresh one's
    assert compiles == [([0, 3, 0, 3], {"per_run": True, "actor_hidden_sizes": sizes})]
    paths = online.stage_finetune(seeds, env, lambda _: None)
    src = [s.policies["td3bc"] for s in seeds]
    assert calls == [[("seed_0/ppo", "td3bc_ppo seed 0", 0, src[0], 0),
                      ("seed_0/ppo_warmup3", "td3bc_ppo_warmup seed 0", 0, src[0], 3),
                      ("seed_1/ppo", "td3bc_ppo seed 1", 1, src[1], 0),
                      ("seed_1/ppo_warmup3", "td3bc_ppo_warmup seed 1", 1, src[1], 3)]]
    meta = json.loads(open(paths[1]["td3bc_ppo"][:-4] + ".json").read())
    assert meta["seed"] == 1 and meta["init_from"] == os.path.abspath(src[1])
    assert len(meta["trained_with"]) == 4
    os.remove(paths[1]["td3bc_ppo"])
    calls.clear()
    online.finetune_compile_job(seeds, env)()
    assert compiles[1] == ([0], {"per_run": False, "actor_hidden_sizes": sizes})
    online.stage_finetune(seeds, env, lambda _: None)
    assert calls == [[("seed_1/ppo", "td3bc_ppo seed 1", 1, src[1], 0)]]


def test_finetune_compile_job_compiles_the_program_the_stage_calls(tmp_path, monkeypatch):
    """The job compiles the chunk program of the runs left, one warm-up per run, and none
    when all runs are done."""
    from dockjax.agents import ppo

    calls = []
    monkeypatch.setattr(ppo, "compile_chunk", lambda *args, **kw: calls.append(args + (kw,)))
    c = tiny()
    c.finetune.ppo.rounds = c.baselines.ppo.rounds = 10
    c.finetune.warmup_ablation_rounds = 3
    env = DockingEnv(c.env)
    seeds = [seed_at(c, tmp_path)]
    online.finetune_compile_job(seeds, env)()
    cfg, ft_env, chunk, warmups, kw = calls[0]
    # One seed: one normaliser for every run; the actor's shapes are the offline learner's.
    assert kw == {"per_run": False, "actor_hidden_sizes": tuple(c.offline.td3bc.hidden_sizes)}
    assert chunk == c.finetune.chunk_rounds and ft_env == env.variant(noise=bool(c.finetune.noise))
    assert warmups == [0, 3] and cfg.critic_warmup_rounds == c.finetune.ppo.critic_warmup_rounds
    # With the main run done, the ablation alone is left.
    os.makedirs(tmp_path / "policies")
    (tmp_path / "policies" / "td3bc_ppo.npz").write_bytes(b"policy")
    online.finetune_compile_job(seeds, env)()
    assert calls[1][3] == [3]
    (tmp_path / "policies" / "td3bc_ppo_warmup.npz").write_bytes(b"policy")
    assert online.finetune_compile_job(seeds, env) is None
