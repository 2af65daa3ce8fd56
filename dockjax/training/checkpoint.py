"""Orbax checkpoints of a learner's whole state with its normaliser, config and seed, and a
strict check on resume: a checkpoint that does not match the run is refused, naming what
differs, before anything is built or compiled."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from dockjax.normalization import Normalizer

CHECKPOINT_FORMAT = 1


def _key_name(k) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def flatten_with_names(tree) -> dict[str, object]:
    """Pytree -> {'a/b/c': leaf}; the names identify leaves in error messages and on disk."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {"/".join(_key_name(k) for k in path): leaf for path, leaf in leaves}


def _config_json(config) -> dict:
    return json.loads(json.dumps(config.to_dict()))


def _flat_dict(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _diff_config(saved: dict, current: dict) -> list[str]:
    a, b = _flat_dict(saved), _flat_dict(current)
    msgs = []
    for k in sorted(set(a) | set(b)):
        if k not in a:
            msgs.append(f"config field {k!r} not in checkpoint (current {b[k]!r})")
        elif k not in b:
            msgs.append(f"config field {k!r} missing from current config (checkpoint {a[k]!r})")
        elif a[k] != b[k]:
            msgs.append(f"config field {k!r}: checkpoint {a[k]!r} != current {b[k]!r}")
    return msgs


def _array_tree(state, normalizer: Normalizer) -> dict[str, np.ndarray]:
    named = flatten_with_names({"state": state, "normalizer": normalizer})
    return {k: np.asarray(v) for k, v in named.items()}


def checkpoint_manager(workdir: str, max_to_keep: int = 3) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.join(os.path.abspath(workdir), "checkpoints"),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        item_names=("arrays", "meta"),
    )


def save_checkpoint(mngr, algo: str, config, state, normalizer: Normalizer, seed: int) -> int:
    step = int(state.step)
    arrays = _array_tree(state, normalizer)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "algo": algo,
        "seed": int(seed),
        "step": step,
        "config": _config_json(config),
        "normalizer_eps": float(normalizer.eps),
        "leaves": {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()},
    }
    mngr.save(
        step,
        args=ocp.args.Composite(arrays=ocp.args.StandardSave(arrays), meta=ocp.args.JsonSave(meta)),
    )
    return step


def _meta_problems(meta: dict, algo: str, config, normalizer: Normalizer, seed: int) -> list[str]:
    problems = []
    if meta.get("format") != CHECKPOINT_FORMAT:
        problems.append(f"format: checkpoint {meta.get('format')!r} != {CHECKPOINT_FORMAT}")
    if meta.get("algo") != algo:
        problems.append(f"algo: checkpoint {meta.get('algo')!r} != current {algo!r}")
    if meta.get("seed") != int(seed):
        problems.append(f"seed: checkpoint {meta.get('seed')!r} != current {int(seed)!r}")
    problems += _diff_config(meta.get("config", {}), _config_json(config))
    if meta.get("normalizer_eps") != float(normalizer.eps):
        problems.append(
            f"normalizer.eps: checkpoint {meta.get('normalizer_eps')!r} != current "
            f"{normalizer.eps!r}"
        )
    return problems


def _mismatch(mngr, step, problems):
    return ValueError(
        f"checkpoint at step {step} in {mngr.directory} does not match this run: "
        + "; ".join(problems)
    )


def _read_meta(mngr, step):
    return mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta


def check_checkpoint(mngr, algo: str, config, normalizer: Normalizer, seed: int, step=None):
    """Cheap pre-flight check (no arrays read): algorithm, seed, config fields, normaliser eps."""
    step = mngr.latest_step() if step is None else step
    problems = _meta_problems(_read_meta(mngr, step), algo, config, normalizer, seed)
    if problems:
        raise _mismatch(mngr, step, problems)


def restore_checkpoint(
    mngr, algo: str, config, template_state, normalizer: Normalizer, seed: int, step=None
):
    """Restore into the structure of `template_state`, refusing anything that does not match
    the current run: algorithm, seed, config fields, leaf shapes/dtypes, normaliser."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {mngr.directory}")
    meta = _read_meta(mngr, step)
    problems = _meta_problems(meta, algo, config, normalizer, seed)
    template = _array_tree(template_state, normalizer)
    saved_leaves = meta.get("leaves", {})
    for k in sorted(set(template) | set(saved_leaves)):
        if k not in saved_leaves:
            problems.append(f"leaf {k!r} missing from checkpoint")
        elif k not in template:
            problems.append(f"checkpoint leaf {k!r} not in current state")
        else:
            shape, dtype = saved_leaves[k]
            cur = template[k]
            if tuple(shape) != cur.shape or dtype != str(cur.dtype):
                problems.append(
                    f"leaf {k!r}: checkpoint shape {tuple(shape)} {dtype} != current "
                    f"{cur.shape} {cur.dtype}"
                )
    if problems:
        raise _mismatch(mngr, step, problems)

    arrays = mngr.restore(
        step, args=ocp.args.Composite(arrays=ocp.args.StandardRestore(template))
    ).arrays
    for k in template:
        if k.startswith("normalizer/") and not np.array_equal(arrays[k], template[k]):
            raise ValueError(
                f"checkpoint at step {step}: {k.replace('/', '.')} differs from the current "
                "normaliser (the data or its statistics changed)"
            )
    names = list(flatten_with_names(template_state))
    treedef = jax.tree_util.tree_structure(template_state)
    leaves = [jnp.asarray(arrays[f"state/{k}"]) for k in names]
    return jax.tree_util.tree_unflatten(treedef, leaves)
