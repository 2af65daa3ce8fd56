"""The run's checks: the config's own fields before anything compiles (`validate`, the env
and the learners check theirs), a found dataset's rewards against the config's, and the
warning for an expert that rarely docks."""

from __future__ import annotations

import math

import ml_collections

from dockjax import evaluate, expert
from dockjax.agents import ppo
from dockjax.pipeline.plan import BASELINE_SPECS, BASELINES, OFFLINE_ALGOS, STAGES, predock_rounds
from dockjax.sim import config as env_config
from dockjax.training.config import check_matmul_precision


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


# The env fields that decide the rewards a dataset stores, which the learners train on.
REWARD_FIELDS = ("alpha_rot", "alpha_pos", "alpha_guide", "alpha_force", "guide_r_max",
                 "guide_r_min", "force_target", "fail_penalty", "force_error_cap", "success_bonus")


def check_dataset_rewards(out: str, meta: dict, env_config) -> None:
    saved = meta.get("dockjax", {}).get("env_config") or {}
    diff = [k for k in REWARD_FIELDS if saved.get(k) != env_config.get(k)]
    if diff:
        raise ValueError(
            f"{out} holds rewards of another reward config ({', '.join(diff)}: "
            f"{[saved.get(k) for k in diff]} there, {[env_config.get(k) for k in diff]} here); "
            "remove it or set config.expert.dataset_dir to another folder")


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
