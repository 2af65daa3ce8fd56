"""The stages of the main job, each writing its output into the workdir and skipped when
that output is already there, so a killed run resumes where it stopped:

    expert    -> WORKDIR/dataset/           (Minari format, eq. 9 statistics beside it)
    offline   -> WORKDIR/offline/ALGO/      (orbax checkpoints, metrics.jsonl)
                 WORKDIR/policies/ALGO.npz  (+ ALGO.json: config, commit, seed, evaluation)
    finetune  -> WORKDIR/ppo/ (orbax checkpoints, metrics.jsonl), WORKDIR/policies/td3bc_ppo.npz;
                 with a critic warm-up ablation also WORKDIR/ppo_warmupN/, td3bc_ppo_warmup.npz
    evaluate  -> WORKDIR/eval.json          (every policy, noise off and on, one jitted sweep each)
    baselines -> WORKDIR/baselines/NAME/ (PPO runs; curricula in stage1/ and stage2/),
                 WORKDIR/policies/NAME.npz for NAME in ppo_scratch, ppo_curriculum, amp_curriculum
    report    -> WORKDIR/table4.md, table4.csv; WORKDIR/deploy/ (the fine-tuned policy as C and
                 ONNX, and sim2sim.json: it flown in the MuJoCo C engine against MJX)

With config.seeds = N > 1, training seed I (config.seed + I for everything seeded) lives in
WORKDIR/seed_I/, laid out as the one-seed workdir above, and the report stage adds Table 4
across the seeds (mean, Student-t interval over the seeds, each seed's figures) as
WORKDIR/table4.md, table4.csv and table4_seeds.png. The stages run stage by stage over the
seeds; the fine-tune and the baselines train every seed's runs side by side in one program.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import subprocess
import time
from typing import Any

import jax
import ml_collections
import mujoco
import numpy as np

from dockjax import (
    data,
    evaluate,
    expert,
    expert_data,
    memory_maps,
    progress,
    render,
    report,
    robustness,
    rollout,
    sim2sim,
)
from dockjax.agents import amp, networks, offline_train, ppo
from dockjax.policy import load_policy, save_policy
from dockjax.sim import ACTION_SIZE, OBS_SIZE, DockingEnv, reward
from dockjax.sim import config as env_config
from dockjax.training.config import check_matmul_precision

STAGES = ("expert", "offline", "finetune", "baselines", "evaluate", "report")
OFFLINE_ALGOS = ("bc", "td3bc", "iql")
# The stages that train every seed's runs side by side in one program (PPO's vmapped runs).
BATCHED_STAGES = ("finetune", "baselines")

BASELINES = ("ppo_scratch", "ppo_curriculum", "amp_curriculum")


@dataclasses.dataclass(frozen=True)
class Baseline:
    curriculum: bool  # pre-dock flight first, then docking from that stage's policy
    amp: bool  # AMP's style reward (the discriminator hook) on


BASELINE_SPECS = {"ppo_scratch": Baseline(curriculum=False, amp=False),
                  "ppo_curriculum": Baseline(curriculum=True, amp=False),
                  "amp_curriculum": Baseline(curriculum=True, amp=True)}

ALGO_TYPE = {"expert": "rule-based", "bc": "offline", "td3bc": "offline", "iql": "offline",
             "td3bc_ppo": "offline-to-online", "iql_ppo": "offline-to-online",
             "td3bc_ppo_warmup": "offline-to-online", "iql_ppo_warmup": "offline-to-online",
             "ppo_scratch": "online", "ppo_curriculum": "online", "amp_curriculum": "online"}


def parse_stages(spec: str) -> list[str]:
    names = [s.strip() for s in str(spec).split(",") if s.strip()]
    bad = [s for s in names if s not in STAGES]
    if bad or not names:
        raise ValueError(f"config.stages = {spec!r}: each stage must be one of {', '.join(STAGES)}")
    return names


def _within(path: str, check, node, own: str = "config.") -> None:
    """Run a sub-config's own check, naming its fields by their path from the top, so that the
    message reads as the flag to fix (`config.env.ctrl_dt`, not `config.ctrl_dt`)."""
    try:
        check(node)
    except ValueError as e:
        msg = str(e)
        if msg.startswith(own):  # the check's own name for its fields
            raise ValueError(f"{path}.{msg[len(own):]}") from None
        raise ValueError(f"{path}: {msg}") from None


def validate(config: ml_collections.ConfigDict) -> None:
    """Check the pipeline's own fields before anything compiles (the env checks its own)."""
    parse_stages(config.stages)
    n = config.get("seeds", 1)
    if isinstance(n, bool) or not (isinstance(n, int) and n >= 1):
        raise ValueError(f"config.seeds = {n!r}: must be an integer >= 1, the training seeds of "
                         "every Table 4 row")
    _within("config.env", env_config.validate, config.env)
    _within("config.expert.policy", expert.validate, config.expert.policy, own="expert.")
    for path, v in (("expert.episodes", config.expert.episodes), ("expert.chunk", config.expert.chunk),
                    ("offline.updates", config.offline.updates),
                    ("offline.chunk_updates", config.offline.chunk_updates),
                    ("eval.episodes", config.eval.episodes),
                    ("report.heatmap_episodes", config.report.heatmap_episodes)):
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"config.{path} = {v!r}: must be an integer >= 1")
    v = config.report.robust_episodes
    if not (isinstance(v, int) and v >= 0):
        raise ValueError(f"config.report.robust_episodes = {v!r}: an integer >= 0 (0: no robustness suite)")
    need = evaluate.suite_latency_steps(config.env)
    if v and need > config.env.max_latency_steps:
        raise ValueError(f"config.env.max_latency_steps = {config.env.max_latency_steps}: the robustness "
                         f"suite's latency needs {need}; raise it, or config.report.robust_episodes=0")
    _within("config.finetune.ppo", ppo.validate, config.finetune.ppo)
    if config.finetune.init_from not in OFFLINE_ALGOS:
        raise ValueError(f"config.finetune.init_from = {config.finetune.init_from!r}: one of {OFFLINE_ALGOS}")
    w = config.finetune.warmup_ablation_rounds
    if not (isinstance(w, int) and 0 <= w < config.finetune.ppo.rounds):
        raise ValueError(f"config.finetune.warmup_ablation_rounds = {w!r}: an integer in "
                         f"[0, finetune.ppo.rounds = {config.finetune.ppo.rounds})")
    if not (isinstance(config.finetune.chunk_rounds, int) and config.finetune.chunk_rounds >= 1):
        raise ValueError(f"config.finetune.chunk_rounds = {config.finetune.chunk_rounds!r}: an integer >= 1")
    b = config.baselines
    bad = [r for r in b.runs if r not in BASELINES]
    if bad:
        raise ValueError(f"config.baselines.runs = {tuple(b.runs)!r}: each must be one of {BASELINES}")
    _within("config.baselines.ppo", ppo.validate, b.ppo)
    if b.ppo.rounds != config.finetune.ppo.rounds:
        raise ValueError(f"config.baselines.ppo.rounds = {b.ppo.rounds}: must equal "
                         f"config.finetune.ppo.rounds ({config.finetune.ppo.rounds}), the same budget")
    if not 0.0 < b.predock_fraction < 1.0:
        raise ValueError(f"config.baselines.predock_fraction = {b.predock_fraction!r}: must be in (0, 1)")
    stage1 = predock_rounds(b)
    if any(BASELINE_SPECS[r].curriculum for r in b.runs) and not 1 <= stage1 < b.ppo.rounds:
        raise ValueError(f"config.baselines.predock_fraction = {b.predock_fraction!r} of "
                         f"{b.ppo.rounds} rounds leaves a curriculum stage empty; each needs >= 1 round")
    if not (isinstance(b.amp_max_transitions, int) and b.amp_max_transitions >= 1):
        raise ValueError(f"config.baselines.amp_max_transitions = {b.amp_max_transitions!r}: an integer >= 1")
    algos = list(config.offline.algos)
    bad = [a for a in algos if a not in OFFLINE_ALGOS]
    if bad or not algos:
        raise ValueError(f"config.offline.algos = {algos!r}: each must be one of {OFFLINE_ALGOS}")
    for a in algos:
        b = config.offline[a].batch_size
        if not (isinstance(b, int) and b >= 1):
            raise ValueError(f"config.offline.{a}.batch_size = {b!r}: must be an integer >= 1")
        check_matmul_precision(config.offline[a], f"config.offline.{a}")
        _check_learner_numbers(config.offline[a], f"config.offline.{a}")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# The offline learners' numbers that have a valid range: field -> (test, what it must be).
_LEARNER_RANGES = {
    "alpha": (lambda v: _number(v) and v >= 0, "a number >= 0"),
    "gamma": (lambda v: _number(v) and 0 < v < 1, "a number in (0, 1)"),
    "tau": (lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]"),
    "expectile": (lambda v: _number(v) and 0 < v < 1, "a number in (0, 1)"),
    "beta": (lambda v: _number(v) and v >= 0, "a number >= 0"),
    "max_weight": (lambda v: _number(v) and v > 0, "a number > 0"),
    "policy_noise": (lambda v: _number(v) and v >= 0, "a number >= 0"),
    "noise_clip": (lambda v: _number(v) and v >= 0, "a number >= 0"),
    "target_pessimism": (lambda v: _number(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "policy_delay": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                     "an integer >= 1"),
    **{lr: (lambda v: _number(v) and v > 0, "a number > 0")
       for lr in ("lr", "actor_lr", "critic_lr", "value_lr")},
    "critic.reward_scale": (lambda v: _number(v) and v > 0, "a number > 0"),
    "critic.input_clip": (lambda v: v is None or (_number(v) and v > 0), "None or a number > 0"),
}


def _check_learner_numbers(learner, path: str) -> None:
    for field, (ok, what) in _LEARNER_RANGES.items():
        node, *rest = field.split(".")
        if node not in learner or (rest and rest[0] not in learner[node]):
            continue
        v = learner[node][rest[0]] if rest else learner[node]
        if not ok(v):
            raise ValueError(f"{path}.{field} = {v!r}: must be {what}")


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(__file__), check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _tagged(stage: str, log):
    """`log` with each line tagged by its stage, as the stages' own lines are."""
    return lambda m: log(f"[{stage}] {m}")


def _write_json(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    os.replace(tmp, path)  # a kill never leaves a half-written marker


def stage_exporting(name: str) -> str | None:
    """The stage that exports policy NAME (WORKDIR/policies/NAME.npz), or None for a name no
    stage writes. A curriculum's first stage (baselines/NAME/stage1.npz) is the baselines'."""
    if name in OFFLINE_ALGOS:
        return "offline"
    if name in BASELINES or name == "stage1":
        return "baselines"
    src, _, rest = name.partition("_")
    return "finetune" if src in OFFLINE_ALGOS and rest in ("ppo", "ppo_warmup") else None


def dataset_path(config, workdir: str) -> str:
    """WORKDIR/dataset, unless config.expert.dataset_dir puts the (large) dataset elsewhere."""
    return config.expert.dataset_dir or os.path.join(workdir, "dataset")


@dataclasses.dataclass
class Seed:
    """One training seed of a run: its config (`config.seed` the seed's own, `config.seeds` 1),
    its folder, and what its stages have made so far."""

    index: int
    config: ml_collections.ConfigDict
    workdir: str
    dataset: str = ""
    policies: dict = dataclasses.field(default_factory=dict)
    results: dict | None = None
    table4: str | None = None

    def log(self, log, many: bool):
        """`log` with each line tagged by the seed, where a run has several."""
        return (lambda m: log(f"[seed {self.index}] {m}")) if many else log


def seed_configs(config, workdir: str) -> list[tuple[ml_collections.ConfigDict, str]]:
    """Each training seed's (config, folder). One seed: the run's own, in WORKDIR. N seeds:
    seed I has config.seed + I and WORKDIR/seed_I (a dataset_dir set outside the workdir gets
    a seed_I folder too), so that seed 0 is the one-seed run."""
    n = int(config.get("seeds", 1))
    if n == 1:
        return [(config, workdir)]
    out = []
    for i in range(n):
        c = config.copy_and_resolve_references()
        c.seed, c.seeds = int(config.seed) + i, 1
        if config.expert.dataset_dir:
            c.expert.dataset_dir = os.path.join(config.expert.dataset_dir, f"seed_{i}")
        out.append((c, os.path.join(workdir, f"seed_{i}")))
    return out


# The env fields that decide the rewards a dataset stores, which the learners train on.
REWARD_FIELDS = ("alpha_rot", "alpha_pos", "alpha_guide", "alpha_force", "guide_r_max",
                 "guide_r_min", "force_target", "fail_penalty", "force_error_cap", "success_bonus")


def _check_dataset_rewards(out: str, meta: dict, env_config) -> None:
    saved = meta.get("dockjax", {}).get("env_config") or {}
    diff = [k for k in REWARD_FIELDS if saved.get(k) != env_config.get(k)]
    if diff:
        raise ValueError(
            f"{out} holds rewards of another reward config ({', '.join(diff)}: "
            f"{[saved.get(k) for k in diff]} there, {[env_config.get(k) for k in diff]} here); "
            "remove it or set config.expert.dataset_dir to another folder")


def stage_expert(config, env, workdir, log) -> str:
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
        _check_dataset_rewards(out, meta, config.env)
        log(f"[expert] dataset found in {out}: skipped")
        return out
    log(f"[expert] {config.expert.episodes} episodes -> {out}")
    res = expert_data.generate(
        env, out, config.expert.episodes, chunk,
        seed=config.seed, expert_config=config.expert.policy, noise_scale=noise,
        progress=log,
    )
    log(f"[expert] {res['successes']}/{res['episodes']} docked; {res['seconds']:.1f} s")
    warning = few_dockings(res["successes"], res["episodes"], config.env)
    if warning:
        log(warning)
    return out


# Below this share of docked expert episodes the offline learners have few dockings to learn
# from: the paper's expert docked 40 %, ours 95 % in the nominal env.
FEW_DOCKINGS = 0.1


def few_dockings(successes: int, episodes: int, env_config) -> str | None:
    """A warning line when the expert docked in under FEW_DOCKINGS of its episodes; None
    otherwise."""
    if episodes == 0 or successes >= FEW_DOCKINGS * episodes:
        return None
    why = (" under randomized dynamics (configs/robust.py narrows the ranges the expert is most "
           "sensitive to; docs/STUDIES.md)" if env_config.randomization.enabled else "")
    return (f"[expert] warning: only {successes} of {episodes} episodes docked{why}; the offline "
            "learners will have few dockings to learn from")


def _actor_eval_fn(env, episodes: int, seed: int, noise: float):
    """(eval_fn(actor_params, normalizer) -> success rate of the progress evaluations,
    compile(actor_params, normalizer) of their program for actors of those shapes)."""
    spec = evaluate.actor_spec(None, None)
    run = evaluate.make_run(env, spec)
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    # Under randomized dynamics (configs/robust.py) the progress evaluations fly drawn
    # airframes too, as the training does.
    cond = evaluate.draw_airframes(env, keys,
                                   evaluate.repeated(evaluate.env_condition(env, noise), episodes))

    def eval_fn(actor_params, normalizer):
        return evaluate.summarize(run((actor_params, normalizer), keys, cond))["success_rate"]

    def compile_for(actor_params, normalizer) -> None:
        run.lower((actor_params, normalizer), keys, cond).compile()

    return eval_fn, compile_for


def _after_compile(fn, compiled: concurrent.futures.Future | None):
    """`fn` that waits for its program's compile ahead before it runs (the same program
    compiled twice at once would cost both); one that failed leaves `fn` to compile its own."""
    def call(*args):
        if compiled is not None:
            concurrent.futures.wait([compiled])
        return fn(*args)

    return call


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def _summing_seconds(fn, total: list):
    """`fn` that adds each call's seconds to total[0]; its result is read back as a float, so
    the seconds include the device work (progress evaluations are timed apart with this, so
    that train_seconds less eval_seconds is the learner's own). The rows' `eval/seconds` of
    metrics.jsonl cannot give this sum: after a resume they hold the killed process's too."""
    def timed(*args):
        t0 = time.perf_counter()
        out = float(fn(*args))
        total[0] += time.perf_counter() - t0
        return out
    return timed


def _clean_critics(config, algos) -> bool:
    """Whether any of `algos` has critics that see the clean observation."""
    return any(config.offline[a].get("critic") is not None
               and config.offline[a].critic.observation == "clean" for a in algos)


def _return_bounds(config, learner) -> tuple[float, float] | None:
    """The bounds of any discounted return of the env's rewards at the learner's gamma (its
    critics' target clip); None for a learner without critics."""
    if "gamma" not in learner:
        return None
    params = reward.make_params(config.env)
    return reward.return_bounds(params, env_config.max_target_distance(config.env),
                                float(learner.gamma))


def _compile_in_background(config, dataset_dir, todo: list[str], later, compiling: dict,
                           compile_eval=None) -> None:
    """Each learner's chunk program compiled in a thread while the dataset loads (and the next
    learner's while the first trains): a chunk's shapes are known from the dataset's metadata
    alone; after the first, the progress evaluations' program (`compile_eval`, for actors of
    each learner's layers). Then the later stages' jobs."""
    if todo:
        n = int(data.read_metadata(dataset_dir)["total_steps"])
        chunk = min(int(config.offline.chunk_updates), int(config.offline.updates))
        for i, algo in enumerate(todo):
            _queue_ahead(compiling, algo, functools.partial(
                offline_train.compile_chunk, algo, config.offline[algo], OBS_SIZE, ACTION_SIZE,
                n, chunk))
            if i == 0 and compile_eval is not None:
                normalizer = data.read_normalizer(dataset_dir)
                sizes = {tuple(config.offline[a].hidden_sizes) for a in todo}
                _queue_ahead(compiling, "offline evaluation", functools.partial(
                    _run_all, [functools.partial(compile_eval, networks.actor_shapes(
                        h, OBS_SIZE, ACTION_SIZE), normalizer) for h in sorted(sizes)]))
    for name, job in later:
        _queue_ahead(compiling, name, job)


def _queue_ahead(compiling: dict, name: str, job) -> None:
    """`job` (a compile) in a background thread once every job queued before it is done, as
    `compiling[name]`, the future of its seconds: the jobs compile one at a time beside the
    device's work, and XLA compiles outside the GIL."""
    earlier = list(compiling.values())
    pool = concurrent.futures.ThreadPoolExecutor(1)
    compiling[name] = pool.submit(_after, earlier, job)
    pool.shutdown(wait=False)


def _after(earlier: list[concurrent.futures.Future], job) -> float:
    concurrent.futures.wait(earlier)
    return _timed(job)


def stage_offline(config, env, workdir, dataset_dir, log, compiling=None,
                  later=()) -> dict[str, str]:
    """`compiling` (a dict, filled here): name -> future of each program compiled in the
    background; `later`: (name, fn) compile jobs of later stages, queued after the learners'
    own, so that they run while the device trains and the host would idle."""
    t_stage = time.perf_counter()
    os.makedirs(os.path.join(workdir, "policies"), exist_ok=True)
    paths = {}
    loaded = None
    todo = [a for a in config.offline.algos
            if not os.path.exists(os.path.join(workdir, "policies", f"{a}.npz"))]
    compiling = {} if compiling is None else compiling
    eval_fn = compile_eval = None
    if config.offline.eval_every > 0:
        eval_fn, compile_eval = _actor_eval_fn(
            env, config.offline.eval_episodes, config.seed + 17,
            1.0 if config.eval.noise_during_training else 0.0)
    _compile_in_background(config, dataset_dir, todo, later, compiling, compile_eval)
    for algo in config.offline.algos:
        policy_path = os.path.join(workdir, "policies", f"{algo}.npz")
        paths[algo] = policy_path
        if os.path.exists(policy_path):
            log(f"[{algo}] policy found at {policy_path}: skipped")
            continue
        if loaded is None:
            t0 = time.perf_counter()
            # The actor's (noisy) input, and the clean one for critics that see it [P §3.2],
            # streamed to the device in blocks: host memory stays small however large the dataset.
            loaded = data.load_transitions_to_device(
                dataset_dir, observation="noisy",
                critic_observation="clean" if _clean_critics(config, todo) else None)
            log(f"[offline] dataset loaded: {loaded[0].observations.shape[0]:,} transitions in "
                f"{time.perf_counter() - t0:.1f} s")
        transitions, normalizer, _ = loaded
        log(f"[{algo}] chunk program compiled in {compiling[algo].result():.1f} s, "
            f"{time.perf_counter() - t_stage:.1f} s into the stage")
        eval_seconds = [0.0]
        t0 = time.perf_counter()
        state = offline_train.run(
            algo, config.offline[algo], transitions, normalizer,
            os.path.join(workdir, "offline", algo), config.offline.updates,
            config.offline.chunk_updates,
            eval_fn=eval_fn and _summing_seconds(_after_compile(
                eval_fn, compiling.get("offline evaluation")), eval_seconds),
            eval_every=max(1, config.offline.eval_every), seed=config.seed, print_fn=log,
            critic_normalizer=loaded[2].get("critic_normalizer"),
            bounds=_return_bounds(config, config.offline[algo]),
        )
        meta = {"algo": algo, "config": config.offline[algo].to_dict(), "commit": _commit(),
                "seed": int(config.seed), "updates": int(state.step),
                "dataset": os.path.abspath(dataset_dir),
                "dataset_episodes": int(len(loaded[2]["episode_lengths"])),
                "dataset_transitions": int(loaded[0].observations.shape[0]),
                "train_seconds": time.perf_counter() - t0, "eval_seconds": eval_seconds[0],
                "device": jax.devices()[0].device_kind}
        save_policy(policy_path, state.actor_params, normalizer, meta, env_config=env.config)
        _write_json(policy_path[:-4] + ".json", meta)
        log(f"[{algo}] exported {policy_path}")
    return paths


def finetune_runs(config) -> dict[str, int]:
    """Policy name -> critic warm-up rounds of each fine-tune run: the main one, and with
    config.finetune.warmup_ablation_rounds > 0 the same run with that much critic warm-up,
    so the report shows what the warm-up does."""
    src = config.finetune.init_from
    runs = {f"{src}_ppo": int(config.finetune.ppo.critic_warmup_rounds)}
    if config.finetune.warmup_ablation_rounds > 0:
        runs[f"{src}_ppo_warmup"] = int(config.finetune.warmup_ablation_rounds)
    return runs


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


def _wait_for_compile(compiled, log, stage: str = "finetune", what: str = "chunk program",
                      during: str = "offline") -> None:
    # Waited for, not raced: the same program compiled twice at once would cost both. A job
    # still running here (the stage before had little or nothing to train) is said so.
    ready = compiled.done()
    if not ready:
        log(f"[{stage}] compiling the {what} (started in the {during} stage) ...")
    try:
        seconds = compiled.result()
        log(f"[{stage}] {what} compiled in {seconds:.1f} s during the {during} stage" if ready
            else f"[{stage}] {what} compiled in {seconds:.1f} s, started in the {during} "
                 "stage and finished here")
    except Exception as e:  # the stage compiles its own, and raises then if it must
        log(f"[{stage}] compiling ahead failed ({type(e).__name__}: {e}); the stage compiles "
            "its own")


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
        _wait_for_compile(compiled, log)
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
            meta = {"algo": n, "config": run_cfg.to_dict(), "commit": _commit(),
                    "seed": int(s.config.seed), "init_from": os.path.abspath(s.policies[src]),
                    "train_seconds": seconds}
            if len(runs) > 1:
                meta["trained_with"] = [r.name for r in runs]  # one program: the group's seconds
            _write_json(p[n][:-4] + ".json", meta)
            log(f"[finetune] exported {p[n]}")
    return paths


def predock_rounds(baselines) -> int:
    """Rounds a curriculum spends on the pre-dock stage; the rest of the budget docks."""
    return int(round(baselines.ppo.rounds * baselines.predock_fraction))


def _amp_hook(config, env, dataset_dir) -> dict:
    """`train`'s hook arguments for AMP: the discriminator's hook, its fresh state and the
    expert's clean transitions (subsampled to `baselines.amp_max_transitions`)."""
    b = config.baselines
    _, _, info = data.load_transitions(dataset_dir, observation="clean", keep=("clean",))
    obs, nxt = info["clean_observations"], info["next_clean_observations"]
    if len(obs) > b.amp_max_transitions:  # a uniform subsample bounds device memory
        idx = np.random.default_rng(config.seed).choice(len(obs), b.amp_max_transitions, replace=False)
        obs, nxt = obs[idx], nxt[idx]
    return dict(reward_hook=amp.RewardHook(b.amp), hook_aux=_amp_start(config, env, dataset_dir),
                hook_data=amp.make_expert(obs, nxt))


def _amp_start(config, env, dataset_dir) -> amp.DiscState:
    # D sees clean observations in the dataset's own eq. (9) frame, eps included.
    clean = data.read_normalizer(dataset_dir, observation="clean")
    return amp.init(config.baselines.amp, jax.random.PRNGKey(config.seed + 5),
                    env.observation_size, clean.obs_mean, clean.obs_std + clean.eps)


def _amp_hook_shapes(config, env, dataset_dir) -> dict:
    """`_amp_hook`'s arguments as shapes, from the dataset's metadata alone."""
    n = min(int(data.read_metadata(dataset_dir)["total_steps"]),
            int(config.baselines.amp_max_transitions))
    pair = jax.ShapeDtypeStruct((n, int(env.observation_size)), np.float32)
    return dict(reward_hook=amp.RewardHook(config.baselines.amp),
                hook_aux=jax.eval_shape(lambda: _amp_start(config, env, dataset_dir)),
                hook_data=amp.ExpertData(obs=pair, next_obs=pair))


def baselines_compile_job(seeds: list[Seed], env):
    """A job that compiles, from shapes alone, the baselines' chunk program for the runs left
    in `seeds` (None when none is left), for the pipeline to run during the fine-tune: the
    program both halves of `stage_baselines` call, or with AMP beside several seeds the first
    seed's (those seeds train one after another, each with its own expert data)."""
    pending = [(s, t) for s in seeds if (t := _baselines_todo(s))]
    if not pending:
        return None
    if any(BASELINE_SPECS[n].amp for _, t in pending for n in t):
        pending = pending[:1]
    config, many = pending[0][0].config, len(seeds) > 1
    flagged = any(BASELINE_SPECS[n].curriculum for _, t in pending for n in t)
    runs = [r for s, t in pending for r in _baseline_run_specs(s, t, 2, flagged,
                                                               _seed_suffix(s, many))]
    b, eps = config.baselines, float(data.read_normalizer(pending[0][0].dataset).eps)
    hook = {}
    if any(r.hooked for r in runs):  # the AMP runs'
        hook = dict(_amp_hook_shapes(config, env, pending[0][0].dataset),
                    hook_on=[r.hooked for r in runs])
    return functools.partial(ppo.compile_chunk, b.ppo, env.variant(noise=bool(b.noise)),
                             int(config.finetune.chunk_rounds),
                             [int(b.ppo.critic_warmup_rounds)] * len(runs),
                             eps=eps, per_run=len(pending) > 1,
                             tasked=flagged, **hook)


def _baseline_run_specs(seed: Seed, todo: list[str], half: int, flagged: bool,
                        suffix: str = "") -> list[ppo.Run]:
    """The PPO runs of one seed in one half of the baselines' schedule (`stage_baselines`):
    half 1 is PPO from scratch up to the pre-dock stage's end beside each curriculum's pre-dock
    stage, half 2 the rest of scratch beside each docking stage, from its pre-dock stage's
    policy. With a curriculum in the program (`flagged`) every run carries its task flag, so
    that both halves share one program; scratch alone flies the env's own task, in the
    fine-tune's program. A fresh actor takes the seed's dataset's eq. (9) statistics."""
    b = seed.config.baselines
    total, stage1 = int(b.ppo.rounds), predock_rounds(b)
    dock, predock = ("dock", "predock") if flagged else (None, None)
    common = dict(seed=int(seed.config.seed), normalizer=data.read_normalizer(seed.dataset))
    runs = []
    for name in todo:
        spec, folder = BASELINE_SPECS[name], os.path.join(seed.workdir, "baselines", name)
        first, out = os.path.join(folder, "stage1.npz"), _baseline_path(seed, name)
        if not spec.curriculum:
            runs.append(ppo.Run(folder, name=name + suffix, rounds=total, task=dock, export=out,
                                until=stage1 if half == 1 else None, hooked=spec.amp, **common))
        elif half == 1:
            runs.append(ppo.Run(os.path.join(folder, "stage1"), name=f"{name} stage 1{suffix}",
                                rounds=stage1, task=predock, hooked=spec.amp, export=first, **common))
        else:
            runs.append(ppo.Run(os.path.join(folder, "stage2"), name=f"{name} stage 2{suffix}",
                                rounds=total - stage1, task=dock, init_policy=first,
                                hooked=spec.amp, export=out, seed=common["seed"]))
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
    left. AMP learns from its seed's own expert pairs, which one program cannot hold for
    several seeds (each dataset has its own size): with AMP, the seeds train one by one."""
    b = seeds[0].config.baselines
    for s in seeds:
        for name in (n for n in b.runs if n not in _baselines_todo(s)):
            log(f"[{name}] policy found at {_baseline_path(s, name)}: skipped")
    todos = [_baselines_todo(s) for s in seeds]
    pending = [(s, t) for s, t in zip(seeds, todos, strict=True) if t]
    if len(pending) > 1 and any(BASELINE_SPECS[n].amp for _, t in pending for n in t):
        log(f"[baselines] AMP learns from each seed's own expert data: seeds "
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
    if any(BASELINE_SPECS[n].amp for _, todo in pending for n in todo):
        [(seed, _)] = pending  # one seed's hook (stage_baselines)
        common.update(_amp_hook(seed.config, env, seed.dataset))
    env = env.variant(noise=bool(b.noise))
    t0 = time.perf_counter()
    flagged = any(BASELINE_SPECS[n].curriculum for _, todo in pending for n in todo)
    half1 = [(s, _half1(s, todo)) for s, todo in pending]
    named = lambda groups: ", ".join(n + _seed_suffix(s, many) for s, g in groups for n in g)  # noqa: E731
    if any(BASELINE_SPECS[n].curriculum for _, h in half1 for n in h):
        log(f"[baselines] side by side, half 1: {named(half1)} (the curricula's pre-dock "
            f"stages, {predock_rounds(b)} rounds)")
        ppo.train(b.ppo, env, [r for s, h in half1 for r in _baseline_run_specs(
            s, h, 1, flagged, _seed_suffix(s, many))], **common)
    log(f"[baselines] side by side, half 2: {named(pending)} (the curricula's docking stages, "
        f"{int(b.ppo.rounds) - predock_rounds(b)} rounds)")
    runs = [r for s, todo in pending for r in _baseline_run_specs(s, todo, 2, flagged,
                                                                  _seed_suffix(s, many))]
    ppo.train(b.ppo, env, runs, **common)
    together = [n + _seed_suffix(s, many) for s, todo in pending for n in todo]
    for s, todo in pending:
        for name in todo:
            meta = {"algo": name, "config": b.to_dict(), "commit": _commit(),
                    "seed": int(s.config.seed), "train_seconds": time.perf_counter() - t0}
            if len(together) > 1:
                meta["trained_with"] = together  # one program: train_seconds is the group's
            _write_json(_baseline_path(s, name)[:-4] + ".json", meta)
            log(f"[{name}] exported {_baseline_path(s, name)}")


def _eval_conditions() -> list[evaluate.Condition]:
    """Table 4's two conditions: sensor noise off, then on."""
    return [evaluate.condition(0.0), evaluate.condition(1.0)]


def _evaluated(workdir: str) -> dict:
    """What WORKDIR/eval.json holds already (a resumed run's), by policy name."""
    out = os.path.join(workdir, "eval.json")
    if not os.path.exists(out):
        return {}
    with open(out) as f:
        return json.load(f)


def _load_actor(env, path: str):
    return load_policy(path, obs_dim=env.observation_size, act_dim=env.action_size)[:2]


def stage_evaluate(config, env, workdir, policies: dict[str, str], log) -> dict:
    out = os.path.join(workdir, "eval.json")
    results = _evaluated(workdir)
    conds = _eval_conditions()
    seed = config.seed + 1000
    todo = {}
    for name in ["expert"] + list(policies):
        if name in results:
            log(f"[evaluate] {name}: found in {out}: skipped")
        else:
            todo[name] = None if name == "expert" else policies[name]
    loaded = {n: _load_actor(env, p) for n, p in todo.items() if p is not None}
    # Actors of one architecture share one call, each on the episodes it would get alone: one
    # policy's 2000 episodes leave most of a GPU idle.
    groups = ([["expert"]] if "expert" in todo else []) + evaluate.by_architecture(loaded)
    for names in groups:
        t0 = time.perf_counter()
        if names == ["expert"]:
            runs = [evaluate.sweep(env, evaluate.expert_spec(env, config.expert.policy), conds,
                                   config.eval.episodes, seed=seed, log=_tagged("evaluate", log))]
        else:
            runs = evaluate.sweep_actors(env, [loaded[n] for n in names], conds,
                                         config.eval.episodes, seed=seed, log=_tagged("evaluate", log))
        seconds = time.perf_counter() - t0
        for name, (off, on) in zip(names, runs, strict=True):
            results[name] = {"noise_off": off, "noise_on": on, "seconds": seconds}
            if len(names) > 1:
                results[name]["evaluated_with"] = names  # one call: seconds is the group's
            log(f"[evaluate] {name}: noise off {off['success_rate']:.1%}, on {on['success_rate']:.1%} "
                f"({config.eval.episodes} episodes each, {seconds:.0f} s"
                + (f" for {len(names)} policies side by side)" if len(names) > 1 else ")"))
        _write_json(out, results)  # after each call, so a kill loses at most one
        for name in names:
            meta_path = todo[name] and todo[name][:-4] + ".json"  # the expert has no file
            if meta_path and os.path.exists(meta_path):
                with open(meta_path) as f:
                    meta = json.load(f)
                meta["evaluation"] = results[name]
                _write_json(meta_path, meta)
    return results


DISPLAY = {"expert": "Expert", "bc": "BC", "td3bc": "TD3BC", "iql": "IQL", "td3bc_ppo": "TD3BC+PPO",
           "iql_ppo": "IQL+PPO", "td3bc_ppo_warmup": "TD3BC+PPO, critic warm-up",
           "iql_ppo_warmup": "IQL+PPO, critic warm-up", "ppo_scratch": "PPO", "ppo_curriculum": "PPO CL",
           "amp_curriculum": "AMP CL"}  # CL: curriculum learning, the paper's names


def _figures(config, env, workdir, policies: dict[str, str], log) -> list[str]:
    """Figs. 7-9 and a video from one noisy expert docking; Fig. 6 from the PPO log; the
    robustness heat-map from one sweep of the best policy over start-box scale x noise."""
    fig_dir = os.path.join(workdir, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    written = []
    roll, args, what = _figure_flight(config, env)
    _, _, traj = progress.compiled(roll, args, what, _tagged("report", log),
                                   static_argnums=_FLIGHT_STATIC)(*args)
    traj = jax.device_get(traj)
    c = env.config
    written.append(report.fig7_noise(traj, 0, os.path.join(fig_dir, "fig7_noise.png"), dt=env.dt))
    written.append(report.fig8_force(traj, 0, os.path.join(fig_dir, "fig8_force.png"),
                                     f_target=c.force_target, dt=env.dt))
    written.append(report.fig9_alignment(traj, 0, os.path.join(fig_dir, "fig9_alignment.png"),
                                         success_depth=c.success_depth,
                                         success_lateral=c.success_lateral, dt=env.dt))
    if config.report.video:
        try:
            n = int(np.asarray(traj.valid[:, 0]).sum())
            written.append(render.render_episode(env, _qpos_from_obs(env, traj.clean_obs[:n, 0]),
                                                 os.path.join(fig_dir, "docking")))
        except render.RenderUnavailable as e:
            log(f"[report] no video: {e}")
    ppo_log = os.path.join(workdir, "ppo", "metrics.jsonl")
    if os.path.exists(ppo_log):
        with open(ppo_log) as f:
            recs = [json.loads(line) for line in f if line.strip()]
        steps = [r.get("env_steps", r.get("step")) for r in recs]
        reward = [r.get("reward_mean") for r in recs]
        entropy = [r.get("entropy") for r in recs]
        if all(v is not None for v in reward + entropy):
            written.append(report.fig6_finetune(steps, reward, entropy,
                                                os.path.join(fig_dir, "fig6_finetune.png")))
    curves = baseline_curves(workdir)
    if curves:
        written.append(report.fig5_curves(curves, os.path.join(fig_dir, "fig5_baselines.png")))
    best, spec = _heatmap_policy(config, env, policies)
    boxes, noises = list(config.report.box_scales), list(config.report.noise_scales)
    res = evaluate.sweep(env, spec, _heatmap_conditions(config), config.report.heatmap_episodes,
                         seed=config.seed + 2000, log=_tagged("report", log))
    grid = np.array([r["success_rate"] for r in res]).reshape(len(noises), len(boxes))
    written.append(report.robustness_heatmap(grid, [f"{b:g}" for b in boxes],
                                             [f"{n:g}" for n in noises],
                                             os.path.join(fig_dir, f"robustness_{best}.png")))
    return written


_FLIGHT_STATIC = (4, 5)  # rollout's steps and record


@functools.lru_cache(maxsize=2)
def _flight_roll(env):
    # One jitted function an env (as `_docking_env` hands out one env a config), so that the
    # program compiled ahead (evaluation_compile_job) is the one the report's call finds.
    return jax.jit(functools.partial(rollout.rollout, env, expert.policy),
                   static_argnums=_FLIGHT_STATIC)


def _figure_flight(config, env):
    """Figs. 7-9's flight: one noisy expert episode from the centre of B's start box,
    recorded; (jitted rollout, its arguments, what its compile lines call it)."""
    params = expert.make_params(config.expert.policy, env)
    centre = 0.5 * (np.asarray(env.config.b_start_low) + np.asarray(env.config.b_start_high))
    s = env.reset_to(jax.random.PRNGKey(config.seed), jax.numpy.asarray(centre), 1.0)
    batch = jax.tree.map(lambda x: x[None], s)
    carry = jax.tree.map(lambda x: x[None], expert.init_carry(params, s))
    steps = int(env.config.max_steps)
    return (_flight_roll(env), (params, carry, batch, jax.random.PRNGKey(0), steps, True),
            f"the figures' expert flight ({steps} steps, recorded)")


def _compile_flight(config, env) -> None:
    roll, args, what = _figure_flight(config, env)
    progress.compiled(roll, args, what, lambda _line: None, static_argnums=_FLIGHT_STATIC)


def _heatmap_policy(config, env, policies: dict[str, str]) -> tuple[str, evaluate.PolicySpec]:
    """The heat-map's policy: the fine-tune, else TD3BC, else IQL, else the expert."""
    best = next((n for n in ("td3bc_ppo", "td3bc", "iql") if n in policies
                 and os.path.exists(policies[n])), None)
    if best is None:
        return "expert", evaluate.expert_spec(env, config.expert.policy)
    return best, evaluate.actor_spec(*_load_actor(env, policies[best]))


def _heatmap_conditions(config) -> list[evaluate.Condition]:
    """The heat-map's cells, noise scale by start-box scale."""
    return [evaluate.condition(nz, bx) for nz in config.report.noise_scales
            for bx in config.report.box_scales]


def evaluation_compile_job(seeds: list[Seed], env, stages: list[str]):
    """A job that compiles the programs the evaluate stage, the report's heat-map and its
    robustness suite will fly, for the pipeline to run during the baselines stage, whose host
    idles (None when nothing is left to fly). The baselines' policies are not trained yet:
    a fresh actor of their config stands in for each, of the shapes its export will have."""
    s, c = seeds[0], seeds[0].config
    names = [*c.offline.algos, *finetune_runs(c), *c.baselines.runs]
    paths = {n: os.path.join(s.workdir, "policies", f"{n}.npz") for n in names}
    actors = {n: _load_actor(env, p) for n, p in paths.items() if os.path.exists(p)}
    stand_in = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), networks.actor_shapes(
        c.baselines.ppo.actor_hidden_sizes, env.observation_size, env.action_size))
    normalizer = data.read_normalizer(s.dataset)  # what a fresh baseline's export holds
    for n in c.baselines.runs:
        actors.setdefault(n, (stand_in, normalizer))
    expert_spec = evaluate.expert_spec(env, c.expert.policy)
    jobs = []
    if "evaluate" in stages:
        done = _evaluated(s.workdir)
        left = {n: a for n, a in actors.items() if n not in done}
        if "expert" not in done:
            jobs.append(functools.partial(evaluate.compile_sweep, env, expert_spec,
                                          _eval_conditions(), c.eval.episodes))
        jobs += [functools.partial(evaluate.compile_sweep_actors, env, [left[n] for n in g],
                                   _eval_conditions(), c.eval.episodes)
                 for g in evaluate.by_architecture(left)]
    if "report" in stages and c.report.figures and not os.path.exists(
            os.path.join(s.workdir, "figures", "fig9_alignment.png")):
        jobs.append(functools.partial(_compile_flight, c, env))
        jobs.append(functools.partial(evaluate.compile_sweep, env, _heatmap_policy(c, env, paths)[1],
                                      _heatmap_conditions(c), c.report.heatmap_episodes))
    if "report" in stages and c.report.robust_episodes > 0 and not os.path.exists(
            os.path.join(s.workdir, "robustness.md")):
        jobs.append(functools.partial(robustness.compile, env, {"expert": expert_spec}, actors,
                                      c.report.robust_episodes))
    return functools.partial(_run_all, jobs) if jobs else None


def _run_all(jobs) -> None:
    for job in jobs:
        job()


def baseline_curves(workdir: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Fig. 5's data: episode return against env steps of each baseline run, a curriculum's
    two stages joined end to end on one step axis."""
    curves = {}
    for name in BASELINES:
        steps, returns, offset = [], [], 0
        for sub in ((), ("stage1",), ("stage2",)):
            path = os.path.join(workdir, "baselines", name, *sub, "metrics.jsonl")
            if not os.path.exists(path):
                continue
            with open(path) as f:
                recs = [json.loads(line) for line in f if line.strip()]
            for r in recs:
                if r.get("episode_return") is not None:
                    steps.append(offset + r["env_steps"])
                    returns.append(r["episode_return"])
            offset += recs[-1]["env_steps"] if recs else 0
        if steps:
            curves[DISPLAY[name]] = (np.asarray(steps), np.asarray(returns))
    return curves


def _qpos_from_obs(env, clean_obs: np.ndarray) -> np.ndarray:
    """qpos (T, 14) of both free joints, rebuilt from clean observations for rendering."""
    c = env.config
    a_t = np.asarray(c.a_target)
    b_t = a_t - np.array([0.0, c.docked_offset, 0.0])
    out = np.zeros((len(clean_obs), 14))
    for t, o in enumerate(np.asarray(clean_obs, np.float64)):
        for base, q0, target in ((0, 0, a_t), (24, 7, b_t)):
            out[t, q0:q0 + 3] = o[base:base + 3] + target
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, o[base + 6:base + 15])
            out[t, q0 + 3:q0 + 7] = quat
    return out


def _table4_rows(results: dict) -> list[dict]:
    return [report.table4_row(ALGO_TYPE.get(name, "?"), DISPLAY.get(name, name), res[key], noise)
            for name, res in results.items()
            for key, noise in (("noise_off", False), ("noise_on", True))]


def stage_report_seeds(seeds: list[Seed], workdir: str, log) -> tuple[str, dict]:
    """Table 4 across the seeds, from each seed's eval.json: WORKDIR/table4.md and .csv, and
    the spread over seeds beside them (table4_seeds.png). Returns the table's path and, by
    row, the mean success over the seeds and each seed's."""
    per_seed = []
    for s in seeds:
        results = s.results
        if results is None:
            with open(os.path.join(s.workdir, "eval.json")) as f:
                results = json.load(f)
        per_seed.append(_table4_rows(results))
    rows = report.across_seeds(per_seed)
    md, _ = report.write_table4_seeds(rows, os.path.join(workdir, "table4.md"),
                                      os.path.join(workdir, "table4.csv"))
    figure = report.seed_spread(rows, os.path.join(workdir, "table4_seeds.png"))
    with open(md) as f:
        log(f.read())
    log(f"[report] Table 4 over {len(seeds)} seeds: {md}, spread {figure}")
    summary: dict[str, dict] = {}
    for r in rows:
        key = "noise_on" if r["noise"] else "noise_off"
        summary.setdefault(r["algorithm"], {})[key] = {
            "success_rate": r["success_rate"], "ci_low": r["ci_low"], "ci_high": r["ci_high"],
            "per_seed": r["success_per_seed"]}
    return md, summary


def stage_report(config, env, workdir, results: dict, policies: dict[str, str], log,
                 extras: bool = True) -> str:
    """Table 4, and with `extras` the figures, the robustness suite and the sim-to-sim check."""
    rows = _table4_rows(results)
    md, _ = report.write_table4(rows, os.path.join(workdir, "table4.md"),
                                os.path.join(workdir, "table4.csv"))
    with open(md) as f:
        log(f.read())
    if not extras:
        log("[report] figures, robustness suite and sim-to-sim check: seed 0's "
            "(--config.report.every_seed=True makes them for each seed)")
        return md
    if config.report.figures and os.path.exists(os.path.join(workdir, "figures", "fig9_alignment.png")):
        log("[report] figures found: skipped (delete WORKDIR/figures to redraw)")
    elif config.report.figures:
        for path in _figures(config, env, workdir, policies, log):
            log(f"[report] wrote {path}")
    ft = next(iter(finetune_runs(config)))  # the fine-tuned policy: the one a user takes out
    check = None
    if config.report.get("deploy", True) and ft in results and os.path.exists(policies.get(ft, "")):
        # The C engine's flights run on the host's cores while the suite's run on the device.
        # stage_evaluate's seed: the C engine replays the starts of MJX's noisy figure.
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sim2sim")
        check = pool.submit(sim2sim.report_check, workdir, ft, policies[ft], env.config,
                            results[ft]["noise_on"], config.seed + 1000, log)
        pool.shutdown(wait=False)
    if config.report.robust_episodes > 0:
        stage_robustness(config, env, workdir, policies, log)
    if check is not None:
        check.result()
    return md


def stage_robustness(config, env, workdir, policies: dict[str, str], log) -> str:
    """The robustness suite (`evaluate.ROBUST_SUITE`) for the expert and every policy, from the
    same starts: WORKDIR/robustness.md, .csv and .png; skipped when the table is there."""
    out = os.path.join(workdir, "robustness.md")
    if os.path.exists(out):
        log(f"[report] {out} found: robustness suite skipped")
        return out
    actors = {n: load_policy(p, obs_dim=env.observation_size, act_dim=env.action_size)[:2]
              for n, p in policies.items() if os.path.exists(p)}
    t0 = time.perf_counter()
    results = robustness.run(env, {"expert": evaluate.expert_spec(env, config.expert.policy)}, actors,
                             config.report.robust_episodes, seed=config.seed + 1000,
                             log=_tagged("report", log))
    n_cond = len(next(iter(results.values())))
    log(f"[report] robustness suite flown: {len(results)} policies x {n_cond} conditions x "
        f"{config.report.robust_episodes} episodes in {time.perf_counter() - t0:.1f} s, "
        "compiles included")
    paths = robustness.write(results, workdir)
    with open(paths[0]) as f:
        log(f.read())
    log(f"[report] robustness suite: {', '.join(paths)}")
    return out


@functools.lru_cache(maxsize=2)
def _docking_env(env_json: str):
    # Jitted programs take the env as a static argument, hashed by identity: a run started
    # again in the same process (a notebook, a test killing and resuming one) gets the same
    # env object back for the same env config, so it reuses what the first run compiled.
    return DockingEnv(ml_collections.ConfigDict(json.loads(env_json)))


def _open_seeds(config, workdir: str) -> list[Seed]:
    """Each training seed's part of the run, its folder made and its config written, with the
    policies earlier runs exported there (the stages add what they make)."""
    seeds = []
    for i, (c, w) in enumerate(seed_configs(config, workdir)):
        os.makedirs(w, exist_ok=True)
        if w != workdir:
            _write_json(os.path.join(w, "config.json"), c.to_dict())
        policies = {a: os.path.join(w, "policies", f"{a}.npz") for a in c.offline.algos}
        for name in (*finetune_runs(c), *c.baselines.runs):
            path = os.path.join(w, "policies", f"{name}.npz")
            if os.path.exists(path):
                policies[name] = path
        seeds.append(Seed(i, c, w, dataset=dataset_path(c, w), policies=policies))
    return seeds


def _record_stage(workdir: str, timings: dict | None, stage: str, seconds: float,
                  **extra) -> None:
    # After each stage, not only at the end: a run killed later still says what each
    # finished stage cost. timings.jsonl keeps every invocation's, as a resumed run
    # rewrites timings.json with its own (near zero for the stages it skips).
    if timings is not None:
        timings[stage] = timings.get(stage, 0.0) + seconds
        _write_json(os.path.join(workdir, "timings.json"), timings)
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


def _run_seed_stage(stage: str, seed: Seed, env, log, compiling: dict, later: list) -> None:
    """One seed's share of a stage the seeds take one by one."""
    c, w = seed.config, seed.workdir
    if stage == "expert":
        seed.dataset = stage_expert(c, env, w, log)
    elif stage == "offline":
        seed.policies.update(stage_offline(c, env, w, seed.dataset, log, compiling, later=later))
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
    """A stage over every seed: the fine-tune and the baselines as one program for all,
    the others seed by seed; returns its seconds. Each seed's time goes to its own timings,
    and with several seeds a line a seed to WORKDIR `top`'s timings.jsonl, as each seed's
    part ends (what `resume_point` reads)."""
    many, t_stage = len(seeds) > 1, time.perf_counter()
    _make_room_for_programs(compiling, log)

    def record(s: Seed, t: dict, seconds: float) -> None:
        _record_stage(s.workdir, t, stage, seconds)
        if many:
            _record_stage(top, None, stage, seconds, seed=s.index)

    _compile_next_stage(stage, seeds, env, stages, compiling, log)
    if stage == "baselines" and "baselines" in compiling:
        _wait_for_compile(compiling["baselines"], log, "baselines", during="fine-tune")
    if stage in ("evaluate", "report") and "evaluate" in compiling:
        _wait_for_compile(compiling.pop("evaluate"), log, "evaluate",
                          "evaluation programs (the report's too)", during="baselines")
    if stage in BATCHED_STAGES:
        if stage == "finetune":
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
        t0, slog = time.perf_counter(), s.log(log, many)
        # The fine-tune's program compiles while the last seed's learners train.
        job = (finetune_compile_job(seeds, env) if stage == "offline" and s is seeds[-1]
               and "finetune" in stages else None)
        _run_seed_stage(stage, s, env, slog, compiling, [("finetune", job)] if job else [])
        seconds = time.perf_counter() - t0
        slog(f"[pipeline] {stage}: {seconds:.1f} s")
        record(s, t, seconds)
    return time.perf_counter() - t_stage


def _compile_next_stage(stage: str, seeds: list[Seed], env, stages: list[str],
                        compiling: dict, log) -> None:
    """As the fine-tune starts, the baselines' program is queued to compile beside it; as the
    baselines start, the evaluate stage's and the report's programs (the offline stage queues
    its learners' and the fine-tune's itself)."""
    job = None
    if stage == "finetune" and "baselines" in stages:
        name, what, job = "baselines", "the baselines' chunk program", baselines_compile_job(seeds, env)
    if stage == "baselines" and ("evaluate" in stages or "report" in stages):
        name, what = "evaluate", "the evaluate stage's and the report's evaluation programs"
        job = evaluation_compile_job(seeds, env, stages)
    if job is not None:
        log(f"[pipeline] compiling {what} in the background while the {stage} stage trains")
        _queue_ahead(compiling, name, job)


def run(config: ml_collections.ConfigDict, workdir: str, log=print) -> dict:
    """Run the configured stages in order, stage by stage over the training seeds; returns
    what each produced (with several seeds, each seed's under "seeds")."""
    validate(config)
    stages = parse_stages(config.stages)
    os.makedirs(workdir, exist_ok=True)
    _write_json(os.path.join(workdir, "config.json"), config.to_dict())
    env = _docking_env(json.dumps(config.env.to_dict(), sort_keys=True))
    seeds = _open_seeds(config, workdir)
    many = len(seeds) > 1
    if many:
        _log_resume_point(workdir, stages, len(seeds), log)
    timings = [{} for _ in seeds]
    compiling: dict[str, concurrent.futures.Future] = {}  # programs compiled ahead, by stage
    total: dict[str, float] = {}
    for stage in stages:
        seconds = _run_stage(stage, seeds, env, stages, log, compiling, timings, workdir)
        if many:
            log(f"[pipeline] {stage}: {seconds:.1f} s over {len(seeds)} seeds")
            total[stage] = seconds
            _write_json(os.path.join(workdir, "timings.json"), total)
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
