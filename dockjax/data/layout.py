"""The offline dataset on disk: Minari's HDF5 layout, plus dockjax's statistics (SPEC §7).

Layout of a dataset directory `path` (what `minari.load_dataset(dataset_id)` expects at
`$MINARI_DATASETS_PATH/<dataset_id>`):

    path/data/metadata.json       Minari metadata (spaces serialised by minari itself)
    path/data/main_data.hdf5      one group `episode_{i}` per episode
    path/dockjax_stats.npz        eq. (9) statistics, episode seeds/lengths and content checksums

Each episode group holds `observations/{noisy,clean}` (L+1 rows: the L observations the
policy acted on, then the final next observation), `actions`, `rewards`, `terminations`,
`truncations` (L rows) and `infos/*` (L rows, row t describes the outcome of step t, so it
lines up with `rewards`; Minari's own collector would prepend a reset row, which a scanned
rollout does not record). An episode still running when the rollout buffer ended is stored
as truncated at its last step (the time limit of the buffer), so learners bootstrap there.
Every array is one chunk, byte-shuffled and deflated; its sha256 in the statistics file
catches corruption on load.

`metadata.json` is written last: a dataset whose writer died part-way has none and is
refused on load instead of being read as a shorter dataset.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

import numpy as np

from dockjax.errors import InputError
from dockjax.rollout import REWARD_TERMS

OBS_KEYS = ("clean", "noisy")  # sorted, the order gymnasium's Dict space keeps them in
DATA_DIR = "data"
MAIN_FILE = "main_data.hdf5"
METADATA_FILE = "metadata.json"
STATS_FILE = "dockjax_stats.npz"
PARTIAL_FILE = "writer_state.partial.json"  # a resumable, unfinished dataset (removed on close)
FORMAT_VERSION = 1
# (name in `infos`, Trajectory field or reward term, dtype); a trailing dim comes from the data.
INFO_FIELDS = tuple((t, t, np.float32) for t in REWARD_TERMS) + (
    ("success", "success", np.bool_),
    ("failure", "failure", np.int32),
    ("depth", "depth", np.float32),
    ("lateral", "lateral", np.float32),
    ("contact_wrench", "contact_wrench", np.float32),
)
CORE_KEYS = ("observations/clean", "observations/noisy", "actions", "rewards", "terminations",
             "truncations")


class DatasetError(InputError):
    """A dataset on disk is missing, corrupt, or not what the caller expects."""


def hash_arrays(arrays: Iterable[tuple[str, np.ndarray]]) -> str:
    """sha256 over (name, dtype, shape, bytes) so that a reshaped or retyped array also mismatches."""
    h = hashlib.sha256()
    for name, a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def split_infos(arrays: dict[str, np.ndarray]) -> tuple[list, list]:
    """(core, infos) items in a fixed order: two digests, so a plain load reads no infos."""
    items = sorted(arrays.items())
    return ([kv for kv in items if not kv[0].startswith("infos/")],
            [kv for kv in items if kv[0].startswith("infos/")])
