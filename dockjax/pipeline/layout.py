"""The workdir: each training seed's config and folder (`Seed`, `seed_configs`), where the
dataset lies, and how the stages write their JSON files (atomically, with the commit)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
from typing import Any

import ml_collections

from dockjax import data
from dockjax.pipeline.plan import finetune_runs


def commit() -> str:
    """The git commit of this code, which each policy's JSON records ("unknown" outside a
    checkout)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(__file__), check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_json(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    os.replace(tmp, path)  # a kill never leaves a half-written marker


def dataset_path(config, workdir: str) -> str:
    """WORKDIR/dataset, unless config.expert.dataset_dir puts the (large) dataset elsewhere."""
    return config.expert.dataset_dir or os.path.join(workdir, "dataset")


def dataset_stats(dataset_dir: str, table=None) -> dict:
    """The dataset's statistics (`data.read_stats`): those the expert stage sealed its
    `table` with, while the files may still be being written, else the files'."""
    if table is not None and table.stats is not None:
        return table.stats
    data.read_metadata(dataset_dir)  # written last: a dataset without it is unfinished or cut
    return data.read_stats(dataset_dir)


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
    # The expert stage's episodes on the device, for the offline stage (`offline.offline_table`).
    table: Any = None
    # Its AMP runs' expert pairs, taken on the device from `table` (`online.amp_pairs_from_table`).
    amp_pairs: Any = None
    # The dataset's writer while its files are still being written (`offline.stage_expert`).
    writer: Any = None

    def dataset_stats(self) -> dict:
        return dataset_stats(self.dataset, self.table)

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


def open_seeds(config, workdir: str) -> list[Seed]:
    """Each training seed's part of the run, its folder made and its config written, with the
    policies earlier runs exported there (the stages add what they make)."""
    seeds = []
    for i, (c, w) in enumerate(seed_configs(config, workdir)):
        os.makedirs(w, exist_ok=True)
        if w != workdir:
            write_json(os.path.join(w, "config.json"), c.to_dict())
        policies = {a: os.path.join(w, "policies", f"{a}.npz") for a in c.offline.algos}
        for name in (*finetune_runs(c), *c.baselines.runs):
            path = os.path.join(w, "policies", f"{name}.npz")
            if os.path.exists(path):
                policies[name] = path
        seeds.append(Seed(i, c, w, dataset=dataset_path(c, w), policies=policies))
    return seeds
