"""The PPO stages, every seed's runs side by side in one program: the fine-tune from the
offline actor (and its critic warm-up ablation), and the online baselines (PPO from scratch,
PPO and AMP with the two-stage curriculum); with each stage's compile job, which compiles
its chunk program from shapes alone during the stage before."""

from __future__ import annotations

import functools
import os
import time

import jax
import numpy as np

from dockjax import data
from dockjax.agents import amp, ppo
from dockjax.pipeline.ahead import wait_for_compile
from dockjax.pipeline.layout import Seed, commit, write_json
from dockjax.pipeline.plan import BASELINE_SPECS, finetune_runs, predock_rounds


def _finetune_todo(config, workdir) -> dict[str, int]:
    return {n: w for n, w in finetune_runs(config).items()
            if not os.path.exists(os.path.join(workdir, "policies", f"{n}.npz"))}


def _seed_suffix(seed: Seed, many: bool) -> str:
    """What tells a seed's PPO runs apart beside other seeds' (nothing with one seed)."""
    return f" seed {seed.index}" if many else ""


def finetune_compile_job(seeds: list[Seed], env):
    """A job that compiles, from shapes alone, the fine-tune's chunk program for the runs left
    in `seeds` (None when nothing is left to fine-tune), for the pipeline to run during the
    offline stage. Runs of several seeds bring their own datasets' normalisers."""
    todos = [_finetune_todo(s.config, s.workdir) for s in seeds]
    warmups = [w for todo in todos for w in todo.values()]
    if not warmups:
        return None
    config = seeds[0].config
    env = env.variant(noise=bool(config.finetune.noise))
    # The runs start from the offline actor, whose layers are its learner's (configs/quick.py
    # shrinks them), not a fresh PPO actor's.
    start = config.offline[config.finetune.init_from]
    return functools.partial(ppo.compile_chunk, config.finetune.ppo, env,
                             int(config.finetune.chunk_rounds), warmups,
                             per_run=sum(bool(t) for t in todos) > 1,
                             actor_hidden_sizes=tuple(start.hidden_sizes))


def _finetune_run_specs(seed: Seed, todo: dict[str, int], suffix: str) -> list[ppo.Run]:
    config, workdir = seed.config, seed.workdir
    src = config.finetune.init_from
    folder = lambda name, w: os.path.join(workdir, "ppo" if name == f"{src}_ppo" else f"ppo_warmup{w}")  # noqa: E731
    return [ppo.Run(folder(n, w), name=n + suffix, warmup_rounds=w,
                    init_policy=seed.policies[src], seed=int(config.seed),
                    export=os.path.join(workdir, "policies", f"{n}.npz")) for n, w in todo.items()]


def stage_finetune(seeds: list[Seed], env, log, compiled=None) -> list[dict[str, str]]:
    """PPO from each seed's exported offline actor and its normalization [P §3.2]: the
    fine-tune and its ablation, of every seed, side by side in one program (each run is the
    one it would be alone: its seed's PRNG and normaliser). `compiled`: the future of
    `finetune_compile_job`'s job, waited for before the first chunk runs. Returns each seed's
    policy paths."""
    src, many = seeds[0].config.finetune.init_from, len(seeds) > 1
    for s in seeds:
        if src not in s.policies or not os.path.exists(s.policies[src]):
            raise ValueError(f"config.finetune.init_from = {src!r}: no exported policy at "
                             f"{s.policies.get(src)}; run the offline stage with it first")
    # PPO's actor learns on noisy observations, its critic on clean ones [P §3.2].
    env = env.variant(noise=bool(seeds[0].config.finetune.noise))
    paths = [{n: os.path.join(s.workdir, "policies", f"{n}.npz") for n in finetune_runs(s.config)}
             for s in seeds]
    todos = [_finetune_todo(s.config, s.workdir) for s in seeds]
    for p, todo in zip(paths, todos, strict=True):
        for name in (n for n in p if n not in todo):
            log(f"[finetune] policy found at {p[name]}: skipped")
    if not any(todos):
        return paths
    if compiled is not None:
        wait_for_compile(compiled, log)
    cfg = seeds[0].config.finetune.ppo
    runs = [r for s, todo in zip(seeds, todos, strict=True)
            for r in _finetune_run_specs(s, todo, _seed_suffix(s, many))]
    for r in runs:
        log(f"[finetune] {r.name}: {cfg.rounds} rounds, {r.warmup_rounds} of them critic warm-up")
    if len(runs) > 1:
        log(f"[finetune] {' and '.join(r.name for r in runs)} side by side in one program")
    t0 = time.perf_counter()
    ppo.train(cfg, env, runs, seed=seeds[0].config.seed,
              chunk_rounds=seeds[0].config.finetune.chunk_rounds, print_fn=log)
    seconds = time.perf_counter() - t0
    for s, p, todo in zip(seeds, paths, todos, strict=True):
        for n, w in todo.items():
            run_cfg = cfg.copy_and_resolve_references()
            run_cfg.critic_warmup_rounds = w
            meta = {"algo": n, "config": run_cfg.to_dict(), "commit": commit(),
                    "seed": int(s.config.seed), "init_from": os.path.abspath(s.policies[src]),
                    "train_seconds": seconds}
            if len(runs) > 1:
                meta["trained_with"] = [r.name for r in runs]  # one program: the group's seconds
            write_json(p[n][:-4] + ".json", meta)
            log(f"[finetune] exported {p[n]}")
    return paths


def _expert_pairs(config, obs, nxt) -> amp.ExpertData:
    """The expert's clean transitions (host or device arrays, in the dataset's row order),
    subsampled to `baselines.amp_max_transitions`: a uniform subsample bounds device memory."""
    if len(obs) > config.baselines.amp_max_transitions:
        idx = np.random.default_rng(config.seed).choice(
            len(obs), config.baselines.amp_max_transitions, replace=False)
        obs, nxt = obs[idx], nxt[idx]
    return amp.make_expert(obs, nxt)


def amp_pairs_from_table(seed: Seed) -> amp.ExpertData | None:
    """The expert pairs the seed's AMP runs learn from, gathered on the device from the expert
    stage's episodes (`seed.table`, which holds the clean observations for the critics), the
    same as `_amp_hook` reads from the dataset; None when no AMP run is left to train or the
    table lacks them (the baselines stage then reads the dataset)."""
    table = seed.table
    if (table is None or table.critic_observation != "clean"
            or not any(BASELINE_SPECS[n].amp for n in _baselines_todo(seed))):
        return None
    loaded = table.result(seed.dataset)
    if loaded is None:
        return None
    rows = loaded[0]
    return _expert_pairs(seed.config, rows.critic_observations, rows.next_critic_observations)


def _amp_hook(seed: Seed, env) -> dict:
    """`train`'s hook arguments for the seed's AMP: the discriminator's hook, its fresh state
    and the expert's clean transitions (`seed.amp_pairs`, else read from the dataset)."""
    config, pairs = seed.config, seed.amp_pairs
    if pairs is None:
        _, _, info = data.load_transitions(seed.dataset, observation="clean", keep=("clean",))
        pairs = _expert_pairs(config, info["clean_observations"], info["next_clean_observations"])
    return dict(reward_hook=amp.RewardHook(config.baselines.amp),
                hook_aux=_amp_start(seed, env), hook_data=pairs)


def _amp_start(seed: Seed, env) -> amp.DiscState:
    # D sees clean observations in the dataset's own eq. (9) frame, eps included.
    config, clean = seed.config, data.normalizer_of(seed.dataset_stats(), "clean")
    return amp.init(config.baselines.amp, jax.random.PRNGKey(config.seed + 5),
                    env.observation_size, clean.obs_mean, clean.obs_std + clean.eps)


def _amp_pairs(seed: Seed) -> int:
    """How many expert pairs the seed's AMP learns from, from its dataset's statistics alone."""
    return min(int(seed.dataset_stats()["total_steps"]),
               int(seed.config.baselines.amp_max_transitions))


def _amp_side_by_side(pending: list[tuple[Seed, list[str]]]) -> bool:
    """Whether the seeds' AMP runs can share one program: each seed's own expert pairs stacked
    along the runs, which needs the same number of pairs in every seed (at paper scale every
    seed keeps `amp_max_transitions` of its 5 M)."""
    return len({_amp_pairs(s) for s, _ in pending}) == 1


def _amp_hook_shapes(config, env, seed: Seed, runs: int | None = None) -> dict:
    """`_amp_hook`'s arguments as shapes, from the dataset's statistics alone; with `runs`, the
    expert pairs of that many runs' own, stacked (`ppo.PerRunHookData`)."""
    lead = () if runs is None else (runs,)
    pair = jax.ShapeDtypeStruct((*lead, _amp_pairs(seed), int(env.observation_size)), np.float32)
    pairs = amp.ExpertData(obs=pair, next_obs=pair)
    return dict(reward_hook=amp.RewardHook(config.baselines.amp),
                hook_aux=jax.eval_shape(lambda: _amp_start(seed, env)),
                hook_data=pairs if runs is None else ppo.PerRunHookData(pairs))


def baselines_compile_job(seeds: list[Seed], env):
    """A job that compiles, from shapes alone, the baselines' chunk program for the runs left
    in `seeds` (None when none is left), for the pipeline to run during the fine-tune: the
    program both halves of `stage_baselines` call, or, with AMP beside several seeds whose
    pair counts differ, the first seed's (those seeds train one after another)."""
    pending = [(s, t) for s in seeds if (t := _baselines_todo(s))]
    if not pending:
        return None
    with_amp = any(BASELINE_SPECS[n].amp for _, t in pending for n in t)
    if with_amp and not _amp_side_by_side(pending):
        pending = pending[:1]
    config, many = pending[0][0].config, len(seeds) > 1
    flagged = any(BASELINE_SPECS[n].curriculum for _, t in pending for n in t)
    runs = [r for s, t in pending for r in _baseline_run_specs(s, t, 2, flagged,
                                                               _seed_suffix(s, many))]
    b, eps = config.baselines, float(data.normalizer_of(pending[0][0].dataset_stats()).eps)
    hook = {}
    if any(r.hooked for r in runs):  # the AMP runs'
        own = len(runs) if len(pending) > 1 else None  # several seeds: each its own pairs
        hook = dict(_amp_hook_shapes(config, env, pending[0][0], own),
                    hook_on=[r.hooked for r in runs])
    return functools.partial(ppo.compile_chunk, b.ppo, env.variant(noise=bool(b.noise)),
                             int(config.finetune.chunk_rounds),
                             [int(b.ppo.critic_warmup_rounds)] * len(runs),
                             eps=eps, per_run=len(pending) > 1,
                             tasked=flagged, **hook)


def _baseline_run_specs(seed: Seed, todo: list[str], half: int, flagged: bool,
                        suffix: str = "", own_hook: dict | None = None) -> list[ppo.Run]:
    """The PPO runs of one seed in one half of the baselines' schedule (`stage_baselines`):
    half 1 is PPO from scratch up to the pre-dock stage's end beside each curriculum's pre-dock
    stage, half 2 the rest of scratch beside each docking stage, from its pre-dock stage's
    policy. With a curriculum in the program (`flagged`) every run carries its task flag, so
    that both halves share one program; scratch alone flies the env's own task, in the
    fine-tune's program. A fresh actor takes the seed's dataset's eq. (9) statistics.
    `own_hook`: the seed's AMP state and expert pairs (`hook_aux`, `hook_data`) for its AMP
    runs, beside other seeds'."""
    b = seed.config.baselines
    total, stage1 = int(b.ppo.rounds), predock_rounds(b)
    dock, predock = ("dock", "predock") if flagged else (None, None)
    common = dict(seed=int(seed.config.seed), normalizer=data.normalizer_of(seed.dataset_stats()))
    runs = []
    for name in todo:
        spec, folder = BASELINE_SPECS[name], os.path.join(seed.workdir, "baselines", name)
        first, out = os.path.join(folder, "stage1.npz"), _baseline_path(seed, name)
        own = own_hook if spec.amp and own_hook else {}
        if not spec.curriculum:
            runs.append(ppo.Run(folder, name=name + suffix, rounds=total, task=dock, export=out,
                                until=stage1 if half == 1 else None, hooked=spec.amp, **own,
                                **common))
        elif half == 1:
            runs.append(ppo.Run(os.path.join(folder, "stage1"), name=f"{name} stage 1{suffix}",
                                rounds=stage1, task=predock, hooked=spec.amp, export=first, **own,
                                **common))
        else:
            runs.append(ppo.Run(os.path.join(folder, "stage2"), name=f"{name} stage 2{suffix}",
                                rounds=total - stage1, task=dock, init_policy=first,
                                hooked=spec.amp, export=out, seed=common["seed"], **own))
    return runs


def _baseline_path(seed: Seed, name: str) -> str:
    return os.path.join(seed.workdir, "policies", f"{name}.npz")


def _baselines_todo(seed: Seed) -> list[str]:
    return [n for n in seed.config.baselines.runs if not os.path.exists(_baseline_path(seed, n))]


def _half1(seed: Seed, todo: list[str]) -> list[str]:
    """The runs of `todo` in half 1: scratch, and each curriculum whose pre-dock stage is not
    exported yet."""
    return [n for n in todo if not BASELINE_SPECS[n].curriculum or not os.path.exists(
        os.path.join(seed.workdir, "baselines", n, "stage1.npz"))]


def stage_baselines(seeds: list[Seed], env, log) -> list[dict[str, str]]:
    """The online baselines of Table 4, each with the fine-tune run's step budget: PPO from
    scratch; PPO with the two-stage curriculum (contact-free flight to the pre-dock pose,
    then docking from that stage's policy); AMP with the same curriculum. The ones not yet
    trained, of every seed, train side by side in one program, in two halves
    (`_baseline_run_specs`); AMP's hook is on in its runs only. A curriculum whose pre-dock
    stage is done (its export exists) sits half 1 out; so does the half when only scratch is
    left. Each seed's AMP learns from its own expert pairs, stacked along the runs; seeds
    whose pair counts differ (datasets smaller than `amp_max_transitions`) cannot stack them,
    and then train one by one."""
    b = seeds[0].config.baselines
    for s in seeds:
        for name in (n for n in b.runs if n not in _baselines_todo(s)):
            log(f"[{name}] policy found at {_baseline_path(s, name)}: skipped")
    todos = [_baselines_todo(s) for s in seeds]
    pending = [(s, t) for s, t in zip(seeds, todos, strict=True) if t]
    with_amp = any(BASELINE_SPECS[n].amp for _, t in pending for n in t)
    if len(pending) > 1 and with_amp and not _amp_side_by_side(pending):
        log(f"[baselines] AMP learns from each seed's own expert pairs, and the seeds keep "
            f"{sorted({_amp_pairs(s) for s, _ in pending})} of them: seeds "
            f"{', '.join(str(s.index) for s, _ in pending)} train one after another")
        for s, _ in pending:
            _train_baselines([(s, _baselines_todo(s))], env, log, len(seeds) > 1)
    elif pending:
        _train_baselines(pending, env, log, len(seeds) > 1)
    return [{n: _baseline_path(s, n) for n in b.runs} for s in seeds]


def _train_baselines(pending: list[tuple[Seed, list[str]]], env, log, many: bool) -> None:
    """`stage_baselines`' two halves for the seeds and runs `pending`, in one program."""
    config = pending[0][0].config
    b = config.baselines
    common = dict(seed=config.seed, chunk_rounds=config.finetune.chunk_rounds, print_fn=log)
    own = {s.index: None for s, _ in pending}
    if any(BASELINE_SPECS[n].amp for _, todo in pending for n in todo):
        hooks = {}
        for s, _ in pending:
            t1, kept = time.perf_counter(), s.amp_pairs is not None
            hooks[s.index] = _amp_hook(s, env)
            s.amp_pairs = None
            where = ("taken from the expert stage's episodes on the device" if kept
                     else f"read from {s.dataset}")
            log(f"[baselines] AMP's expert pairs{_seed_suffix(s, many)}: {where} "
                f"({time.perf_counter() - t1:.1f} s)")
        common["reward_hook"] = next(iter(hooks.values()))["reward_hook"]  # one config for all
        hooks = {i: {k: v for k, v in h.items() if k != "reward_hook"} for i, h in hooks.items()}
        if len(pending) == 1:  # one seed's pairs, for every run
            common.update(hooks[pending[0][0].index])
        else:  # each seed's AMP runs their seed's own (`_amp_side_by_side`)
            own = hooks
    env = env.variant(noise=bool(b.noise))
    t0 = time.perf_counter()
    flagged = any(BASELINE_SPECS[n].curriculum for _, todo in pending for n in todo)
    half1 = [(s, _half1(s, todo)) for s, todo in pending]
    named = lambda groups: ", ".join(n + _seed_suffix(s, many) for s, g in groups for n in g)  # noqa: E731
    if any(BASELINE_SPECS[n].curriculum for _, h in half1 for n in h):
        log(f"[baselines] side by side, half 1: {named(half1)} (the curricula's pre-dock "
            f"stages, {predock_rounds(b)} rounds)")
        ppo.train(b.ppo, env, [r for s, h in half1 for r in _baseline_run_specs(
            s, h, 1, flagged, _seed_suffix(s, many), own[s.index])], **common)
    log(f"[baselines] side by side, half 2: {named(pending)} (the curricula's docking stages, "
        f"{int(b.ppo.rounds) - predock_rounds(b)} rounds)")
    runs = [r for s, todo in pending for r in _baseline_run_specs(
        s, todo, 2, flagged, _seed_suffix(s, many), own[s.index])]
    ppo.train(b.ppo, env, runs, **common)
    together = [n + _seed_suffix(s, many) for s, todo in pending for n in todo]
    for s, todo in pending:
        for name in todo:
            meta = {"algo": name, "config": b.to_dict(), "commit": commit(),
                    "seed": int(s.config.seed), "train_seconds": time.perf_counter() - t0}
            if len(together) > 1:
                meta["trained_with"] = together  # one program: train_seconds is the group's
            write_json(_baseline_path(s, name)[:-4] + ".json", meta)
            log(f"[{name}] exported {_baseline_path(s, name)}")
