"""dockjax's main job.

    python train.py [--config=configs/pipeline.py] [--workdir=runs/NAME] [--config.FIELD=VALUE]
                    [--debug]

Without --config it picks the config for the machine and says which in its first line:
configs/pipeline.py (the paper's scale) where JAX sees a GPU, configs/quick.py (a few
minutes; plumbing, not results) on a CPU, where the paper's scale takes days; give
--config=configs/pipeline.py to run that anyway. Runs the stages of `dockjax.pipeline`
(expert data -> offline learners -> fine-tune -> baselines -> evaluation -> report) into the
workdir; each stage is skipped when its output is already there, so a killed run started
again with the same --workdir resumes. Pick stages with --config.stages=expert,offline,...

A mistake in the input (a field or value, a corrupt dataset or policy file) stops the job
with a line naming it and what to do, exit code 2; --debug shows the traceback as well.
"""

from __future__ import annotations

import datetime
import difflib
import importlib.util
import json
import os
import re
import sys
import time

import dockjax  # noqa: F401  (first: it quiets the logs of what it imports, jax included)
from dockjax import errors
from dockjax.errors import InputError

ROOT = os.path.dirname(os.path.abspath(__file__))
PAPER_CONFIG = os.path.join("configs", "pipeline.py")
CPU_CONFIG = os.path.join("configs", "quick.py")
PROG = "train.py"


def _given_config(argv: list[str]) -> str | None:
    for i, a in enumerate(argv):
        if a.startswith("--config="):
            return a.split("=", 1)[1]
        if a == "--config" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def choose_config(argv: list[str]) -> tuple[list[str], str]:
    """argv with --config set for this machine unless it has one, and the line that says
    which config runs and why."""
    given = _given_config(argv)
    if given is not None:
        return argv, f"dockjax: config {given} (given with --config)"
    import jax

    backend = jax.default_backend()
    if backend == "cpu":
        path = CPU_CONFIG
        line = (f"dockjax: config {CPU_CONFIG}, as JAX sees no GPU: a few minutes on a CPU, "
                f"plumbing not results (--config={PAPER_CONFIG} runs the paper's scale, days here)")
    else:
        path = PAPER_CONFIG
        line = (f"dockjax: config {PAPER_CONFIG}, the paper's scale, as JAX sees a "
                f"{backend.upper()} ({jax.devices()[0].device_kind})")
    return [argv[0], f"--config={os.path.join(ROOT, path)}", *argv[1:]], line


def load_config(path: str):
    """The ConfigDict of the config file at `path` (its get_config())."""
    if not os.path.isfile(path):
        raise InputError(f"--config={path}: no such file; give a config file such as "
                         f"{PAPER_CONFIG} or {CPU_CONFIG}")
    if ROOT not in sys.path:  # the configs import each other as the package `configs`
        sys.path.insert(0, ROOT)
    spec = importlib.util.spec_from_file_location("dockjax_run_config", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise InputError(f"--config={path}: has no get_config(); give a config file such as {PAPER_CONFIG}")
    return module.get_config()


def check_override_names(config, argv: list[str]) -> None:
    """Each --config.A.B=V names a field of the config, or an InputError says which part does
    not and what it may have meant."""
    import ml_collections

    for arg in argv[1:]:
        m = re.match(r"--(?:no)?config\.([^=]+)", arg)
        if not m:
            continue
        node, path = config, "config"
        for part in m.group(1).split("."):
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                known = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
                close = difflib.get_close_matches(part, known, n=1)
                hint = (f"did you mean --{path}.{close[0]}?" if close else
                        f"its fields: {', '.join(known)}" if known else f"{path} has no fields")
                raise InputError(f"--config.{m.group(1)}: {path} has no field {part!r}; {hint}")
            node, path = node[part], f"{path}.{part}"


def _field(config, path: str):
    """The value at a dotted path of the config ('offline.td3bc.alpha'); None where the path
    leads nowhere."""
    node = config
    for part in path.split("."):
        node = node.get(part) if hasattr(node, "get") else None
    return node


def split_none_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """--config.A.B=none (any case) sets a field to None, which absl cannot parse for a typed
    field (e.g. --config.offline.td3bc.critic.input_clip=none: the clip off). Returns the other
    arguments and the dotted paths set to None."""
    rest, paths = [], []
    for arg in argv:
        m = re.fullmatch(r"--config\.([\w.]+)=(?i:none)", arg)
        if m:
            paths.append(m.group(1))
        else:
            rest.append(arg)
    return rest, paths


def bare_tuple_overrides(config, argv: list[str]) -> list[str]:
    """--config.A.B=x,y for a tuple field as if written --config.A.B=('x','y') (or (1,2) for
    numbers): absl would read the bare list as one string."""
    out = []
    for arg in argv:
        m = re.fullmatch(r"(--config\.([\w.]+))=([^\s()\[\]'\"]+)", arg)
        if m and isinstance(_field(config, m.group(2)), tuple | list) and m.group(3).lower() != "none":
            items = [v for v in m.group(3).split(",") if v]
            numbers = all(re.fullmatch(r"[-+]?[\d.]+(e[-+]?\d+)?", v) for v in items)
            arg = f"{m.group(1)}=({','.join(v if numbers else repr(v) for v in items)},)"
        out.append(arg)
    return out


def parse(argv: list[str]):
    """(config, workdir, debug) from the command line; InputError for what the user can fix."""
    from absl import flags
    from ml_collections import config_flags

    config = load_config(_given_config(argv))
    check_override_names(config, argv)
    argv, none_paths = split_none_overrides(bare_tuple_overrides(config, argv))
    fv = flags.FlagValues()
    flag = config_flags.DEFINE_config_file(
        "config", None, "Path to an ml_collections config file; fields can be overridden by "
        "--config.FIELD=VALUE.", flag_values=fv, lock_config=True, sys_argv=argv)
    flags.DEFINE_string("workdir", None, "Run folder (default: runs/<date-time>).", flag_values=fv)
    flags.DEFINE_bool("debug", False, "Show the traceback of an input error too.", flag_values=fv)
    try:
        fv(argv)
    except flags.Error as e:
        m = re.search(r"--(config\.[\w.]+)=", str(e))
        hint = ""
        if m:
            node = _field(config, m.group(1)[len("config."):])
            hint = f"; config.{m.group(1)[7:]} takes a value of type {type(node).__name__} (now {node!r})"
        raise InputError(f"{e}{hint}") from None
    config = flag.value
    for path in none_paths:
        parent, _, leaf = path.rpartition(".")
        (_field(config, parent) if parent else config)[leaf] = None
    return config, fv.workdir, fv.debug


def validate(config) -> None:
    from dockjax import pipeline

    try:
        pipeline.validate(config)  # bad fields fail here, before anything compiles
    except ValueError as e:
        msg = str(e)
        m = re.match(r"(config\.[\w.]+)", msg)
        raise InputError(f"{msg} (set it with --{m.group(1)}=...)" if m else msg) from None


def remedy(e: BaseException, config, workdir: str | None) -> str:
    """The message of an input error that met a run, with what to delete to make it anew."""
    from dockjax import data, pipeline, policy

    if isinstance(e, data.DatasetError) and config is not None and workdir:
        wheres = [pipeline.dataset_path(c, w) for c, w in pipeline.seed_configs(config, workdir)]
        # A seed's own dataset where the message names a file of it; every seed's otherwise.
        named = os.path.abspath(str(e).split(": ")[0])  # a DatasetError starts with its file
        mine = [w for w in wheres if (named + os.sep).startswith(os.path.abspath(w) + os.sep)]
        where = mine[0] if mine else " and ".join(wheres)
        return f"{e}\n  delete {where} and run again: the expert stage writes the dataset anew"
    if isinstance(e, policy.PolicyFileError):
        stage = pipeline.stage_exporting(os.path.basename(e.path)[:-4])
        if stage:
            return f"{e}\n  delete {e.path} and run again: the {stage} stage exports it anew"
    return str(e)


def run(config, workdir: str, device: str) -> None:
    from dockjax import pipeline

    print(f"dockjax: backend {device}, workdir {workdir}, stages {config.stages}", flush=True)
    t0 = time.time()
    out = pipeline.run(config, workdir, log=lambda m: print(m, flush=True))
    summary = {"workdir": workdir, "device": device, "seconds": round(time.time() - t0, 1),
               "stage_seconds": {k: round(v, 1) for k, v in out["timings"].items()}}
    if out.get("results"):
        summary["success"] = {name: {"noise_off": r["noise_off"]["success_rate"],
                                     "noise_on": r["noise_on"]["success_rate"]}
                              for name, r in out["results"].items()}
    with open(os.path.join(workdir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print("summary:", json.dumps(summary, indent=2))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    if any(a in ("-h", "--help", "--helpshort", "--helpfull") for a in argv[1:]):
        print(__doc__)
        return 0
    config = workdir = None

    def job(argv):
        nonlocal config, workdir
        argv, first_line = choose_config(argv)
        print(first_line, flush=True)
        config, workdir, _ = parse(argv)
        validate(config)
        import jax
        from absl import logging

        logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
        workdir = workdir or os.path.join("runs", datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
        run(config, workdir, f"{jax.default_backend()} ({jax.devices()[0].device_kind})")
        return 0

    return errors.run_main(PROG, job, argv, remedy=lambda e: remedy(e, config, workdir))


if __name__ == "__main__":
    sys.exit(main())
