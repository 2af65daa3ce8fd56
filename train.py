"""dockjax's main job.

    python train.py [--config=configs/pipeline.py] [--workdir=runs/NAME] [--config.FIELD=VALUE]

Runs the stages of `dockjax.pipeline` (expert data -> offline learners -> evaluation ->
report) into the workdir; each stage is skipped when its output is already there, so a
killed run started again with the same --workdir resumes. Pick stages with
--config.stages=expert,offline,...
"""

from __future__ import annotations

import datetime
import json
import os
import time

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", "pipeline.py"),
    "Path to an ml_collections config file; fields can be overridden by --config.FIELD=VALUE.",
    lock_config=True,
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run folder (default: runs/<date-time>).")


def main(argv) -> None:
    del argv
    logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
    config = _CONFIG.value
    from dockjax import pipeline

    try:
        pipeline.validate(config)  # bad fields fail here, before anything compiles
    except ValueError as e:  # a bad value is the user's to fix: the message, not a traceback
        raise app.UsageError(str(e)) from None
    import jax

    workdir = _WORKDIR.value or os.path.join(
        "runs", datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    )
    backend = jax.default_backend()
    device = jax.devices()[0].device_kind
    print(f"dockjax: backend {backend} ({device}), workdir {workdir}, stages {config.stages}")
    if backend == "cpu":
        print("  no GPU found: running on the CPU, which is slow; configs/quick.py is sized for it")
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


if __name__ == "__main__":
    app.run(main)
