"""The main job's stages end to end on tiny settings: a run, a rerun that skips every stage, runs
killed in each stage and resumed, two seeds side by side."""

import concurrent.futures
import json
import os
import shutil

import jax
import numpy as np
import pytest

from dockjax import data, policy, report
from dockjax.agents import offline_train
from dockjax.pipeline import assess, offline, online, plan, runner
from dockjax.sim import DockingEnv
from tests.data.synthetic import until
from tests.pipeline.tiny import seed_at, tiny


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One uninterrupted tiny pipeline, shared: the reference for the resume tests."""
    tmp_path = tmp_path_factory.mktemp("finished")
    logs = []
    out = runner.run(tiny(), str(tmp_path), log=logs.append)
    return tmp_path, out, logs


@pytest.fixture(scope="module")
def seed_one(tmp_path_factory):
    """The same tiny pipeline at config.seed = 1, uninterrupted: what a run's seed 1 must end as."""
    tmp_path = tmp_path_factory.mktemp("seed_one")
    one = tiny()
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
    c = tiny()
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
                                                                       tmp_path, monkeypatch):
    """A two-seed run's offline learners train both seeds in one program, each on its own
    dataset, and export what each seed's run alone exports, up to the order of float
    summation (tables of different lengths side by side: tests/agents/test_offline_train.py).
    Their progress evaluations take both seeds in one call, each seed's actor with its own
    normaliser on its own starts, and each seed's record keeps its own result (the program
    that flies them: tests/test_evaluate.py, actors on their own episodes)."""
    c = tiny()
    c.seeds, c.stages = 2, "expert,offline"
    c.offline.eval_every, c.offline.eval_episodes = 2, 2
    made, calls = [], []

    def progress_evaluations(env, episodes, seeds, noise):
        made.append((episodes, list(seeds)))

        def eval_runs(indices, actor_params, normalizers):
            calls.append((list(indices), actor_params, normalizers))
            return [0.25 + 0.5 * i for i in indices]  # a result each seed's record must keep
        return eval_runs, lambda *args, **kw: None

    monkeypatch.setattr(offline, "_progress_evaluations", progress_evaluations)
    logs = []
    runner.run(c, str(tmp_path), log=logs.append)
    assert any(m.startswith("[td3bc] 2 runs' tables and states ready") for m in logs), logs
    assert any(m.startswith("[seed 1] [td3bc] [") and "60/60" in m for m in logs)
    assert made == [(2, [c.seed + 17, c.seed + 1 + 17])]  # each seed's own starts
    assert [idx for idx, _, _ in calls] == [[0, 1]]  # at the last chunk, both seeds at once
    _, last_params, last_normalizers = calls[-1]
    for i, ref in enumerate((finished[0], seed_one)):
        got, nz, meta = policy.load_policy(str(tmp_path / f"seed_{i}" / "policies" / "td3bc.npz"))
        want, _, alone = policy.load_policy(str(ref / "policies" / "td3bc.npz"))
        assert meta["runs_side_by_side"] == 2 and alone["runs_side_by_side"] == 1
        assert meta["seed"] == alone["seed"] == i
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)
        for x, y in zip(jax.tree.leaves((last_params[i], last_normalizers[i])),
                        jax.tree.leaves((got, nz)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        with open(tmp_path / f"seed_{i}" / "offline" / "td3bc" / "metrics.jsonl") as f:
            last = json.loads(f.readlines()[-1])
        assert last["eval/success"] == 0.25 + 0.5 * i


def test_a_run_killed_while_its_dataset_is_written_continues_it(finished, tmp_path, monkeypatch):
    """The offline stage trains while the expert stage's files are still being written; a run
    killed then (the second chunk's writes held back) leaves the dataset of its first chunk,
    and the next run continues it and ends with the uninterrupted run's dataset and policy."""
    reference, _, _ = finished
    c = tiny()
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
    want = policy.env_config_hash(DockingEnv(tiny().env).config)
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
    runner.run(tiny(), str(tmp_path), log=logs2.append)
    assert any("dataset found" in m for m in logs2)
    assert any("policy found" in m for m in logs2)
    assert sum("skipped" in m for m in logs2) >= 4
    assert os.path.getmtime(tmp_path / "policies/td3bc.npz") == mtime
    assert json.loads((tmp_path / "eval.json").read_text()) == results


def test_evaluation_compile_job_compiles_only_what_is_left(finished, tmp_path):
    """Nothing once the evaluation, the figures and the suite are all written (a resumed run
    compiles no program it will not fly); a job again once the suite's table is gone."""
    workdir, out, _ = finished
    env = DockingEnv(tiny().env)
    seed = seed_at(tiny(), workdir, out["dataset"], out["policies"])
    assert assess.evaluation_compile_job([seed], env, ["evaluate", "report"]) is None
    copy = tmp_path / "run"
    shutil.copytree(workdir, copy, ignore=shutil.ignore_patterns("robustness.md"))
    seed = seed_at(tiny(), copy, out["dataset"], out["policies"])
    assert assess.evaluation_compile_job([seed], env, ["evaluate", "report"]) is not None
    assert assess.evaluation_compile_job([seed], env, ["evaluate"]) is None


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


@pytest.mark.parametrize("warm_up_fails", [False, True])
def test_offline_stage_of_two_learners_compiles_the_second_ones_set_up_ahead(
        finished, tmp_path, monkeypatch, warm_up_fails):
    _, out, _ = finished
    c = tiny()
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
    [paths] = offline.stage_offline([seed_at(c, tmp_path, out["dataset"])], DockingEnv(c.env),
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


def test_expert_stage_killed_between_chunks_resumes_to_the_same_dataset(tmp_path):
    """The expert stage killed after its first chunk is written continues from there when
    started again and ends with the dataset of an uninterrupted run."""
    c = tiny()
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
        seed = seed_at(c, tmp_path / "whole", dataset=whole)
        seed.table = table
        got = online.amp_pairs_from_table(seed)
        want = online._amp_hook(seed_at(c, tmp_path / "whole", dataset=whole), env)["hook_data"]
        assert got.obs.shape == (min(cap, int(kept[0].observations.shape[0])), env.observation_size)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    seed = seed_at(c, tmp_path / "cut", dataset=cut)
    seed.table = cut_table
    assert online.amp_pairs_from_table(seed) is None
    ta, na, ia = data.load_transitions(whole)
    tb, nb, ib = data.load_transitions(cut)
    for x, y in zip(jax.tree.leaves((ta, na)), jax.tree.leaves((tb, nb)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(ia["seeds"], ib["seeds"])

    # A dataset made under other settings is not silently reused.
    other = tiny()
    other.expert.episodes = 4
    with pytest.raises(ValueError, match="episodes"):
        offline.stage_expert(other, env, str(tmp_path / "whole"), log=lambda m: None)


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
