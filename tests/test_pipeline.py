"""The main job's stages end to end on tiny settings, then a rerun that skips them all."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from configs import quick  # noqa: E402
from dockjax import data, pipeline, policy  # noqa: E402
from dockjax.sim import DockingEnv  # noqa: E402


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
    c.eval.episodes = 3
    c.report.heatmap_episodes = 2
    c.report.box_scales, c.report.noise_scales = (0.5, 1.0), (0.0, 1.0)
    return c


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One uninterrupted tiny pipeline, shared: the reference for the resume tests."""
    tmp_path = tmp_path_factory.mktemp("finished")
    logs = []
    out = pipeline.run(_tiny(), str(tmp_path), log=logs.append)
    return tmp_path, out, logs


def _without_seconds(results):
    return {name: {k: v for k, v in r.items() if k != "seconds"} for name, r in results.items()}


def test_pipeline_killed_in_each_stage_finishes_with_the_same_table(finished, tmp_path, monkeypatch):
    """Killed mid-way through the offline learner, the fine-tune, the baseline and the
    evaluation in turn (each time after a checkpoint, so each restart resumes inside the
    stage), the run ends with the uninterrupted run's Table 4 and evaluations."""
    reference, _, _ = finished
    targets = [("offline", "[td3bc] ", "60/60", 1), ("finetune", "[ppo td3bc_ppo] ", "round 2/2", 1),
               ("baselines", "[ppo ppo_scratch] ", "round 2/2", 1),
               ("evaluate", "[evaluate] ", "noise off", 2)]
    current = {"stage": None, "seen": 0}
    for stage in ("expert", "offline", "finetune", "baselines", "evaluate", "report"):
        real = getattr(pipeline, f"stage_{stage}")

        def marked(*args, _real=real, _stage=stage, **kwargs):
            current["stage"], current["seen"] = _stage, 0
            return _real(*args, **kwargs)

        monkeypatch.setattr(pipeline, f"stage_{stage}", marked)

    logs = []

    def killer(msg):
        logs.append(msg)
        if targets and current["stage"] == targets[0][0] and msg.startswith(targets[0][1]) \
                and targets[0][2] in msg:
            current["seen"] += 1
            if current["seen"] == targets[0][3]:
                targets.pop(0)
                raise KeyboardInterrupt

    kills = 0
    while True:
        try:
            pipeline.run(_tiny(), str(tmp_path), log=killer)
            break
        except KeyboardInterrupt:
            kills += 1
            assert kills <= 4
    assert kills == 4 and not targets
    assert any("[td3bc] resuming from update 30" in m for m in logs)
    assert any("[ppo td3bc_ppo] resuming from round 1" in m for m in logs)
    assert any("[ppo ppo_scratch] resuming from round 1" in m for m in logs)
    assert any("[evaluate] expert: found" in m for m in logs)
    assert (tmp_path / "table4.md").read_text() == (reference / "table4.md").read_text()
    got = json.loads((tmp_path / "eval.json").read_text())
    want = json.loads((reference / "eval.json").read_text())
    assert _without_seconds(got) == _without_seconds(want)


def test_summing_seconds_adds_each_calls_time(monkeypatch):
    clock = iter([10.0, 12.5, 20.0, 21.0])  # two calls: 2.5 s, then 1 s
    monkeypatch.setattr(pipeline.time, "perf_counter", lambda: next(clock))
    total = [0.0]
    timed = pipeline._summing_seconds(lambda x: x / 2, total)
    assert timed(1) == 0.5 and timed(3) == 1.5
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
    want = policy.env_config_hash(pipeline.DockingEnv(_tiny().env).config)
    for name in ("td3bc", "td3bc_ppo", "ppo_scratch"):
        got = policy.load_policy(str(tmp_path / f"policies/{name}.npz"))[2]["env_config_sha256"]
        assert got == want, name
    table = (tmp_path / "table4.md").read_text()
    assert "TD3BC" in table and "Expert" in table and "65%" in table and "TD3BC+PPO" in table
    assert "| PPO |" in table.replace("**", "")
    assert "ppo_scratch" in json.loads((tmp_path / "eval.json").read_text())
    results = json.loads((tmp_path / "eval.json").read_text())
    assert results["expert"]["noise_on"]["episodes"] == 3
    assert set(out["timings"]) == set(pipeline.STAGES)
    assert json.loads((tmp_path / "timings.json").read_text()).keys() == out["timings"].keys()
    lines = [json.loads(x) for x in (tmp_path / "timings.jsonl").read_text().splitlines()]
    assert [x["stage"] for x in lines] == list(pipeline.STAGES)  # one line a stage, in order

    # Started again on the same workdir, every stage finds its output and skips.
    mtime = os.path.getmtime(tmp_path / "policies/td3bc.npz")
    logs2 = []
    pipeline.run(_tiny(), str(tmp_path), log=logs2.append)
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
    from tests.test_data import SEEDS, make_traj

    ds = tmp_path / "dataset"
    data.write_minari(ds, make_traj(np.random.default_rng(0)), SEEDS)
    calls = []

    def fake_train(config, env, runs, normalizer=None, reward_hook=None, hook_data=None, **_):
        rounds = [r.rounds for r in runs]
        until = [r.rounds if r.until is None else r.until for r in runs]
        calls.append({"dirs": [os.path.relpath(r.workdir, tmp_path) for r in runs],
                      "tasks": [r.task for r in runs], "rounds": rounds, "until": until,
                      "init": [r.init_policy for r in runs], "hooked": [r.hooked for r in runs],
                      "hook": reward_hook,
                      "pairs": None if hook_data is None else hook_data.obs.shape[0],
                      "noise": env.config.noise, "env_task": env.config.task,
                      "mean": np.asarray(normalizer.obs_mean), "lr": config.actor_lr})
        for i, r in enumerate(runs):
            path = os.path.join(r.workdir, "metrics.jsonl")
            done = len(open(path).readlines()) if os.path.exists(path) else 0
            _fake_metrics_and_export(r.workdir, until[i], config.steps_per_round,
                                     r.export if until[i] == rounds[i] else None, done + 1)
        return [None] * len(runs), normalizer

    monkeypatch.setattr(ppo, "train", fake_train)
    c = _tiny()
    c.baselines.runs = pipeline.BASELINES
    c.baselines.ppo.rounds = c.finetune.ppo.rounds = 10
    c.baselines.predock_fraction = 0.3
    c.baselines.amp_max_transitions = 20
    os.makedirs(tmp_path / "policies")
    pipeline.validate(c)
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
    paths = pipeline.stage_baselines(c, DockingEnv(c.env), str(tmp_path), str(ds), lambda _: None)
    assert sorted(paths) == sorted(pipeline.BASELINES) and all(os.path.exists(p) for p in paths.values())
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
        np.testing.assert_allclose(g["mean"], stats["obs_mean"], rtol=1e-6)
    meta = json.loads(open(paths["ppo_scratch"][:-4] + ".json").read())
    assert meta["trained_with"] == list(pipeline.BASELINES)
    spr = c.baselines.ppo.steps_per_round
    curves = pipeline.baseline_curves(str(tmp_path))
    for label in ("PPO", "PPO CL", "AMP CL"):  # scratch over both halves; the curricula's two stages
        np.testing.assert_array_equal(curves[label][0], spr * np.arange(1, 11))
    np.testing.assert_array_equal(curves["PPO CL"][1], [1, 2, 3, 1, 2, 3, 4, 5, 6, 7])
    # A second call finds every policy and trains nothing.
    calls.clear()
    pipeline.stage_baselines(c, DockingEnv(c.env), str(tmp_path), str(ds), lambda _: None)
    assert calls == []


def test_baselines_without_amp_leave_the_hook_out(tmp_path, monkeypatch):
    """Scratch alone: one half, no pre-dock stage beside it, no hook."""
    from dockjax.sim import DockingEnv

    c, ds, calls = _baselines_case(tmp_path, monkeypatch)
    c.baselines.runs = ("ppo_scratch",)
    pipeline.stage_baselines(c, DockingEnv(c.env), str(tmp_path), str(ds), lambda _: None)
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
    pipeline.validate(c)
    os.makedirs(tmp_path / "policies")
    src = tmp_path / "policies" / "td3bc.npz"
    src.write_bytes(b"offline")
    paths = pipeline.stage_finetune(c, DockingEnv(c.env), str(tmp_path), {"td3bc": str(src)},
                                    lambda _: None)
    assert sorted(paths) == ["td3bc_ppo", "td3bc_ppo_warmup"]
    assert [k[:3] for k in calls] == [(0, 10, str(src)), (3, 10, str(src))]
    assert calls[0][3] != calls[1][3]  # separate run folders, so neither resumes the other
    meta = json.loads((tmp_path / "policies" / "td3bc_ppo_warmup.json").read_text())
    assert meta["config"]["critic_warmup_rounds"] == 3
    assert meta["trained_with"] == ["td3bc_ppo", "td3bc_ppo_warmup"]
    assert pipeline.DISPLAY["td3bc_ppo_warmup"] == "TD3BC+PPO, critic warm-up"
    c.finetune.warmup_ablation_rounds = 10
    with pytest.raises(ValueError, match="warmup_ablation_rounds"):
        pipeline.validate(c)


def test_finetune_compile_job_compiles_the_program_the_stage_calls(tmp_path, monkeypatch):
    """The job compiles the chunk program of the runs left, one warm-up per run, and none
    when all runs are done."""
    from dockjax.agents import ppo

    calls = []
    monkeypatch.setattr(ppo, "compile_chunk", lambda *args: calls.append(args))
    c = _tiny()
    c.finetune.ppo.rounds = c.baselines.ppo.rounds = 10
    c.finetune.warmup_ablation_rounds = 3
    env = DockingEnv(c.env)
    pipeline.finetune_compile_job(c, env, str(tmp_path))()
    cfg, ft_env, chunk, warmups = calls[0]
    assert chunk == c.finetune.chunk_rounds and ft_env == env.variant(noise=bool(c.finetune.noise))
    assert warmups == [0, 3] and cfg.critic_warmup_rounds == c.finetune.ppo.critic_warmup_rounds
    # With the main run done, the ablation alone is left.
    os.makedirs(tmp_path / "policies")
    (tmp_path / "policies" / "td3bc_ppo.npz").write_bytes(b"policy")
    pipeline.finetune_compile_job(c, env, str(tmp_path))()
    assert calls[1][3] == [3]
    (tmp_path / "policies" / "td3bc_ppo_warmup.npz").write_bytes(b"policy")
    assert pipeline.finetune_compile_job(c, env, str(tmp_path)) is None


def test_finetune_program_is_compiled_during_the_offline_stage(finished):
    _, _, logs = finished
    ahead = [i for i, m in enumerate(logs) if m.startswith("[finetune] chunk program compiled in")]
    assert len(ahead) == 1, [m for m in logs if "compil" in m]
    offline_done = logs.index(next(m for m in logs if m.startswith("[pipeline] offline:")))
    first_round = logs.index(next(m for m in logs if m.startswith("[ppo] ")))
    assert offline_done < ahead[0] < first_round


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
])
def test_bad_config_names_the_field(field, value, needle):
    c = _tiny()
    *head, last = field.split(".")
    node = c
    for h in head:
        node = node[h]
    node[last] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        pipeline.validate(c)


def test_expert_stage_killed_between_chunks_resumes_to_the_same_dataset(tmp_path):
    """The expert stage killed after its first chunk is written continues from there when
    started again and ends with the dataset of an uninterrupted run."""
    c = _tiny()
    env = DockingEnv(c.env)
    whole = pipeline.stage_expert(c, env, str(tmp_path / "whole"), log=lambda m: None)

    def die_after_first_chunk(msg):
        if "episodes/s" in msg:  # the line after a chunk is written
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pipeline.stage_expert(c, env, str(tmp_path / "cut"), log=die_after_first_chunk)
    logs = []
    cut = pipeline.stage_expert(c, env, str(tmp_path / "cut"), log=logs.append)
    assert any(f"resumed after {c.expert.chunk}/{c.expert.episodes}" in m for m in logs), logs
    ta, na, ia = data.load_transitions(whole)
    tb, nb, ib = data.load_transitions(cut)
    for x, y in zip(jax.tree.leaves((ta, na)), jax.tree.leaves((tb, nb)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(ia["seeds"], ib["seeds"])

    # A dataset made under other settings is not silently reused.
    other = _tiny()
    other.expert.episodes = 4
    with pytest.raises(ValueError, match="episodes"):
        pipeline.stage_expert(other, env, str(tmp_path / "whole"), log=lambda m: None)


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
