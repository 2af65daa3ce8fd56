"""A run's records: one JSON line per chunk in metrics.jsonl, and each scalar to TensorBoard
when a writer imports."""

from __future__ import annotations

import json
import math
import os

from dockjax.errors import InputError


def open_tensorboard(logdir: str):
    """TensorBoard is optional: use whichever writer imports, else log JSON lines only."""
    try:
        from tensorboardX import SummaryWriter

        w = SummaryWriter(logdir)
        return lambda tag, v, step: w.add_scalar(tag, v, step), w.close
    except Exception:
        pass
    try:
        from flax.metrics import tensorboard

        w = tensorboard.SummaryWriter(logdir)
        return lambda tag, v, step: w.scalar(tag, v, step), w.close
    except Exception:
        return None, None


def json_value(v):
    v = float(v)
    return v if math.isfinite(v) else None


def truncate_metrics(path: str, step: int) -> None:
    """Drop records a killed run wrote after its last checkpoint; they will be recomputed. A
    last line cut short (the kill came while it was written) goes too, or gets its line end
    back; a broken line before it is not a kill's and stops the run, naming the file and line."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        text = f.read()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    kept = []
    for i, ln in enumerate(lines):
        try:
            record = json.loads(ln)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise InputError(f"{path}, line {i + 1}: not a JSON record; remove that line (the "
                             "run's other records stay)") from None
        if record.get("step", 0) <= step:
            kept.append(ln + "\n")
    if len(kept) != len(lines) or (text and not text.endswith("\n")):
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(kept)
        os.replace(tmp, path)


def write_record(metrics_path: str, scalar, prefix: str, record: dict) -> None:
    """One JSON line, and each scalar to TensorBoard when a writer is open."""
    with open(metrics_path, "a") as f:
        f.write(json.dumps(record) + "\n")
    if scalar is not None:
        for k, v in record.items():
            if k != "step" and v is not None:
                scalar(f"{prefix}/{k}", v, record["step"])
