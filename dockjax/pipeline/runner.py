"""`run`: the configured stages in order, stage by stage over the training seeds, each
seed's time recorded as its part ends, so that a killed run resumes where it stopped
(`resume_point`); and the compiles queued for the next stage as each stage starts."""

from __future__ import annotations

import concurrent.futures
import functools
import json
import os
import time

import ml_collections

from dockjax import memory_maps
from dockjax.pipeline.ahead import queue_ahead, wait_for_compile
from dockjax.pipeline.assess import evaluation_compile_job, stage_evaluate, stage_report, stage_report_seeds
from dockjax.pipeline.checks import parse_stages, validate
from dockjax.pipeline.layout import Seed, open_seeds, write_json
from dockjax.pipeline.offline import finish_dataset, offline_table, stage_expert, stage_offline
from dockjax.pipeline.online import (
    amp_pairs_from_table,
    baselines_compile_job,
    finetune_compile_job,
    stage_baselines,
    stage_finetune,
)
from dockjax.pipeline.plan import BATCHED_STAGES
from dockjax.sim import DockingEnv


@functools.lru_cache(maxsize=2)
def _docking_env(env_json: str):
    # Jitted programs take the env as a static argument, hashed by identity: a run started
    # again in the same process (a notebook, a test killing and resuming one) gets the same
    # env object back for the same env config, so it reuses what the first run compiled.
    return DockingEnv(ml_collections.ConfigDict(json.loads(env_json)))


def _record_stage(workdir: str, timings: dict | None, stage: str, seconds: float,
                  **extra) -> None:
    # After each stage, not only at the end: a run killed later still says what each
    # finished stage cost. timings.jsonl keeps every invocation's, as a resumed run
    # rewrites timings.json with its own (near zero for the stages it skips).
    if timings is not None:
        timings[stage] = timings.get(stage, 0.0) + seconds
        write_json(os.path.join(workdir, "timings.json"), timings)
    with open(os.path.join(workdir, "timings.jsonl"), "a") as f:
        f.write(json.dumps({"stage": stage, **extra, "seconds": round(seconds, 2),
                            "finished_at": round(time.time(), 1), "pid": os.getpid()}) + "\n")


def resume_point(workdir: str, stages: list[str], n_seeds: int) -> tuple[int, tuple[str, int] | None]:
    """(seed-stages an earlier run of WORKDIR finished, the first (stage, seed) left, None when
    none is), from WORKDIR/timings.jsonl, in the order the stages run: stage by stage over
    the seeds."""
    done = set()
    path = os.path.join(workdir, "timings.jsonl")
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                rec = json.loads(line) if line.strip() else {}
                if "seed" in rec:
                    done.add((rec["stage"], rec["seed"]))
    order = [(st, i) for st in stages for i in range(n_seeds)]
    left = [x for x in order if x not in done]
    return len(order) - len(left), (left[0] if left else None)


def _offline_stage(seeds: list[Seed], env, stages: list[str], log, compiling: dict,
                   many: bool) -> list[dict]:
    """Every seed's offline learners (each learner's seeds side by side; per seed, its policy
    files), then each seed's dataset files finished; AMP's share of each seed's episodes
    stays on the device for the baselines stage. The fine-tune's and the baselines' programs
    compile behind the learners'."""
    made = stage_offline(seeds, env, log, compiling,
                         later=_compile_during_offline(seeds, env, stages), many=many)
    for s in seeds:
        s.amp_pairs = amp_pairs_from_table(s) if "baselines" in stages else None
        finish_dataset(s.writer, s.log(log, many))
        s.writer = s.table = None
    return made


def _run_seed_stage(stage: str, seed: Seed, env, log, stages: list[str]) -> None:
    """One seed's share of a stage the seeds take one by one."""
    c, w = seed.config, seed.workdir
    if stage == "expert":
        # The episodes the offline stage trains on stay on the device as they are generated,
        # and the dataset's files are written while it trains.
        seed.table = offline_table(c, w) if "offline" in stages else None
        seed.dataset, seed.writer = stage_expert(c, env, w, log, table=seed.table)
    elif stage == "evaluate":
        present = {a: p for a, p in seed.policies.items() if os.path.exists(p)}
        seed.results = stage_evaluate(c, env, w, present, log)
    elif stage == "report":
        if seed.results is None:
            with open(os.path.join(w, "eval.json")) as f:
                seed.results = json.load(f)
        extras = seed.index == 0 or bool(c.report.get("every_seed", False))
        seed.table4 = stage_report(c, env, w, seed.results, seed.policies, log, extras=extras)


def _make_room_for_programs(compiling: dict, log) -> None:
    """On a CPU, the programs of the stages before go (they compile again if needed) once the
    process holds half the memory mappings Linux allows it, before the next stage's programs
    could take it to the limit (progress.compiled drops its own kept programs at its next
    compile). Not while a program compiles ahead in the background."""
    if memory_maps.crowded() and all(f.done() for f in compiling.values()):
        log(f"[pipeline] releasing compiled programs: {memory_maps.count()} memory mappings "
            f"of the {memory_maps.limit()} a process may hold")
        memory_maps.release_programs()


def _run_stage(stage: str, seeds: list[Seed], env, stages: list[str], log, compiling: dict,
               timings: list[dict], top: str) -> float:
    """A stage over every seed: the offline learners, the fine-tune and the baselines with
    every seed's runs side by side, the others seed by seed; returns its seconds. Each
    seed's time goes to its own timings, and with several seeds a line a seed to WORKDIR
    `top`'s timings.jsonl, as each seed's part ends (what `resume_point` reads)."""
    many, t_stage = len(seeds) > 1, time.perf_counter()
    _make_room_for_programs(compiling, log)

    def record(s: Seed, t: dict, seconds: float) -> None:
        _record_stage(s.workdir, t, stage, seconds)
        if many:
            _record_stage(top, None, stage, seconds, seed=s.index)

    _compile_next_stage(stage, seeds, env, stages, compiling, log)
    if stage == "baselines" and "baselines" in compiling:
        wait_for_compile(compiling["baselines"], log, "baselines",
                         during="offline" if "offline" in stages else "fine-tune")
    if stage in ("evaluate", "report") and "evaluate" in compiling:
        wait_for_compile(compiling.pop("evaluate"), log, "evaluate",
                         "evaluation programs (the report's too)",
                         during="fine-tune" if "finetune" in stages else "baselines")
    if stage in BATCHED_STAGES:
        if stage == "offline":
            made = _offline_stage(seeds, env, stages, log, compiling, many)
        elif stage == "finetune":
            made = stage_finetune(seeds, env, log, compiling.get("finetune"))
        else:
            made = stage_baselines(seeds, env, log)
        seconds = time.perf_counter() - t_stage
        for s, paths, t in zip(seeds, made, timings, strict=True):
            s.policies.update(paths)
            s.log(log, many)(f"[pipeline] {stage}: {seconds:.1f} s" + (" (every seed)" if many else ""))
            record(s, t, seconds)
        return seconds
    for s, t in zip(seeds, timings, strict=True):
        # The first seed's time holds the waits for programs compiled ahead.
        t0, slog = t_stage if s is seeds[0] else time.perf_counter(), s.log(log, many)
        _run_seed_stage(stage, s, env, slog, stages)
        seconds = time.perf_counter() - t0
        slog(f"[pipeline] {stage}: {seconds:.1f} s")
        record(s, t, seconds)
    return time.perf_counter() - t_stage


def _compile_during_offline(seeds: list[Seed], env, stages: list[str]) -> list:
    """The fine-tune's and the baselines' programs, queued to compile while the offline
    learners train, after their own programs: the offline stage's device work is the longest
    of the pipeline, and both programs' shapes are known from the datasets' statistics."""
    later = []
    if "finetune" in stages and (job := finetune_compile_job(seeds, env)) is not None:
        later.append(("finetune", job))
    if "baselines" in stages and (job := baselines_compile_job(seeds, env)) is not None:
        later.append(("baselines", job))
    return later


def _compile_next_stage(stage: str, seeds: list[Seed], env, stages: list[str],
                        compiling: dict, log) -> None:
    """As the fine-tune starts (or the baselines, in a run without it), the evaluate stage's
    and the report's programs are queued to compile beside its training, and the baselines'
    program where the offline stage did not queue it."""
    jobs = []
    if stage == "finetune" and "baselines" in stages and "baselines" not in compiling:
        jobs.append(("baselines", "the baselines' chunk program", baselines_compile_job(seeds, env)))
    if stage in ("finetune", "baselines") and "evaluate" not in compiling and (
            "evaluate" in stages or "report" in stages):
        jobs.append(("evaluate", "the evaluate stage's and the report's evaluation programs",
                     evaluation_compile_job(seeds, env, stages)))
    for name, what, job in jobs:
        if job is not None:
            log(f"[pipeline] compiling {what} in the background while the {stage} stage trains")
            queue_ahead(compiling, name, job)


def run(config: ml_collections.ConfigDict, workdir: str, log=print) -> dict:
    """Run the configured stages in order, stage by stage over the training seeds; returns
    what each produced (with several seeds, each seed's under "seeds")."""
    validate(config)
    stages = parse_stages(config.stages)
    os.makedirs(workdir, exist_ok=True)
    write_json(os.path.join(workdir, "config.json"), config.to_dict())
    env = _docking_env(json.dumps(config.env.to_dict(), sort_keys=True))
    seeds = open_seeds(config, workdir)
    many = len(seeds) > 1
    if many:
        _log_resume_point(workdir, stages, len(seeds), log)
    timings = [{} for _ in seeds]
    compiling: dict[str, concurrent.futures.Future] = {}  # programs compiled ahead, by stage
    total: dict[str, float] = {}
    try:
        for stage in stages:
            seconds = _run_stage(stage, seeds, env, stages, log, compiling, timings, workdir)
            if many:
                log(f"[pipeline] {stage}: {seconds:.1f} s over {len(seeds)} seeds")
                total[stage] = seconds
                write_json(os.path.join(workdir, "timings.json"), total)
    except BaseException:
        # The dataset files still being written stop as a kill would stop them: the expert
        # stage of the next run continues them.
        for s in seeds:
            if s.writer is not None:
                s.writer.abandon()
        raise
    outs = [dict(dataset=s.dataset, policies=s.policies, results=s.results, timings=t,
                 **({"table4": s.table4} if s.table4 else {}))
            for s, t in zip(seeds, timings, strict=True)]
    if not many:
        return outs[0]
    out = {"seeds": outs, "timings": total, "results": None}
    if "report" in stages:
        out["table4"], out["results"] = stage_report_seeds(seeds, workdir, log)
    return out


def _log_resume_point(workdir: str, stages: list[str], n_seeds: int, log) -> None:
    done, left = resume_point(workdir, stages, n_seeds)
    if done and left is None:
        log(f"[pipeline] {n_seeds} seeds: every stage finished before; each finds its output")
    elif done:
        where = ("every seed's runs side by side" if left[0] in BATCHED_STAGES
                 else f"seed {left[1]}")
        log(f"[pipeline] {n_seeds} seeds: resuming at stage {left[0]}, {where} "
            f"({done} of {len(stages) * n_seeds} seed-stages finished before)")
    else:
        log(f"[pipeline] {n_seeds} seeds (config.seed + 0..{n_seeds - 1}), each in "
            f"{os.path.join(workdir, 'seed_I')}")
