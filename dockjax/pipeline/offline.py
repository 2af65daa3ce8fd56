"""The expert stage (the expert's noisy episodes as a Minari dataset) and the offline stage
(BC, TD3BC and IQL trained on it, each exported as a policy file), with the compiles the
offline stage queues ahead."""

from __future__ import annotations

import functools
import os
import time

import jax

from dockjax import data, evaluate, expert_data
from dockjax.agents import networks, offline_train
from dockjax.pipeline.ahead import after_compile, beside, queue_ahead, run_all
from dockjax.pipeline.checks import check_dataset_rewards, few_dockings
from dockjax.pipeline.layout import commit, dataset_path, write_json
from dockjax.policy import save_policy
from dockjax.sim import ACTION_SIZE, OBS_SIZE, reward
from dockjax.sim import config as env_config
from dockjax.training import side_by_side


def stage_expert(config, env, workdir, log, table: data.DeviceTable | None = None
                 ) -> tuple[str, data.DatasetWriter | None]:
    """(the dataset's folder, its writer while its files are still being written, else None):
    the episodes generated unless found there. `table` (`offline_table`) gathers the episodes
    as they are generated; the offline stage then trains on it while the writer finishes the
    files in the background (its caller closes it)."""
    out = dataset_path(config, workdir)
    chunk = min(config.expert.chunk, config.expert.episodes)
    noise = 1.0 if config.expert.noise else 0.0
    want = expert_data.generation_key(config.expert.episodes, chunk, config.seed,
                                      config.expert.policy, noise)
    try:
        meta = data.read_metadata(out)
    except (data.DatasetError, FileNotFoundError, OSError):
        meta = None
    if meta is not None:
        have = meta.get("dockjax", {}).get("generation")
        if have is not None and have != want:
            diff = sorted(k for k in want if have.get(k) != want[k])
            raise ValueError(
                f"{out} holds a dataset generated with other settings ({', '.join(diff)}: "
                f"{[have.get(k) for k in diff]} there, {[want[k] for k in diff]} in this config); "
                "remove it or set config.expert.dataset_dir to another folder")
        check_dataset_rewards(out, meta, config.env)
        log(f"[expert] dataset found in {out}: skipped")
        return out, None
    log(f"[expert] {config.expert.episodes} episodes -> {out}")
    res = expert_data.generate(
        env, out, config.expert.episodes, chunk,
        seed=config.seed, expert_config=config.expert.policy, noise_scale=noise,
        progress=log, table=table, background_writes=table is not None,
    )
    writer = res.get("writer")
    log(f"[expert] {res['successes']}/{res['episodes']} docked; {res['seconds']:.1f} s"
        + ("; its files go on being written while the learners train" if writer else ""))
    warning = few_dockings(res["successes"], res["episodes"], config.env)
    if warning:
        log(warning)
    return out, writer


def finish_dataset(writer: data.DatasetWriter | None, log) -> None:
    """Wait for the expert stage's background writes (`stage_expert`) and close the files."""
    if writer is None:
        return
    t0 = time.perf_counter()
    writer.close()
    log(f"[expert] dataset files written: waited {time.perf_counter() - t0:.1f} s for them")


def _eval_episodes(env, episodes: int, seed: int, noise: float):
    """(keys, conditions) of a seed's progress evaluations."""
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    # Under randomized dynamics (configs/robust.py) the progress evaluations fly drawn
    # airframes too, as the training does.
    cond = evaluate.draw_airframes(env, keys,
                                   evaluate.repeated(evaluate.env_condition(env, noise), episodes))
    return keys, cond


def _progress_evaluations(env, episodes: int, seeds: list[int], noise: float):
    """(eval_runs(indices, actor_params, normalizers) -> success rates of the progress
    evaluations of the runs at `indices` (their seeds' episodes), in one call; compile(
    actor_params, normalizer, k) of their program for k actors of those shapes)."""
    run = evaluate.make_run(env, evaluate.actor_spec(None, None))
    episodes_of = [_eval_episodes(env, episodes, s, noise) for s in seeds]

    def eval_runs(indices, actor_params, normalizers):
        if len(indices) == 1:
            out = [run((actor_params[0], normalizers[0]), *episodes_of[indices[0]])]
        else:
            both = side_by_side.stack([episodes_of[i] for i in indices])
            out = jax.device_get(evaluate.actors_on_own_episodes(run)(
                side_by_side.stack(list(zip(actor_params, normalizers, strict=True))), *both))
            out = [jax.tree.map(lambda x, j=j: x[j], out) for j in range(len(indices))]
        return [evaluate.summarize(o)["success_rate"] for o in out]

    def compile_for(actor_params, normalizer, k: int = 1) -> None:
        if k == 1:
            run.lower((actor_params, normalizer), *episodes_of[0]).compile()
            return
        lead = jax.tree.map(lambda x: jax.ShapeDtypeStruct((k,) + tuple(x.shape), x.dtype),
                            ((actor_params, normalizer), episodes_of[0]))
        evaluate.actors_on_own_episodes(run).lower(lead[0], *lead[1]).compile()

    return eval_runs, compile_for


def _summing_seconds(fn, total: list):
    """`fn` that adds each call's seconds to total[0]; its results are read back as floats,
    so the seconds include the device work (progress evaluations are timed apart with this, so
    that train_seconds less eval_seconds is the learner's own). The rows' `eval/seconds` of
    metrics.jsonl cannot give this sum: after a resume they hold the killed process's too."""
    def timed(*args):
        t0 = time.perf_counter()
        out = [float(x) for x in fn(*args)]
        total[0] += time.perf_counter() - t0
        return out
    return timed


def _clean_critics(config, algos) -> bool:
    """Whether any of `algos` has critics that see the clean observation."""
    return any(config.offline[a].get("critic") is not None
               and config.offline[a].critic.observation == "clean" for a in algos)


_ORDER = {"bc": 0, "iql": 1, "td3bc": 2}


def learners_to_train(config, workdir) -> list[str]:
    """The offline learners whose policy is not exported yet, in the order they train: the
    quickest program to compile first, so that the others compile while it trains (on an H200:
    BC 3.7 s, IQL 8.5 s, TD3BC 14.0 s)."""
    todo = [a for a in config.offline.algos
            if not os.path.exists(os.path.join(workdir, "policies", f"{a}.npz"))]
    return sorted(todo, key=_ORDER.__getitem__)


def _observations(config, todo) -> dict:
    # The actor's (noisy) input, and the clean one for critics that see it [P §3.2].
    return {"observation": "noisy",
            "critic_observation": "clean" if _clean_critics(config, todo) else None}


def offline_table(config, workdir) -> data.DeviceTable | None:
    """The table the offline stage will train on, for the expert stage to fill as it writes
    the dataset (the stage then reads nothing back); None when no learner is left to train."""
    todo = learners_to_train(config, workdir)
    return data.DeviceTable(**_observations(config, todo)) if todo else None


def training_table(config, todo, dataset_dir, table, log):
    """(transitions, normalizer, info) of the dataset: the expert stage's `table` when it holds
    the whole dataset, else loaded, streamed to the device in blocks (host memory stays small
    however large the dataset)."""
    t0, want = time.perf_counter(), _observations(config, todo)
    if table is not None and want == {"observation": table.observation,
                                      "critic_observation": table.critic_observation}:
        loaded = table.result(dataset_dir)
        if loaded is not None:
            log(f"[offline] the expert stage's {loaded[0].observations.shape[0]:,} transitions, "
                "kept on the device as they were written: nothing to load")
            return loaded
    loaded = data.load_transitions_to_device(dataset_dir, **want)
    log(f"[offline] dataset loaded: {loaded[0].observations.shape[0]:,} transitions in "
        f"{time.perf_counter() - t0:.1f} s")
    return loaded


def _return_bounds(config, learner) -> tuple[float, float] | None:
    """The bounds of any discounted return of the env's rewards at the learner's gamma (its
    critics' target clip); None for a learner without critics."""
    if "gamma" not in learner:
        return None
    params = reward.make_params(config.env)
    return reward.return_bounds(params, env_config.max_target_distance(config.env),
                                float(learner.gamma))


def _compile_in_background(config, groups: dict, sizes: dict, stats, later, compiling: dict,
                           compile_eval=None) -> None:
    """Each learner's chunk program compiled in a thread while the dataset loads, if it must
    (and the next learner's while the first trains): a chunk's shapes are known from the
    datasets' statistics alone. `groups`: each learner's seeds, side by side in one program
    when several (their tables padded to the longest of `sizes`); `stats`: one dataset's.
    The progress evaluations' program (`compile_eval`, for each learner's layers and seeds)
    compiles beside the first learner's, in a thread of its own: the first learner evaluates
    before a queue behind its own program would reach it. Then the later stages' jobs."""
    chunk = min(int(config.offline.chunk_updates), int(config.offline.updates))
    for i, (algo, group) in enumerate(groups.items()):
        n = max(sizes[s.index] for s in group)
        queue_ahead(compiling, algo, functools.partial(
            offline_train.compile_chunk, algo, config.offline[algo], OBS_SIZE, ACTION_SIZE, n,
            chunk, runs=len(group)))
        if i == 0 and compile_eval is not None:
            normalizer = data.normalizer_of(stats)
            shapes = {(tuple(config.offline[a].hidden_sizes), len(g)) for a, g in groups.items()}
            compiling["offline evaluation"] = beside(functools.partial(
                run_all, [functools.partial(compile_eval, networks.actor_shapes(
                    h, OBS_SIZE, ACTION_SIZE), normalizer, k) for h, k in sorted(shapes)]))
    for name, job in later:
        queue_ahead(compiling, name, job)


def _warm_up_in_background(config, groups: dict, sizes: dict):
    """The future of a thread that compiles the set-up of every learner after the first
    (`offline_train.warm_up`, for each of its seeds' table lengths) while the first one
    trains, beside the compile thread, whose queue holds the chunk programs; None when one
    learner or none is left."""
    if len(groups) < 2:
        return None
    return beside(functools.partial(run_all, [functools.partial(
        offline_train.warm_up, a, config.offline[a], OBS_SIZE, ACTION_SIZE,
        [sizes[s.index] for s in group]) for a, group in list(groups.items())[1:]]))


def _wait_for_warm_up(warming, algo: str, log) -> None:
    # Done while the first learner trained. Like a compile ahead, one that failed leaves the
    # learner to compile its own set-up: it costs seconds, not the run.
    try:
        warming.result()
    except Exception as e:
        log(f"[{algo}] compiling the set-up ahead failed ({type(e).__name__}: {e}); the learner "
            "compiles its own")


def _learner_groups(seeds) -> tuple[dict, dict]:
    """(each learner left to train, in `learners_to_train`'s order -> the seeds it trains
    for; each seed's index -> its learners left)."""
    todo = {s.index: learners_to_train(s.config, s.workdir) for s in seeds}
    order = sorted({a for t in todo.values() for a in t}, key=_ORDER.__getitem__)
    return {a: [s for s in seeds if a in todo[s.index]] for a in order}, todo


def _export(seed, algo, state, loaded, group_size: int, seconds: float, eval_seconds: float,
            env, log) -> str:
    config = seed.config
    path = os.path.join(seed.workdir, "policies", f"{algo}.npz")
    meta = {"algo": algo, "config": config.offline[algo].to_dict(), "commit": commit(),
            "seed": int(config.seed), "updates": int(state.step),
            "dataset": os.path.abspath(seed.dataset),
            "dataset_episodes": int(len(loaded[2]["episode_lengths"])),
            "dataset_transitions": int(loaded[0].observations.shape[0]),
            "train_seconds": seconds, "eval_seconds": eval_seconds,
            "runs_side_by_side": group_size, "device": jax.devices()[0].device_kind}
    save_policy(path, state.actor_params, loaded[1], meta, env_config=env.config)
    write_json(path[:-4] + ".json", meta)
    log(f"[{algo}] exported {path}")
    return path


def stage_offline(seeds, env, log, compiling=None, later=(), many: bool = False) -> list[dict]:
    """Every seed's offline learners (`seeds`: `layout.Seed`s, their datasets made), each
    exported as it would be alone; per seed, {learner: its policy file}. The learners train
    one after another, each learner's seeds side by side in one program. `compiling` (a
    dict, filled here): name -> future of each program compiled in the background; `later`:
    (name, fn) compile jobs of later stages, queued after the learners' own, so that they run
    while the device trains and the host would idle; `many`: the lines name each seed. A
    seed's `table` (the expert stage's `offline_table`, filled) serves its learners without a
    read."""
    t_stage, config = time.perf_counter(), seeds[0].config
    compiling = {} if compiling is None else compiling
    groups, todo = _learner_groups(seeds)
    paths = {s.index: {} for s in seeds}
    for s in seeds:
        os.makedirs(os.path.join(s.workdir, "policies"), exist_ok=True)
        for algo in (a for a in s.config.offline.algos if a not in todo[s.index]):
            path = os.path.join(s.workdir, "policies", f"{algo}.npz")
            s.log(log, many)(f"[{algo}] policy found at {path}: skipped")
            paths[s.index][algo] = path
    stats = {s.index: s.dataset_stats() for s in seeds if todo[s.index]}
    sizes = {i: int(st["total_steps"]) for i, st in stats.items()}
    evals = compile_eval = None
    if config.offline.eval_every > 0 and groups:
        noise = 1.0 if config.eval.noise_during_training else 0.0
        evals = {a: _progress_evaluations(env, config.offline.eval_episodes,
                                          [s.config.seed + 17 for s in g], noise)
                 for a, g in groups.items()}
        compile_eval = next(iter(evals.values()))[1]
    _compile_in_background(config, groups, sizes, next(iter(stats.values()), None), later,
                           compiling, compile_eval)
    warming = _warm_up_in_background(config, groups, sizes)
    loaded = {}
    for algo, group in groups.items():
        glog = group[0].log(log, many) if len(group) == 1 else log
        for s in group:
            if s.index not in loaded:
                loaded[s.index] = training_table(s.config, todo[s.index], s.dataset, s.table,
                                                 s.log(log, many))
        glog(f"[{algo}] chunk program compiled in {compiling[algo].result():.1f} s, "
             f"{time.perf_counter() - t_stage:.1f} s into the stage"
             + (f" ({len(group)} seeds side by side)" if len(group) > 1 else ""))
        if warming is not None and algo != next(iter(groups)):
            _wait_for_warm_up(warming, algo, glog)
            warming = None
        for s, path in zip(group, _train_group(algo, group, loaded, evals, compiling, env,
                                               log, many), strict=True):
            paths[s.index][algo] = path
    return [paths[s.index] for s in seeds]


def _train_group(algo, group, loaded, evals, compiling, env, log, many: bool) -> list[str]:
    """One learner for its seeds `group`, side by side, each exported (its policy files);
    `evals`: each learner's progress evaluations (`_progress_evaluations`), or None."""
    config = group[0].config
    eval_seconds = [0.0]
    eval_runs = None
    if evals is not None:
        normalizers = [loaded[s.index][1] for s in group]
        eval_runs = _summing_seconds(after_compile(
            lambda idx, params: evals[algo][0](idx, params, [normalizers[i] for i in idx]),
            compiling.get("offline evaluation")), eval_seconds)
    runs = [offline_train.Run(loaded[s.index][0], loaded[s.index][1],
                              os.path.join(s.workdir, "offline", algo), int(s.config.seed),
                              loaded[s.index][2].get("critic_normalizer"),
                              tag=f"[seed {s.index}] [{algo}]" if many else None) for s in group]
    t0 = time.perf_counter()
    states = offline_train.train(
        algo, config.offline[algo], runs, config.offline.updates, config.offline.chunk_updates,
        eval_every=max(1, config.offline.eval_every), print_fn=log, eval_runs=eval_runs,
        bounds=_return_bounds(config, config.offline[algo]))
    seconds = time.perf_counter() - t0
    return [_export(s, algo, state, loaded[s.index], len(group), seconds, eval_seconds[0], env,
                    s.log(log, many)) for s, state in zip(group, states, strict=True)]
