"""The main job's stages end to end on tiny settings, then a rerun that skips them all."""

import concurrent.futures
import json
import os
import shutil
import subprocess
import sys
import threading

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from configs import quick  # noqa: E402
from dockjax import data, policy, report  # noqa: E402
from dockjax.agents import offline_train  # noqa: E402
from dockjax.pipeline import assess, checks, layout, offline, online, plan, runner  # noqa: E402
from dockjax.pipeline.ahead import beside, queue_ahead  # noqa: E402
from dockjax.sim import DockingEnv  # noqa: E402
from tests.data.synthetic import until  # noqa: E402


def _tiny():
    c = quick.get_config()
    c.env.max_steps = 300  # episodes time out early: this tests the plumbing, not docking
    c.expert.episodes = 3
    c.expert.chunk = 2  # two chunks, the last one padded
    c.offline.updates = 60
    c.offline.chunk_updates = 30
    c.offline.td3bc.batch_size = 64
    p = c.finetune.ppo
    # Two rounds, one per chunk: a kill between them resumes from a checkpoint.
    p.num_envs, p.rollout_steps, p.steps_per_round, p.rounds, p.update_epochs = 4, 10, 40, 2, 1
    c.finetune.chunk_rounds = 1
    p.actor_hidden_sizes = tuple(c.offline.td3bc.hidden_sizes)
    c.finetune.warmup_ablation_rounds = 0  # test_finetune_warmup_ablation covers it
    # PPO from scratch with the fine-tune's exact config and env: the same jitted program, so
    # the stage is covered without another compile (test_baselines_side_by_side_wiring covers the
    # rest).
    c.baselines.ppo = p.copy_and_resolve_references()
    c.baselines.runs = ("ppo_scratch",)
    # 2 x 5 evaluation episodes, and the robustness suite's 10 conditions x 1: one batch, so the
    # suite reuses the evaluate stage's compiled programs.
    c.eval.episodes = 5
    c.report.robust_episodes = 1
    c.report.robust_baselines = True  # the suite's policies as the evaluate stage's: one program
    c.report.heatmap_episodes = 2
    c.report.box_scales, c.report.noise_scales = (0.5, 1.0), (0.0, 1.0)
    return c


def _seed(config, workdir, dataset="", policies=None, index=0):
    return layout.Seed(index, config, str(workdir), dataset=str(dataset), policies=policies or {})


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One uninterrupted tiny pipeline, shared: the reference for the resume tests."""
    tmp_path = tmp_path_factory.mktemp("finished")
    logs = []
    out = runner.run(_tiny(), str(tmp_path), log=logs.append)
    return tmp_path, out, logs


@pytest.fixture(scope="module")
def seed_one(tmp_path_factory):
    """The same tiny pipeline at config.seed = 1, uninterrupted: what a run's seed 1 must end as."""
    tmp_path = tmp_path_factory.mktemp("seed_one")
    one = _tiny()
    one.seed = 1
    runner.run(one, str(tmp_path), log=lambda m: None)
    return tmp_path


def _without_seconds(results):
    return {name: {k: v for k, v in r.items() if k != "seconds"} for name, r in results.items()}


def _killer(targets, logs):
    """A log that raises KeyboardInterrupt at each target's line in turn: (prefix, needle,
    n) kills at the n-th line starting with prefix and holding needle."""
    seen = [0]

    def log(msg):
        logs.append(msg)
        if targets and msg.startswith(targets[0][0]) and targets[0][1] in msg:
            seen[0] += 1
            if seen[0] == targets[0][2]:
                targets.pop(0)
                seen[0] = 0
                raise KeyboardInterrupt

    return log


def test_two_seeds_killed_in_each_stage_finish_with_the_same_tables(finished, seed_one, tmp_path):
    """A two-seed run whose seed 0 is the one-seed run (copied in: seed 0 is that run, and
    each of its stages finds its output) and whose seed 1 is killed mid-way through the
    offline learner, the fine-tune, the baseline and the evaluation in turn (each time after a
    checkpoint, so each restart resumes inside the stage) ends with seed 1's tables those of
    an uninterrupted one-seed run at config.seed = 1, and Table 4 across the two seeds."""
    reference, _, _ = finished
    run_dir, ref1 = tmp_path / "run", seed_one
    shutil.copytree(reference, run_dir / "seed_0")
    targets = [("[seed 1] [td3bc] ", "60/60", 1), ("[ppo td3bc_ppo seed 1] ", "round 2/2", 1),
               ("[ppo ppo_scratch seed 1] ", "round 2/2", 1), ("[seed 1] [evaluate] ", "noise off", 2)]
    logs = []
    c = _tiny()
    c.seeds = 2
    kills = 0
    while True:
        try:
            runner.run(c, str(run_dir), log=_killer(targets, logs))
            break
        except KeyboardInterrupt:
            kills += 1
            assert kills <= 4
    assert kills == 4 and not targets
    for line in ("[seed 1] [td3bc] resuming from update 30", "[ppo td3bc_ppo seed 1] resuming from round 1",
                 "[ppo ppo_scratch seed 1] resuming from round 1", "[seed 1] [evaluate] expert: found",
                 "[pipeline] 2 seeds: resuming at stage offline, every seed's runs side by side "
                 "(2 of 12",
                 "[pipeline] 2 seeds: resuming at stage finetune, every seed's runs side by side",
                 "[pipeline] 2 seeds: resuming at stage baselines, every seed's runs side by side",
                 "[pipeline] 2 seeds: resuming at stage evaluate, seed 1 (9 of 12"):
        assert any(m.startswith(line) for m in logs), line
    assert not any("resuming from" in m and "seed 0" in m for m in logs)  # seed 0: all found
    got, want = run_dir / "seed_1", ref1
    assert (got / "table4.md").read_text() == (want / "table4.md").read_text()
    assert _without_seconds(json.loads((got / "eval.json").read_text())) == \
        _without_seconds(json.loads((want / "eval.json").read_text()))
    assert json.loads((got / "policies" / "td3bc_ppo.json").read_text())["seed"] == 1
    assert (run_dir / "seed_0" / "table4.md").read_text() == (reference / "table4.md").read_text()
    per_seed = [assess._table4_rows(json.loads((d / "eval.json").read_text())) for d in (reference, ref1)]
    report.write_table4_seeds(report.across_seeds(per_seed), tmp_path / "t4.md", tmp_path / "t4.csv")
    assert (run_dir / "table4.md").read_text() == (tmp_path / "t4.md").read_text()
    assert (run_dir / "table4.csv").read_text() == (tmp_path / "t4.csv").read_text()
    assert (run_dir / "table4_seeds.png").exists()
    assert (got / "policies" / "ppo_scratch.npz").exists()
    # Seed 1 makes Table 4 alone; the figures, the suite and the sim-to-sim check are seed 0's.
    for f in ("figures/fig9_alignment.png", "deploy/sim2sim.json", "robustness.md"):
        assert not (got / f).exists() and (want / f).exists(), f
    assert any(m.startswith("[seed 1] [report] figures, robustness suite and sim-to-sim check: "
                            "seed 0's") for m in logs)



def test_two_seeds_offline_learners_side_by_side_end_as_each_seed_alone(finished, seed_one,
                                                                       tmp_path):
    """A two-seed run's offline learners train both seeds in one program, each on its own
    dataset, and export what each seed's run alone exports, up to the order of float
    summation (tables of different lengths side by side: tests/agents/test_offline_train.py)."""
    c = _tiny()
    c.seeds, c.stages = 2, "expert,offline"
    # Progress evaluations (they read the actors, so the learners train as without them):
    # both seeds' in one call, each on its own starts.
    c.offline.eval_every, c.offline.eval_episodes = 2, 2
    logs = []
    runner.run(c, str(tmp_path), log=logs.append)
    assert any(m.startswith("[td3bc] 2 runs' tables and states ready") for m in logs), logs
    assert any(m.startswith("[seed 1] [td3bc] [") and "60/60" in m for m in logs)
    noise = 1.0 if c.eval.noise_during_training else 0.0
    env = DockingEnv(c.env)
    for i, ref in enumerate((finished[0], seed_one)):
        got, nz, meta = policy.load_policy(str(tmp_path / f"seed_{i}" / "policies" / "td3bc.npz"))
        want, _, alone = policy.load_policy(str(ref / "policies" / "td3bc.npz"))
        assert meta["runs_side_by_side"] == 2 and alone["runs_side_by_side"] == 1
        assert meta["seed"] == alone["seed"] == i
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)
        with open(tmp_path / f"seed_{i}" / "offline" / "td3bc" / "metrics.jsonl") as f:
            last = json.loads(f.readlines()[-1])
        eval_alone, _ = offline._progress_evaluations(env, 2, [c.seed + i + 17], noise)
        assert last["eval/success"] == eval_alone([0], [got], [nz])[0]

def test_a_run_killed_while_its_dataset_is_written_continues_it(finished, tmp_path, monkeypatch):
    """The offline stage trains while the expert stage's files are still being written; a run
    killed then (the second chunk's writes held back) leaves the dataset of its first chunk,
    and the next run continues it and ends with the uninterrupted run's dataset and policy."""
    reference, _, _ = finished
    c = _tiny()
    c.stages = "expert,offline"
    real, killed_run = data.DatasetWriter._write_group, [True]

    def held(self, eid, *args):
        if eid >= c.expert.chunk and killed_run[0]:
            # Held until the kill abandons the writer: this write ends, those after it drop.
            until(lambda: self.abandoned, "abandoned")
        real(self, eid, *args)

    def kill_in_the_learner(msg):
        logs.append(msg)
        if msg.startswith("[td3bc] "):
            # Once the first chunk's writes and state are on disk, as they soon are.
            until(lambda: (run_dir / "dataset" / data.PARTIAL_FILE).exists(), "saved")
            raise KeyboardInterrupt

    monkeypatch.setattr(data.DatasetWriter, "_write_group", held)
    logs, run_dir = [], tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        runner.run(c, str(run_dir), log=kill_in_the_learner)
    killed_run[0] = False
    assert any("files go on being written while the learners train" in m for m in logs), logs
    dataset = run_dir / "dataset"
    assert (dataset / data.PARTIAL_FILE).exists()
    assert not (dataset / data.DATA_DIR / data.METADATA_FILE).exists()
    logs = []
    runner.run(c, str(run_dir), log=logs.append)
    assert any(f"resumed after {c.expert.chunk}/{c.expert.episodes}" in m for m in logs), logs
    assert any(m.startswith("[offline] dataset loaded") for m in logs), logs
    got, want = data.load_transitions(dataset), data.load_transitions(reference / "dataset")
    for x, y in zip(jax.tree.leaves(got[:2]), jax.tree.leaves(want[:2]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    a, b = (np.load(d / "policies" / "td3bc.npz") for d in (run_dir, reference))
    assert a.files == b.files
    for k in (k for k in a.files if k != "meta"):
        np.testing.assert_array_equal(a[k], b[k])


def test_summing_seconds_adds_each_calls_time(monkeypatch):
    clock = iter([10.0, 12.5, 20.0, 21.0])  # two calls: 2.5 s, then 1 s
    monkeypatch.setattr(offline.time, "perf_counter", lambda: next(clock))
    total = [0.0]
    timed = offline._summing_seconds(lambda x: [x / 2], total)
    assert timed(1) == [0.5] and timed(3) == [1.5]
    assert total == [3.5]


def test_pipeline_runs_and_resumes(finished):
    tmp_path, out, logs = finished
    for f in ("dataset/data/metadata.json", "policies/td3bc.npz", "policies/td3bc.json",
              "policies/td3bc_ppo.npz", "policies/td3bc_ppo.json",
              "eval.json", "table4.md", "table4.csv", "config.json", "figures/fig7_noise.png",
              "figures/fig8_force.png", "figures/fig9_alignment.png", "figures/fig6_finetune.png",
              "figures/robustness_td3bc_ppo.png", "policies/ppo_scratch.npz",
              "policies/ppo_scratch.json", "baselines/ppo_scratch/metrics.jsonl"):
        assert (tmp_path / f).exists(), f
    meta = json.loads((tmp_path / "policies/td3bc.json").read_text())
    assert meta["updates"] == 60 and meta["seed"] == 0 and "evaluation" in meta
    assert meta["dataset_episodes"] == 3 and meta["dataset_transitions"] > 0
    assert meta["eval_seconds"] == 0.0 < meta["train_seconds"]  # no progress evaluations here
    # Each learned policy records the env it was trained in (what evaluate checks).
    want = policy.env_config_hash(DockingEnv(_tiny().env).config)
    for name in ("td3bc", "td3bc_ppo", "ppo_scratch"):
        got = policy.load_policy(str(tmp_path / f"policies/{name}.npz"))[2]["env_config_sha256"]
        assert got == want, name
    table = (tmp_path / "table4.md").read_text()
    assert "TD3BC" in table and "Expert" in table and "65%" in table and "TD3BC+PPO" in table
    assert "| PPO |" in table.replace("**", "")
    assert "ppo_scratch" in json.loads((tmp_path / "eval.json").read_text())
    results = json.loads((tmp_path / "eval.json").read_text())
    assert results["expert"]["noise_on"]["episodes"] == 5
    # The robustness suite: a row per policy, a column per condition, one episode a cell.
    suite = (tmp_path / "robustness.md").read_text()
    for name in ("expert", "td3bc", "td3bc_ppo", "ppo_scratch"):
        assert f"| {name} |" in suite, name
    assert "latency 20 ms" in suite and (tmp_path / "robustness.png").exists()
    assert len((tmp_path / "robustness.csv").read_text().splitlines()) == 1 + 4 * 10
    assert set(out["timings"]) == set(plan.STAGES)
    assert json.loads((tmp_path / "timings.json").read_text()).keys() == out["timings"].keys()
    lines = [json.loads(x) for x in (tmp_path / "timings.jsonl").read_text().splitlines()]
    assert [x["stage"] for x in lines] == list(plan.STAGES)  # one line a stage, in order

    # Started again on the same workdir, every stage finds its output and skips.
    mtime = os.path.getmtime(tmp_path / "policies/td3bc.npz")
    logs2 = []
    runner.run(_tiny(), str(tmp_path), log=logs2.append)
    assert any("dataset found" in m for m in logs2)
    assert any("policy found" in m for m in logs2)
    assert sum("skipped" in m for m in logs2) >= 4
    assert os.path.getmtime(tmp_path / "policies/td3bc.npz") == mtime
    assert json.loads((tmp_path / "eval.json").read_text()) == results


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
    c = _tiny()
    c.baselines.runs = plan.BASELINES
    c.baselines.ppo.rounds = c.finetune.ppo.rounds = 10
    c.baselines.predock_fraction = 0.3
    c.baselines.amp_max_transitions = 20
    os.makedirs(tmp_path / "policies")
    checks.validate(c)
    return c, ds, calls


def test_baselines_side_by_side_wiring(tmp_path, monkeypatch):
    """The three baselines in one program, in two halves (scratch's first 30 % beside the two
    pre-dock stages, then the rest beside the two docking stages, each from its pre-dock
    stage's policy), with AMP's hook on in its own runs only."""
    import numpy as np

    from dockjax import data
    from dockjax.agents import amp
    from dockjax.sim import DockingEnv

    c, ds, calls = _baselines_case(tmp_path, monkeypatch)
    [paths] = online.stage_baselines([_seed(c, tmp_path, ds)], DockingEnv(c.env), lambda _: None)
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
    online.stage_baselines([_seed(c, tmp_path, ds)], DockingEnv(c.env), lambda _: None)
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
    seed, env = _seed(c, tmp_path, ds), DockingEnv(c.env)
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


def test_evaluation_compile_job_compiles_only_what_is_left(finished, tmp_path):
    """Nothing once the evaluation, the figures and the suite are all written (a resumed run
    compiles no program it will not fly); a job again once the suite's table is gone."""
    workdir, out, _ = finished
    env = DockingEnv(_tiny().env)
    seed = _seed(_tiny(), workdir, out["dataset"], out["policies"])
    assert assess.evaluation_compile_job([seed], env, ["evaluate", "report"]) is None
    copy = tmp_path / "run"
    shutil.copytree(workdir, copy, ignore=shutil.ignore_patterns("robustness.md"))
    seed = _seed(_tiny(), copy, out["dataset"], out["policies"])
    assert assess.evaluation_compile_job([seed], env, ["evaluate", "report"]) is not None
    assert assess.evaluation_compile_job([seed], env, ["evaluate"]) is None


def test_baselines_without_amp_leave_the_hook_out(tmp_path, monkeypatch):
    """Scratch alone: one half, no pre-dock stage beside it, no hook."""
    from dockjax.sim import DockingEnv

    c, ds, calls = _baselines_case(tmp_path, monkeypatch)
    c.baselines.runs = ("ppo_scratch",)
    online.stage_baselines([_seed(c, tmp_path, ds)], DockingEnv(c.env), lambda _: None)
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
    c = _tiny()
    c.finetune.ppo.rounds = c.baselines.ppo.rounds = 10
    c.finetune.warmup_ablation_rounds = 3
    checks.validate(c)
    os.makedirs(tmp_path / "policies")
    src = tmp_path / "policies" / "td3bc.npz"
    src.write_bytes(b"offline")
    [paths] = online.stage_finetune([_seed(c, tmp_path, policies={"td3bc": str(src)})],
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


def _two_seeds(tmp_path, c) -> list:
    """config c at two seeds, laid out as pipeline.run does, each with its own dataset."""
    from tests.data.synthetic import SEEDS, make_traj

    c.seeds = 2
    seeds = []
    for i, (ci, wi) in enumerate(layout.seed_configs(c, str(tmp_path))):
        ds = os.path.join(wi, "dataset")
        data.write_minari(ds, make_traj(np.random.default_rng(10 + i)), SEEDS)
        os.makedirs(os.path.join(wi, "policies"))
        seeds.append(_seed(ci, wi, ds, index=i))
    return seeds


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
    c = _tiny()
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


def test_robustness_suite_leaves_the_online_baselines_out_unless_asked():
    c = quick.get_config()
    names = {n: n + ".npz" for n in (*c.offline.algos, "td3bc_ppo", *c.baselines.runs)}
    assert set(assess.suite_policies(c, names)) == {*c.offline.algos, "td3bc_ppo"}
    c.report.robust_baselines = True
    assert assess.suite_policies(c, names) == names


def test_seed_layout_and_resume_point(tmp_path):
    """One seed: the run's own config and folder. N seeds: seed I at config.seed + I in
    WORKDIR/seed_I, its config otherwise the one-seed run's; the resume point is the first
    (stage, seed) WORKDIR/timings.jsonl does not record as finished."""
    c = _tiny()
    assert layout.seed_configs(c, "W") == [(c, "W")]
    c.seeds, c.seed, c.expert.dataset_dir = 3, 7, "/data/ds"
    got = layout.seed_configs(c, "W")
    assert [w for _, w in got] == [os.path.join("W", f"seed_{i}") for i in range(3)]
    assert [(x.seed, x.seeds, x.expert.dataset_dir) for x, _ in got] == [
        (7 + i, 1, os.path.join("/data/ds", f"seed_{i}")) for i in range(3)]
    mine, run = got[0][0].to_dict(), c.to_dict()
    run["seeds"], run["expert"]["dataset_dir"] = 1, mine["expert"]["dataset_dir"]
    assert mine == run
    stages = ["expert", "offline", "finetune"]
    assert runner.resume_point(str(tmp_path), stages, 2) == (0, ("expert", 0))
    with open(tmp_path / "timings.jsonl", "w") as f:
        for stage, seed in (("expert", 0), ("expert", 1), ("offline", 0)):
            f.write(json.dumps({"stage": stage, "seed": seed, "seconds": 1.0}) + "\n")
        f.write(json.dumps({"stage": "offline", "seconds": 1.0}) + "\n")  # a one-seed run's line
    assert runner.resume_point(str(tmp_path), stages, 2) == (3, ("offline", 1))
    assert runner.resume_point(str(tmp_path), stages[:1], 2) == (2, None)


def test_finetune_compile_job_compiles_the_program_the_stage_calls(tmp_path, monkeypatch):
    """The job compiles the chunk program of the runs left, one warm-up per run, and none
    when all runs are done."""
    from dockjax.agents import ppo

    calls = []
    monkeypatch.setattr(ppo, "compile_chunk", lambda *args, **kw: calls.append(args + (kw,)))
    c = _tiny()
    c.finetune.ppo.rounds = c.baselines.ppo.rounds = 10
    c.finetune.warmup_ablation_rounds = 3
    env = DockingEnv(c.env)
    seeds = [_seed(c, tmp_path)]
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


def test_later_stages_programs_are_compiled_during_the_stages_before(finished):
    """The fine-tune's and the baselines' programs compile during the offline stage, and the
    evaluation programs of the evaluate stage and the report (the figures' flight among them)
    from the fine-tune's start, so that no later stage compiles one itself."""
    _, _, logs = finished

    def at(prefix):
        found = [i for i, m in enumerate(logs) if m.startswith(prefix)]
        assert len(found) == 1, (prefix, [m for m in logs if "compil" in m])
        return found[0]

    ahead = at("[finetune] chunk program compiled in")
    assert "during the offline stage" in logs[ahead] or "started in the offline stage" in logs[ahead]
    assert at("[pipeline] offline:") < ahead < logs.index(next(m for m in logs if m.startswith("[ppo] ")))
    ahead = at("[baselines] chunk program compiled in")
    assert "the offline stage" in logs[ahead]
    assert at("[pipeline] finetune:") < ahead < at("[pipeline] baselines:")
    queued = at("[pipeline] compiling the evaluate stage's and the report's evaluation programs")
    assert at("[pipeline] offline:") < queued < at("[finetune] chunk program compiled in")
    ahead = at("[evaluate] evaluation programs (the report's too) compiled in")
    assert "the fine-tune stage" in logs[ahead]
    assert at("[pipeline] baselines:") < ahead < at("[pipeline] evaluate:")
    assert not [m for m in logs if m.startswith("[pipeline] compiling the baselines' chunk program")]
    for stage in ("evaluate", "report"):
        assert not [m for m in logs if m.startswith(f"[{stage}] compiling the evaluation program (")]
    assert not [m for m in logs if m.startswith("[report] compiling the figures' expert flight")]


@pytest.mark.parametrize("field,value,needle", [
    ("stages", "expert,train", "config.stages"),
    ("expert.episodes", 0, "config.expert.episodes"),
    ("offline.algos", ("td3bc", "sac"), "config.offline.algos"),
    ("env.ctrl_dt", -1.0, "config.env.ctrl_dt = -1.0"),
    ("env.solver_ls_iterations", 0, "config.env.solver_ls_iterations = 0: must be an integer >= 1"),
    ("expert.policy.approach_speed", 0.0, "config.expert.policy.approach_speed = 0.0"),
    ("finetune.ppo.num_minibatches", 7, "config.finetune.ppo: steps_per_round"),
    ("baselines.runs", ("ppo_scratch", "sac"), "config.baselines.runs"),
    ("baselines.predock_fraction", 1.5, "config.baselines.predock_fraction"),
    ("offline.td3bc.matmul_precision", "tf32", "config.offline.td3bc.matmul_precision"),
    ("seeds", 0, "config.seeds = 0: must be an integer >= 1"),
    ("offline.td3bc.alpha", -5.0, "config.offline.td3bc.alpha = -5.0: must be a number >= 0"),
    ("offline.td3bc.target_pessimism", 1.5, "config.offline.td3bc.target_pessimism = 1.5"),
    ("offline.iql.expectile", 1.0, "config.offline.iql.expectile = 1.0: must be a number in"),
    ("offline.bc.lr", 0.0, "config.offline.bc.lr = 0.0: must be a number > 0"),
    ("offline.td3bc.critic.reward_scale", -1.0, "config.offline.td3bc.critic.reward_scale = -1.0"),
])
def test_bad_config_names_the_field(field, value, needle):
    c = _tiny()
    c.offline.algos = ("td3bc", "iql", "bc")
    checks.validate(c)  # the learners' own defaults pass
    *head, last = field.split(".")
    node = c
    for h in head:
        node = node[h]
    node[last] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        checks.validate(c)


def test_expert_stage_killed_between_chunks_resumes_to_the_same_dataset(tmp_path):
    """The expert stage killed after its first chunk is written continues from there when
    started again and ends with the dataset of an uninterrupted run."""
    c = _tiny()
    env = DockingEnv(c.env)
    table = offline.offline_table(c, str(tmp_path / "whole"))
    whole, writer = offline.stage_expert(c, env, str(tmp_path / "whole"), log=lambda m: None,
                                         table=table)
    assert writer is not None  # a fresh dataset with its table: the files finish in the background

    def die_after_first_chunk(msg):
        if "episodes/s" in msg:  # the line after a chunk is written
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        offline.stage_expert(c, env, str(tmp_path / "cut"), log=die_after_first_chunk)
    logs, cut_table = [], offline.offline_table(c, str(tmp_path / "cut"))
    cut, cut_writer = offline.stage_expert(c, env, str(tmp_path / "cut"), log=logs.append,
                                           table=cut_table)
    assert any(f"resumed after {c.expert.chunk}/{c.expert.episodes}" in m for m in logs), logs
    assert cut_writer is None  # a continued dataset: its table cannot serve, so it is written
    # What the offline stage trains on: the uninterrupted stage's episodes as they were written
    # are the dataset loaded back; the resumed stage's are not the whole dataset, so it loads.
    todo = offline.learners_to_train(c, str(tmp_path / "whole"))
    logs = []
    kept = offline.training_table(c, todo, whole, table, logs.append)
    assert "nothing to load" in logs[-1], logs
    offline.finish_dataset(writer, logs.append)
    assert "dataset files written" in logs[-1], logs
    loaded = offline.training_table(c, todo, whole, None, logs.append)
    assert "dataset loaded" in logs[-1], logs
    for x, y in zip(jax.tree.leaves(kept[:2]), jax.tree.leaves(loaded[:2]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    offline.training_table(c, todo, cut, cut_table, logs.append)
    assert "dataset loaded" in logs[-1], logs
    # AMP's expert pairs from the kept episodes are the ones read from the dataset, subsampled
    # or whole; the resumed stage's table is not the whole dataset, so its pairs are read.
    c.baselines.runs = ("amp_curriculum",)
    for cap in (20, 10**6):
        c.baselines.amp_max_transitions = cap
        seed = _seed(c, tmp_path / "whole", dataset=whole)
        seed.table = table
        got = online.amp_pairs_from_table(seed)
        want = online._amp_hook(_seed(c, tmp_path / "whole", dataset=whole), env)["hook_data"]
        assert got.obs.shape == (min(cap, int(kept[0].observations.shape[0])), env.observation_size)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    seed = _seed(c, tmp_path / "cut", dataset=cut)
    seed.table = cut_table
    assert online.amp_pairs_from_table(seed) is None
    ta, na, ia = data.load_transitions(whole)
    tb, nb, ib = data.load_transitions(cut)
    for x, y in zip(jax.tree.leaves((ta, na)), jax.tree.leaves((tb, nb)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(ia["seeds"], ib["seeds"])

    # A dataset made under other settings is not silently reused.
    other = _tiny()
    other.expert.episodes = 4
    with pytest.raises(ValueError, match="episodes"):
        offline.stage_expert(other, env, str(tmp_path / "whole"), log=lambda m: None)


def test_train_py_rejects_a_bad_value_before_any_work(tmp_path):
    """`python train.py` with a value out of range exits with the field's path and its range,
    without a traceback and without creating the workdir."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    workdir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, os.path.join(root, "train.py"), f"--workdir={workdir}",
         "--config.env.solver_ls_iterations=0",
         # A field whose default is None still takes a flag (else flag parsing fails first).
         "--config.offline.td3bc.matmul_precision=BF16_BF16_F32",
         "--config.finetune.ppo.matmul_precision=BF16_BF16_F32"],
        capture_output=True, text=True, cwd=root, timeout=300)
    assert proc.returncode != 0
    assert "config.env.solver_ls_iterations = 0: must be an integer >= 1" in proc.stderr + proc.stdout
    assert "Traceback" not in proc.stderr
    assert not workdir.exists()


def test_a_crowded_process_lets_its_programs_go_between_stages(monkeypatch):
    """Past half the memory mappings a process may hold, a stage starts by releasing the
    compiled programs, unless one still compiles ahead in the background."""
    released, logs = [], []
    monkeypatch.setattr(runner.memory_maps, "crowded", lambda fraction=0.5: True)
    monkeypatch.setattr(runner.memory_maps, "release_programs", lambda: released.append(1))
    pending = concurrent.futures.Future()
    runner._make_room_for_programs({"finetune": pending}, logs.append)
    assert not released and not logs
    pending.set_result(None)
    runner._make_room_for_programs({"finetune": pending}, logs.append)
    assert released == [1] and logs[0].startswith("[pipeline] releasing compiled programs")


def test_an_expert_that_rarely_docks_is_said_so():
    c = quick.get_config()
    assert checks.few_dockings(15, 16, c.env) is None
    assert checks.few_dockings(2, 16, c.env) is None  # 12.5 %: enough to learn from
    line = checks.few_dockings(1, 16, c.env)
    assert line.startswith("[expert] warning: only 1 of 16 episodes docked;")
    assert "randomized" not in line
    c.env.randomization.enabled = True
    assert "randomized dynamics" in checks.few_dockings(0, 16, c.env)


def test_a_job_beside_the_queue_starts_at_once_and_the_queue_after_it_waits():
    release, events = threading.Event(), []
    compiling = {}
    queue_ahead(compiling, "slow", lambda: (release.wait(5), events.append("slow")))
    compiling["beside"] = beside(lambda: events.append("beside"))
    compiling["beside"].result(timeout=5)  # done while the queue's first job still runs
    queue_ahead(compiling, "later", lambda: events.append("later"))
    assert events == ["beside"] and not compiling["later"].done()
    release.set()
    compiling["later"].result(timeout=5)
    assert events == ["beside", "slow", "later"]


@pytest.mark.parametrize("warm_up_fails", [False, True])
def test_offline_stage_of_two_learners_compiles_the_second_ones_set_up_ahead(
        finished, tmp_path, monkeypatch, warm_up_fails):
    _, out, _ = finished
    c = _tiny()
    c.offline.algos = ("bc", "td3bc")
    c.offline.bc.hidden_sizes = tuple(c.offline.td3bc.hidden_sizes)
    calls, warm_up = [], offline_train.warm_up

    def counted(algo, *args):
        calls.append(algo)
        if warm_up_fails:
            raise MemoryError("no room")
        return warm_up(algo, *args)

    monkeypatch.setattr(offline_train, "warm_up", counted)
    if not warm_up_fails:  # and the progress evaluations, their program compiled beside BC's
        c.offline.eval_every, c.offline.eval_episodes = 2, 2
    logs, compiling = [], {}
    [paths] = offline.stage_offline([_seed(c, tmp_path, out["dataset"])], DockingEnv(c.env),
                                    logs.append, compiling)
    assert calls == ["td3bc"]  # the first learner's set-up is its own, before anything trains
    assert all(os.path.exists(paths[a]) for a in c.offline.algos)
    assert ("offline evaluation" in compiling) != warm_up_fails
    for algo in c.offline.algos:
        with open(tmp_path / "offline" / algo / "metrics.jsonl") as f:
            last = json.loads(f.readlines()[-1])
        assert ("eval/success" in last) != warm_up_fails and last["wall_seconds"] > 0
    failed = [m for m in logs if "compiling the set-up ahead failed" in m]
    assert bool(failed) == warm_up_fails, logs
    if warm_up_fails:
        assert failed == ["[td3bc] compiling the set-up ahead failed (MemoryError: no room); "
                          "the learner compiles its own"]
