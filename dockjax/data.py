"""The offline dataset on disk (Minari's HDF5 layout) and its flat, device-ready form (SPEC §7).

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

`metadata.json` is written last: a dataset whose writer died part-way has none and is
refused on load instead of being read as a shorter dataset.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import hashlib
import json
import os
import pathlib
import zlib
from collections.abc import Iterable, Mapping
from typing import Any

import chex
import h5py
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dockjax import normalization
from dockjax.agents import offline_data
from dockjax.agents.offline_data import Transitions
from dockjax.errors import InputError
from dockjax.normalization import Normalizer
from dockjax.rollout import REWARD_TERMS

DEFAULT_DATASET_ID = "dockjax/expert-v0"
OBS_DIM = 42
ACT_DIM = 8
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
# None: raw; "parallel-gzip": every array deflated (level 1, after HDF5's byte shuffle) on all
# host cores, the default of the expert stage; "infos-lzf": lzf on the infos only; "lzf",
# "gzip": every array, through HDF5's own (single-threaded) filters.
COMPRESSIONS = (None, "parallel-gzip", "infos-lzf", "lzf", "gzip")
_PARALLEL_GZIP_LEVEL = 1  # level 3 saved 0.1 % more on the observations, at 10 % more time

# The same modes as config and command-line names ("none" for None).
COMPRESSION_NAMES = tuple("none" if c is None else c for c in COMPRESSIONS)


def compression_from_name(name: str) -> str | None:
    """A config or command-line compression name as `DatasetWriter` takes it."""
    if name not in COMPRESSION_NAMES:
        raise ValueError(f"compression = {name!r}: one of {', '.join(COMPRESSION_NAMES)}")
    return None if name == "none" else name


_CORE_KEYS = ("observations/clean", "observations/noisy", "actions", "rewards", "terminations", "truncations")
# Keys the loader/minari interpret; user metadata may not shadow them.
_RESERVED_METADATA = frozenset(
    {
        "total_episodes",
        "total_steps",
        "data_format",
        "jpeg_encoding",
        "observation_space",
        "action_space",
        "env_spec",
        "dataset_id",
        "minari_version",
        "dataset_size",
        "dockjax",
    }
)


class DatasetError(InputError):
    """A dataset on disk is missing, corrupt, or not what the caller expects."""


@struct.dataclass
class OfflineDataset:
    transitions: Transitions  # observations are the ones chosen by `observation=` (noisy by default)
    clean_observations: jnp.ndarray  # (N, obs_dim) critic input at s_t
    next_clean_observations: jnp.ndarray  # (N, obs_dim) critic input at s_{t+1}
    normalizer: Normalizer


def minari_dataset_path(
    dataset_id: str = DEFAULT_DATASET_ID, root: str | os.PathLike | None = None
) -> pathlib.Path:
    """Where `minari.load_dataset(dataset_id)` looks (root defaults like minari's own lookup)."""
    if root is None:
        root = os.environ.get("MINARI_DATASETS_PATH") or pathlib.Path.home() / ".minari" / "datasets"
    return pathlib.Path(root) / dataset_id


# ---------------------------------------------------------------------------------------------
# Statistics


def compute_normalizer(
    observations, actions, valid=None, eps: float = normalization.DEFAULT_EPS
) -> Normalizer:
    """Eq. (9) statistics over the valid rows; leading axes (T, B) or (N,) are flattened.

    Exactly `np.mean`/`np.std` (float64) of `x[valid]`, so the writer's streamed statistics can
    be checked against it.
    """
    obs = np.asarray(observations)
    act = np.asarray(actions)
    lead = obs.shape[:-1]
    chex.assert_equal(act.shape[:-1], lead)
    mask = np.ones(lead, bool) if valid is None else np.asarray(valid).astype(bool)
    chex.assert_shape(mask, lead)
    return normalization.from_data(obs[mask], act[mask], eps)


@dataclasses.dataclass
class _Moments:
    """Running mean and sum of squared deviations (Chan et al.), float64, one episode at a time.

    Merging exact per-episode moments keeps the result within float64 rounding of numpy's
    two-pass std over the concatenated rows without ever holding them all.
    """

    dim: int
    n: int = 0
    mean: np.ndarray = dataclasses.field(init=False)
    m2: np.ndarray = dataclasses.field(init=False)
    lo: np.ndarray = dataclasses.field(init=False)
    hi: np.ndarray = dataclasses.field(init=False)

    def __post_init__(self):
        self.mean = np.zeros(self.dim)
        self.m2 = np.zeros(self.dim)
        self.lo = np.full(self.dim, np.inf)
        self.hi = np.full(self.dim, -np.inf)

    def add(self, x: np.ndarray) -> None:
        x = x.astype(np.float64)
        k = x.shape[0]
        mean_k = x.mean(0)
        m2_k = np.square(x - mean_k).sum(0)
        total = self.n + k
        delta = mean_k - self.mean
        self.mean = self.mean + delta * (k / total)
        self.m2 = self.m2 + m2_k + np.square(delta) * (self.n * k / total)
        self.n = total
        self.lo = np.minimum(self.lo, x.min(0))
        self.hi = np.maximum(self.hi, x.max(0))

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.n, 1))


# ---------------------------------------------------------------------------------------------
# Writing


def _jsonable(obj: Any) -> Any:
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    if hasattr(obj, "to_dict"):  # ml_collections.ConfigDict
        return _jsonable(obj.to_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, set | frozenset):
        return sorted(_jsonable(v) for v in obj)
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic | np.ndarray | jax.Array):
        return np.asarray(obj).tolist()
    return str(obj)


def _hash_arrays(arrays: Iterable[tuple[str, np.ndarray]]) -> str:
    """sha256 over (name, dtype, shape, bytes) so that a reshaped or retyped array also mismatches."""
    h = hashlib.sha256()
    for name, a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def _split(arrays: dict[str, np.ndarray]) -> tuple[list, list]:
    """(core, infos) items in a fixed order: two digests, so a plain load reads no infos."""
    items = sorted(arrays.items())
    return [kv for kv in items if not kv[0].startswith("infos/")], [
        kv for kv in items if kv[0].startswith("infos/")
    ]


def _read(group_id, key: str) -> np.ndarray:
    # h5py's high-level indexing costs ~0.3 ms per dataset; 5000 episodes x 16 datasets add up.
    dset = h5py.h5d.open(group_id, key.encode())
    out = np.empty(dset.shape, dset.dtype)
    dset.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out


def _episode_arrays(
    traj_np: dict[str, Any], i: int, length: int, truncate_at_end: bool
) -> dict[str, np.ndarray]:
    """One episode's arrays as stored; checks that the two observation sequences agree."""
    sl = slice(0, length)
    out = {}
    for key, obs_field, next_field in (
        ("noisy", "obs", "next_obs"),
        ("clean", "clean_obs", "next_clean_obs"),
    ):
        obs = traj_np[obs_field][sl, i]
        nxt = traj_np[next_field][sl, i]
        # Minari keeps one observation sequence; refuse to silently drop a differing next_obs.
        if not np.array_equal(obs[1:], nxt[:-1]):
            raise ValueError(
                f"episode {i}: Trajectory.{next_field}[t] != {obs_field}[t+1] inside the episode; "
                "Minari's single observation sequence would lose data"
            )
        out[f"observations/{key}"] = np.concatenate([obs, nxt[-1:]], 0).astype(np.float32)
    out["actions"] = traj_np["action"][sl, i].astype(np.float32)
    out["rewards"] = traj_np["reward"][sl, i].astype(np.float32)
    out["terminations"] = traj_np["terminated"][sl, i] > 0
    trunc = traj_np["truncated"][sl, i] > 0
    if truncate_at_end:
        trunc = trunc.copy()
        trunc[-1] = True
    out["truncations"] = trunc
    for name, src, dtype in INFO_FIELDS:
        arr = traj_np["terms"][src] if src in REWARD_TERMS else traj_np[src]
        arr = arr[sl, i]
        out[f"infos/{name}"] = (arr > 0) if dtype is np.bool_ else arr.astype(dtype)
    return out


def _traj_to_numpy(traj) -> dict[str, Any]:
    fields = (
        "obs clean_obs action reward next_obs next_clean_obs terminated truncated success failure depth "
        "lateral contact_wrench valid"
    ).split()
    out = {f: np.asarray(getattr(traj, f)) for f in fields}
    out["terms"] = {t: np.asarray(traj.terms[t]) for t in REWARD_TERMS}
    return out


def _shuffled_deflate(arr: np.ndarray) -> bytes:
    """What HDF5's shuffle + deflate filters make of one chunk holding all of `arr`: its bytes
    grouped by position in the element, then a zlib stream. zlib releases the GIL, so threads
    compress in parallel."""
    b = np.ascontiguousarray(arr).view(np.uint8).reshape(-1, arr.dtype.itemsize)
    return zlib.compress(np.ascontiguousarray(b.T).tobytes(), _PARALLEL_GZIP_LEVEL)


def _encode_episode(traj_np, i, length, truncate_at_end, compress):
    """One episode's arrays, their digests and (with `compress`) their compressed chunks."""
    arrays = _episode_arrays(traj_np, i, length, truncate_at_end)
    core, extra = _split(arrays)
    blobs = {k: _shuffled_deflate(a) for k, a in arrays.items()} if compress else {}
    return arrays, _hash_arrays(core), _hash_arrays(extra), blobs


class DatasetWriter:
    """Streams episodes into a Minari HDF5 dataset, a few episodes' arrays in memory at a time.

    Use `append(traj, seeds)` once per rollout batch (batches may differ in T and B), then
    `close()`; `write_minari` is the one-batch shortcut. Statistics are merged per episode, so
    host memory beyond the caller's trajectory is that of the episodes being encoded ahead
    (twice the encoding threads: 32 episodes, about 30 MB, at most).

    After each `append` the file is flushed and the writer's state saved beside it, so that a
    writer opened with `resume_key=K` on the same path continues a partial dataset started
    with the same K (and the same format arguments) after the episodes of its last `append`;
    anything else starts over. `episodes_written` says where it continues.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        dataset_id: str = DEFAULT_DATASET_ID,
        env_config: Any = None,
        extra_metadata: Mapping[str, Any] | None = None,
        compression: str | None = "gzip",
        obs_dim: int = OBS_DIM,
        act_dim: int = ACT_DIM,
        action_low=None,
        action_high=None,
        overwrite: bool = False,
        resume_key: Any = None,
    ):
        from minari.dataset.minari_dataset import parse_dataset_id

        parse_dataset_id(dataset_id)  # raises on an id minari could not load
        bad = _RESERVED_METADATA.intersection(extra_metadata or {})
        if bad:
            raise ValueError(f"extra_metadata may not set {sorted(bad)}: the writer owns them")
        self.path = pathlib.Path(path)
        self.data_path = self.path / DATA_DIR
        self.dataset_id = dataset_id
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self._env_config = _jsonable(env_config)
        self._extra = _jsonable(dict(extra_metadata or {}))
        for key in ("author", "author_email"):  # minari reads these as set(list)
            if isinstance(self._extra.get(key), str):
                self._extra[key] = [self._extra[key]]
        self._action_low = -np.inf if action_low is None else action_low
        self._action_high = np.inf if action_high is None else action_high
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression = {compression!r}: one of {COMPRESSIONS}")
        self._compression = compression
        self._num_episodes = 0
        self._lengths: list[int] = []
        self._seeds: list[int] = []
        self._digests: list[str] = []
        self._info_digests: list[str] = []
        self._successes = 0
        self._moments = {"noisy": _Moments(obs_dim), "clean": _Moments(obs_dim), "act": _Moments(act_dim)}
        # What a resumed writer must agree on with the one that started the file.
        self._identity = _jsonable({
            "resume_key": resume_key, "dataset_id": dataset_id, "env_config": self._env_config,
            "extra": self._extra, "compression": compression, "obs_dim": obs_dim, "act_dim": act_dim,
            "action_low": np.broadcast_to(np.asarray(self._action_low, np.float64), (act_dim,)).tolist(),
            "action_high": np.broadcast_to(np.asarray(self._action_high, np.float64), (act_dim,)).tolist(),
        })
        self._file = None
        if resume_key is not None and self._try_resume():
            return
        targets = (self.data_path / METADATA_FILE, self.data_path / MAIN_FILE, self.path / STATS_FILE,
                   self.path / PARTIAL_FILE)
        existing = [p for p in targets if p.exists()]
        if existing and not (overwrite or resume_key is not None):
            raise ValueError(f"{existing[0]}: a dataset (or a partial one) exists; pass overwrite=True")
        for p in existing:
            p.unlink()
        self.data_path.mkdir(parents=True, exist_ok=True)
        self._file = h5py.File(self.data_path / MAIN_FILE, "w", track_order=True)

    @property
    def episodes_written(self) -> int:
        return self._num_episodes

    @property
    def seeds(self) -> np.ndarray:
        return np.asarray(self._seeds, np.int64)

    @property
    def successes(self) -> int:
        """Episodes written that reached success at some step."""
        return self._successes

    def _save_state(self) -> None:
        self._file.flush()
        m = {k: {"n": v.n, "mean": v.mean.tolist(), "m2": v.m2.tolist(), "lo": v.lo.tolist(),
                 "hi": v.hi.tolist()} for k, v in self._moments.items()}
        state = {"identity": self._identity, "episodes": self._num_episodes, "lengths": self._lengths,
                 "seeds": self._seeds, "digests": self._digests, "info_digests": self._info_digests,
                 "successes": self._successes, "moments": m}
        tmp = self.path / (PARTIAL_FILE + ".tmp")
        with open(tmp, "w") as f:
            json.dump(state, f)
        tmp.replace(self.path / PARTIAL_FILE)  # atomic: a kill leaves the old state or the new

    def _try_resume(self) -> bool:
        """Reopen a partial dataset written under the same identity; False if there is none."""
        state_path, main = self.path / PARTIAL_FILE, self.data_path / MAIN_FILE
        if not (state_path.exists() and main.exists()) or (self.data_path / METADATA_FILE).exists():
            return False
        try:
            with open(state_path) as f:
                state = json.load(f)
            if state["identity"] != self._identity:
                return False
            n = int(state["episodes"])
            f = h5py.File(main, "a", track_order=True)
        except (OSError, ValueError, KeyError):  # unreadable state or file: start over
            return False
        # Episodes appended after the last saved state are dropped and will be written again.
        names = set(f.keys())
        if any(f"episode_{i}" not in names for i in range(n)):
            f.close()
            return False
        for name in names - {f"episode_{i}" for i in range(n)}:
            del f[name]
        self._file = f
        self._num_episodes = n
        self._lengths = [int(x) for x in state["lengths"]]
        self._seeds = [int(x) for x in state["seeds"]]
        self._digests, self._info_digests = list(state["digests"]), list(state["info_digests"])
        self._successes = int(state["successes"])
        for k, v in state["moments"].items():
            mo = self._moments[k]
            mo.n = int(v["n"])
            mo.mean, mo.m2 = np.asarray(v["mean"]), np.asarray(v["m2"])
            mo.lo, mo.hi = np.asarray(v["lo"]), np.asarray(v["hi"])
        return True

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            if self._file is not None:  # the body may have closed it already
                self.close()
        elif self._file:
            self._file.close()  # leave no metadata.json: the partial dataset cannot be loaded

    def _create(self, group: h5py.Group, name: str, data: np.ndarray, key: str, blob=None) -> None:
        # Through h5py's low-level API: 5000 episodes x 16 arrays make 80,000 datasets, and the
        # high-level path's per-dataset cost (~0.2 ms) was most of the write time.
        data = np.ascontiguousarray(data)
        if blob is not None:
            # parallel-gzip: one chunk holding the whole array, compressed by a worker thread
            # exactly as HDF5's shuffle + deflate filters would, and stored as it is. Readers
            # (h5py, minari) undo the filters as usual. No fletcher32: the sha256 covers it.
            dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
            dcpl.set_chunk(data.shape)
            dcpl.set_shuffle()
            dcpl.set_deflate(_PARALLEL_GZIP_LEVEL)
            dset = h5py.h5d.create(group.id, name.encode(), h5py.h5t.py_create(data.dtype),
                                   h5py.h5s.create_simple(data.shape), dcpl=dcpl)
            dset.write_direct_chunk((0,) * data.ndim, blob)
            return
        codec = self._compression
        if codec == "infos-lzf":  # the infos are mostly zeros and flags; floats barely compress
            codec = "lzf" if key.startswith("infos/") else None
        dcpl = None
        if codec is not None:
            # One chunk per episode and field, capped near 1 MiB (h5py's chunk cache);
            # fletcher32 catches flipped bits per chunk.
            row_bytes = max(1, data.dtype.itemsize * int(np.prod(data.shape[1:])))
            rows = int(min(max(1, data.shape[0]), max(1, (1 << 20) // row_bytes)))
            dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
            dcpl.set_chunk((rows, *data.shape[1:]))
            dcpl.set_shuffle()
            if codec == "gzip":
                dcpl.set_deflate(4)
            else:
                dcpl.set_filter(h5py.h5z.FILTER_LZF, h5py.h5z.FLAG_OPTIONAL)
            dcpl.set_fletcher32()
        # Uncompressed ones are contiguous; corruption is still caught on load by the
        # per-episode sha256.
        dset = h5py.h5d.create(group.id, name.encode(), h5py.h5t.py_create(data.dtype),
                               h5py.h5s.create_simple(data.shape), dcpl=dcpl)
        dset.write(h5py.h5s.ALL, h5py.h5s.ALL, data)

    def append(self, traj, seeds) -> None:
        t = _traj_to_numpy(traj)
        valid = t["valid"].astype(bool)
        num_t, batch = valid.shape
        chex.assert_shape(
            [t["obs"], t["clean_obs"], t["next_obs"], t["next_clean_obs"]], (num_t, batch, self.obs_dim)
        )
        chex.assert_shape(t["action"], (num_t, batch, self.act_dim))
        chex.assert_shape(t["contact_wrench"], (num_t, batch, 6))
        chex.assert_shape(
            [t[k] for k in ("reward", "terminated", "truncated", "success", "failure", "depth", "lateral")]
            + list(t["terms"].values()),
            (num_t, batch),
        )
        seeds = np.asarray(seeds)
        if seeds.shape != (batch,) or not np.issubdtype(seeds.dtype, np.integer):
            raise ValueError(f"seeds must be ({batch},) integers, got {seeds.shape} {seeds.dtype}")
        lengths = valid.sum(0)
        if not np.array_equal(valid, np.arange(num_t)[:, None] < lengths[None]):
            raise ValueError("Trajectory.valid must be a prefix mask per env (each env plays one episode)")
        if np.any(lengths == 0):
            raise ValueError(f"envs {np.flatnonzero(lengths == 0).tolist()} have no valid step")
        ended = (t["terminated"] > 0) | (t["truncated"] > 0)
        early = ended & valid & (np.arange(num_t)[:, None] < (lengths - 1)[None])
        if early.any():
            raise ValueError(f"envs {np.flatnonzero(early.any(0)).tolist()} end before their last valid step")
        last_ended = ended[lengths - 1, np.arange(batch)]
        if np.any(~last_ended & (lengths < num_t)):
            raise ValueError("an episode stops being valid without terminating or truncating")

        compress = self._compression == "parallel-gzip"
        # Episodes are encoded (sliced, hashed and, with parallel-gzip, compressed) by a pool of
        # threads a few episodes ahead, and written here in order: HDF5 itself is serial.
        workers = max(1, min(16, os.cpu_count() or 1)) if compress else 1
        pool = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="dataset-encode")

        def encode(i):
            return pool.submit(_encode_episode, t, i, int(lengths[i]), not last_ended[i], compress)

        try:
            ahead = collections.deque(encode(i) for i in range(min(batch, 2 * workers)))
            for i in range(batch):
                arrays, digest, info_digest, blobs = ahead.popleft().result()
                if i + len(ahead) + 1 < batch:
                    ahead.append(encode(i + len(ahead) + 1))
                self._write_episode(arrays, digest, info_digest, blobs, int(lengths[i]), int(seeds[i]),
                                    not last_ended[i], t["success"][: int(lengths[i]), i])
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        self._save_state()

    def _write_episode(self, arrays, digest, info_digest, blobs, length, seed, end_truncated, success):
        eid = self._num_episodes
        group = self._file.create_group(f"episode_{eid}", track_order=True)
        group.attrs["id"] = eid
        group.attrs["seed"] = seed
        group.attrs["total_steps"] = length
        group.attrs["buffer_end_truncated"] = bool(end_truncated)
        parents = {"": group}
        for key, arr in arrays.items():
            parent, _, name = key.rpartition("/")
            if parent not in parents:
                parents[parent] = group.create_group(parent)
            self._create(parents[parent], name, arr, key, blobs.get(key))
        self._digests.append(digest)
        self._info_digests.append(info_digest)
        self._moments["noisy"].add(arrays["observations/noisy"][:-1])
        self._moments["clean"].add(arrays["observations/clean"][:-1])
        self._moments["act"].add(arrays["actions"])
        self._lengths.append(length)
        self._seeds.append(seed)
        self._successes += int(np.any(success > 0))
        self._num_episodes += 1

    def close(self) -> dict[str, Any]:
        """Finish the files; returns the metadata written."""
        import gymnasium as gym
        import minari
        from minari.serialization import serialize_space

        if self._file is None:
            raise ValueError("writer already closed")
        self._file.close()
        self._file = None
        if self._num_episodes == 0:
            raise ValueError(f"{self.data_path / MAIN_FILE}: no episodes were appended")
        total_steps = int(sum(self._lengths))
        m = self._moments
        np.savez(
            self.path / STATS_FILE,
            format_version=np.int64(FORMAT_VERSION),
            eps=np.float64(normalization.DEFAULT_EPS),
            obs_mean=m["noisy"].mean,
            obs_std=m["noisy"].std,
            clean_obs_mean=m["clean"].mean,
            clean_obs_std=m["clean"].std,
            act_mean=m["act"].mean,
            act_std=m["act"].std,
            act_min=m["act"].lo,
            act_max=m["act"].hi,
            total_steps=np.int64(total_steps),
            total_episodes=np.int64(self._num_episodes),
            episode_lengths=np.asarray(self._lengths, np.int64),
            seeds=np.asarray(self._seeds, np.int64),
            episode_sha256=np.asarray(self._digests, dtype="S64"),
            episode_infos_sha256=np.asarray(self._info_digests, dtype="S64"),
        )
        box = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        obs_space = gym.spaces.Dict({k: box for k in OBS_KEYS})
        act_space = gym.spaces.Box(
            np.broadcast_to(np.float32(self._action_low), (self.act_dim,)),
            np.broadcast_to(np.float32(self._action_high), (self.act_dim,)),
            (self.act_dim,),
            np.float32,
        )
        # Key order and content as minari's MinariStorage.new + update_metadata/update_episodes;
        # env_spec is left out when there is none, as minari does.
        metadata = {
            "total_episodes": self._num_episodes,
            "total_steps": total_steps,
            "data_format": "hdf5",
            "jpeg_encoding": False,
            "observation_space": serialize_space(obs_space),
            "action_space": serialize_space(act_space),
            "dataset_id": self.dataset_id,
            **self._extra,
            "minari_version": minari.__version__,
            "dockjax": {
                "format_version": FORMAT_VERSION,
                "stats_file": f"../{STATS_FILE}",
                "observation_keys": {"noisy": "policy input (sensor noise)", "clean": "critic input"},
                "info_keys": [name for name, _, _ in INFO_FIELDS],
                "infos_alignment": "row t is the outcome of step t (same length as rewards)",
                "buffer_end": "an episode still running at the end of the rollout is truncated there",
                "env_config": self._env_config,
                "generation": self._identity["resume_key"],
            },
        }
        size = sum(p.stat().st_size for p in self.data_path.glob("**/*") if p.is_file()) / 1e6
        metadata["dataset_size"] = float(np.round(size, 1))
        tmp = self.data_path / (METADATA_FILE + ".tmp")
        with open(tmp, "w") as f:
            json.dump(metadata, f)
        tmp.replace(self.data_path / METADATA_FILE)
        (self.path / PARTIAL_FILE).unlink(missing_ok=True)
        return metadata


def write_minari(
    path: str | os.PathLike,
    traj,
    seeds,
    *,
    dataset_id: str = DEFAULT_DATASET_ID,
    env_config: Any = None,
    extra_metadata: Mapping[str, Any] | None = None,
    compression: str | None = "gzip",
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    action_low=None,
    action_high=None,
    overwrite: bool = False,
) -> pathlib.Path:
    """Write every env of `traj` (a `Trajectory`, numpy or jax) as one episode; returns `path`.

    For `minari.load_dataset(dataset_id)` to find it, `path` must be
    `minari_dataset_path(dataset_id)`; `minari.MinariDataset(path / "data")` works anywhere.
    """
    with DatasetWriter(
        path,
        dataset_id=dataset_id,
        env_config=env_config,
        extra_metadata=extra_metadata,
        compression=compression,
        obs_dim=obs_dim,
        act_dim=act_dim,
        action_low=action_low,
        action_high=action_high,
        overwrite=overwrite,
    ) as writer:
        writer.append(traj, seeds)
    return pathlib.Path(path)


# ---------------------------------------------------------------------------------------------
# Reading


def _resolve(path: str | os.PathLike) -> tuple[pathlib.Path, pathlib.Path]:
    """(dataset dir, data dir); accepts either."""
    p = pathlib.Path(path)
    if p.name == DATA_DIR and not (p / DATA_DIR).is_dir():
        return p.parent, p
    if not p.is_dir():
        raise DatasetError(f"{p}: dataset directory does not exist")
    return p, p / DATA_DIR


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    _, data = _resolve(path)
    meta_file = data / METADATA_FILE
    if not meta_file.is_file():
        raise DatasetError(f"{meta_file}: missing metadata.json (unfinished write or not a Minari dataset)")
    try:
        with open(meta_file) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{meta_file}: unreadable metadata ({e})") from e
    for key, kind in (
        ("total_episodes", int),
        ("total_steps", int),
        ("data_format", str),
        ("dataset_id", str),
    ):
        if not isinstance(meta.get(key), kind):
            raise DatasetError(f"{meta_file}: field '{key}' missing or not {kind.__name__}")
    if meta["data_format"] != "hdf5":
        raise DatasetError(f"{meta_file}: data_format is '{meta['data_format']}', this reader needs 'hdf5'")
    return meta


def _space_dims(meta: dict[str, Any], meta_file: pathlib.Path) -> tuple[dict[str, list], list]:
    try:
        obs_space = json.loads(meta["observation_space"])
        act_space = json.loads(meta["action_space"])
        obs_shapes = {k: obs_space["subspaces"][k]["shape"] for k in OBS_KEYS}
        return obs_shapes, act_space["shape"]
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise DatasetError(
            f"{meta_file}: observation_space/action_space are not a Dict{list(OBS_KEYS)} and a Box ({e!r})"
        ) from e


def read_stats(
    path: str | os.PathLike, *, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM
) -> dict[str, np.ndarray]:
    root, _ = _resolve(path)
    stats_file = root / STATS_FILE
    if not stats_file.is_file():
        raise DatasetError(f"{stats_file}: missing normalisation statistics file")
    try:
        with np.load(stats_file, allow_pickle=False) as z:
            stats = {k: z[k] for k in z.files}
    except Exception as e:  # zip CRC errors, truncation, pickled content
        raise DatasetError(f"{stats_file}: unreadable ({e})") from e
    expect = {
        "obs_mean": (obs_dim,),
        "obs_std": (obs_dim,),
        "clean_obs_mean": (obs_dim,),
        "clean_obs_std": (obs_dim,),
        "act_mean": (act_dim,),
        "act_std": (act_dim,),
        "act_min": (act_dim,),
        "act_max": (act_dim,),
        "eps": (),
        "total_steps": (),
        "total_episodes": (),
    }
    for key, shape in expect.items():
        if key not in stats:
            raise DatasetError(f"{stats_file}: field '{key}' missing")
        if stats[key].shape != shape:
            raise DatasetError(f"{stats_file}: field '{key}' has shape {stats[key].shape}, expected {shape}")
    num_ep = int(stats["total_episodes"])
    for key in ("episode_lengths", "seeds", "episode_sha256", "episode_infos_sha256"):
        if key not in stats or stats[key].shape != (num_ep,):
            got = stats[key].shape if key in stats else "nothing"
            raise DatasetError(f"{stats_file}: field '{key}' is {got}, expected ({num_ep},)")
    for key in ("obs_std", "clean_obs_std", "act_std"):
        if not np.all(np.isfinite(stats[key])) or np.any(stats[key] < 0):
            raise DatasetError(f"{stats_file}: field '{key}' is not finite and non-negative")
    return stats


def _normalizer(stats: dict[str, np.ndarray], prefix: str) -> Normalizer:
    return Normalizer(
        obs_mean=jnp.asarray(stats[f"{prefix}obs_mean"], jnp.float32),
        obs_std=jnp.asarray(stats[f"{prefix}obs_std"], jnp.float32),
        act_mean=jnp.asarray(stats["act_mean"], jnp.float32),
        act_std=jnp.asarray(stats["act_std"], jnp.float32),
        eps=float(stats["eps"]),
    )


def read_normalizer(path: str | os.PathLike, *, observation: str = "noisy") -> Normalizer:
    """The eq. (9) normaliser saved beside a dataset, for its noisy or clean observations,
    without loading the episodes."""
    if observation not in OBS_KEYS:
        raise ValueError(f"observation must be one of {OBS_KEYS}, got {observation!r}")
    return _normalizer(read_stats(path), "clean_" if observation == "clean" else "")


def _open_checked(path, obs_dim, act_dim):
    """Metadata and stats of a dataset, cross-checked; (root, main file, meta, meta file, stats)."""
    root, data = _resolve(path)
    meta = read_metadata(root)
    meta_file = data / METADATA_FILE
    obs_shapes, act_shape = _space_dims(meta, meta_file)
    for key, shape in obs_shapes.items():
        if shape != [obs_dim]:
            raise DatasetError(
                f"{meta_file}: observation_space['{key}'] has shape {shape}, expected [{obs_dim}]"
            )
    if act_shape != [act_dim]:
        raise DatasetError(f"{meta_file}: action_space has shape {act_shape}, expected [{act_dim}]")
    stats = read_stats(root, obs_dim=obs_dim, act_dim=act_dim)
    stats_file = root / STATS_FILE
    num_ep, n = meta["total_episodes"], meta["total_steps"]
    if int(stats["total_episodes"]) != num_ep or int(stats["total_steps"]) != n:
        raise DatasetError(
            f"{stats_file}: describes {int(stats['total_episodes'])} episodes / {int(stats['total_steps'])} "
            f"steps but {meta_file} says {num_ep} / {n}"
        )
    lengths = stats["episode_lengths"]
    if int(lengths.sum()) != n:
        raise DatasetError(
            f"{stats_file}: episode_lengths sum to {int(lengths.sum())}, metadata total_steps is {n}"
        )
    main = data / MAIN_FILE
    if not main.is_file():
        raise DatasetError(f"{main}: missing HDF5 data file")
    return root, main, meta, meta_file, stats


def _checked_episodes(main, meta_file, stats, stats_file, obs_dim, act_dim, verify, with_infos):
    """Yield (index, seed, arrays) of each episode in order, every shape and digest checked."""
    lengths = stats["episode_lengths"]
    num_ep = len(lengths)
    try:
        f = h5py.File(main, "r")
    except OSError as e:
        raise DatasetError(f"{main}: cannot be opened as HDF5, truncated or corrupt ({e})") from e
    with f:
        groups = [k for k in f.keys() if k.startswith("episode_")]
        if len(groups) != num_ep:
            raise DatasetError(
                f"{main}: holds {len(groups)} episodes, {meta_file} total_episodes is {num_ep}"
            )
        for i in range(num_ep):
            where = f"{main}:/episode_{i}"
            try:
                g = f[f"episode_{i}"]
                length = int(g.attrs["total_steps"])
                seed = int(g.attrs["seed"])
                keys = _CORE_KEYS + (tuple(f"infos/{n_}" for n_, _, _ in INFO_FIELDS) if with_infos else ())
                arrays = {k: _read(g.id, k) for k in keys}
            except KeyError as e:
                raise DatasetError(f"{where}: missing {e}") from e
            except OSError as e:  # fletcher32 failure, truncated chunk
                raise DatasetError(f"{where}: unreadable data ({e})") from e
            if length != lengths[i]:
                raise DatasetError(f"{where}: total_steps attribute {length} != {lengths[i]} in {stats_file}")
            for key, arr in arrays.items():
                rows = length + 1 if key.startswith("observations/") else length
                if arr.shape[:1] != (rows,):
                    raise DatasetError(
                        f"{where}/{key}: {arr.shape[0] if arr.ndim else 'scalar'} rows, expected {rows}"
                    )
                want = {"observations": (obs_dim,), "actions": (act_dim,)}.get(key.split("/")[0])
                if want is not None and arr.shape[1:] != want:
                    raise DatasetError(f"{where}/{key}: shape {arr.shape}, expected ({rows}, {want[0]})")
            if verify:
                core, extra = _split(arrays)
                checks = [("episode_sha256", core)] + (
                    [("episode_infos_sha256", extra)] if with_infos else []
                )
                for field, items in checks:
                    if _hash_arrays(items).encode() != stats[field][i]:
                        raise DatasetError(
                            f"{where}: content checksum mismatch with {stats_file} ({field}; data altered or "
                            "corrupt)"
                        )
            yield i, seed, arrays


def _keep(observation, keep):
    if observation not in OBS_KEYS:
        raise ValueError(f"observation must be one of {OBS_KEYS}, got {observation!r}")
    keep = tuple(OBS_KEYS) if keep is None else tuple(keep)
    if observation not in keep or not set(keep) <= set(OBS_KEYS):
        raise ValueError(f"keep = {keep!r}: must be a subset of {OBS_KEYS} holding {observation!r}")
    return keep


def load_transitions(
    path: str | os.PathLike,
    *,
    observation: str = "noisy",
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    verify: bool = True,
    with_infos: bool = False,
    keep: tuple[str, ...] | None = None,
) -> tuple[Transitions, Normalizer, dict[str, Any]]:
    """Flat host (numpy) transitions of every episode, the eq. (9) normaliser, and extras.

    `observation` ("noisy" or "clean") picks what goes into `Transitions.observations` and which
    observation statistics the returned normaliser carries. The info dict holds
    `clean_observations`, `next_clean_observations`, both keys under `observations` /
    `next_observations`, `seeds`, `episode_lengths`, `episode_starts`, `action_min`,
    `action_max`, `normalizers` (per key), `metadata`, and with `with_infos` the flat per-step
    `infos`. `verify` checks every episode read (core arrays; infos too with `with_infos`) against the
    sha256 digests saved at write time. `keep` names the observation kinds held in memory
    (default both); `("noisy",)` halves the host memory of a load that needs only the policy's
    input, and leaves the clean keys out of the info dict. `load_transitions_to_device` holds
    far less on the host.
    """
    keep = _keep(observation, keep)
    root, main, meta, meta_file, stats = _open_checked(path, obs_dim, act_dim)
    lengths = stats["episode_lengths"]
    num_ep, n = len(lengths), int(lengths.sum())
    obs = {k: np.empty((n, obs_dim), np.float32) for k in keep}
    next_obs = {k: np.empty((n, obs_dim), np.float32) for k in keep}
    actions = np.empty((n, act_dim), np.float32)
    rewards = np.empty((n,), np.float32)
    terminated = np.empty((n,), np.float32)
    truncated = np.empty((n,), np.float32)
    infos: dict[str, np.ndarray] = {}
    seeds = np.empty((num_ep,), np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    episodes = _checked_episodes(main, meta_file, stats, root / STATS_FILE, obs_dim, act_dim,
                                 verify, with_infos)
    for i, seed, arrays in episodes:
        seeds[i] = seed
        s, e = starts[i], starts[i] + lengths[i]
        for k in keep:
            o = arrays[f"observations/{k}"]
            obs[k][s:e] = o[:-1]
            next_obs[k][s:e] = o[1:]
        actions[s:e] = arrays["actions"]
        rewards[s:e] = arrays["rewards"]
        terminated[s:e] = arrays["terminations"]
        truncated[s:e] = arrays["truncations"]
        if with_infos:
            for name, _, _ in INFO_FIELDS:
                a = arrays[f"infos/{name}"]
                if name not in infos:
                    infos[name] = np.empty((n, *a.shape[1:]), a.dtype)
                infos[name][s:e] = a
    if not np.array_equal(seeds, stats["seeds"]):
        raise DatasetError(f"{main}: episode seeds disagree with {root / STATS_FILE}")

    transitions = Transitions(
        observations=obs[observation],
        actions=actions,
        rewards=rewards,
        next_observations=next_obs[observation],
        terminated=terminated,
        truncated=truncated,
    )
    offline_data.check(transitions, obs_dim=obs_dim, act_dim=act_dim)
    normalizers = {"noisy": _normalizer(stats, ""), "clean": _normalizer(stats, "clean_")}
    info = {
        **({"clean_observations": obs["clean"], "next_clean_observations": next_obs["clean"]}
           if "clean" in keep else {}),
        "observations": obs,
        "next_observations": next_obs,
        "seeds": seeds,
        "episode_lengths": lengths.astype(np.int64),
        "episode_starts": starts,
        "action_min": stats["act_min"].astype(np.float32),
        "action_max": stats["act_max"].astype(np.float32),
        "normalizers": normalizers,
        "metadata": meta,
        "path": root,
    }
    if with_infos:
        info["infos"] = infos
    return transitions, normalizers[observation], info


def load_transitions_to_device(
    path: str | os.PathLike,
    *,
    observation: str = "noisy",
    critic_observation: str | None = None,
    device: jax.Device | None = None,
    block_steps: int = 1 << 18,
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    verify: bool = True,
) -> tuple[Transitions, Normalizer, dict[str, Any]]:
    """`load_transitions` straight onto the device, a block of `block_steps` rows at a time, so
    that host memory stays O(block) instead of O(dataset); the same checks, the same values.
    The info dict holds `seeds`, `episode_lengths`, `episode_starts`, `action_min`,
    `action_max`, `metadata`, `path`. With `critic_observation` ("clean" or "noisy") the table
    also holds that kind as `critic_observations` (what the critics see), and the info dict its
    normaliser as `critic_normalizer`."""
    if not (isinstance(block_steps, int) and block_steps >= 1):
        raise ValueError(f"block_steps = {block_steps!r}: must be an integer >= 1")
    _keep(observation, None)
    if critic_observation is not None:
        _keep(critic_observation, None)
    root, main, meta, meta_file, stats = _open_checked(path, obs_dim, act_dim)
    lengths = stats["episode_lengths"]
    fields = {"observations": (obs_dim,), "actions": (act_dim,), "rewards": (),
              "next_observations": (obs_dim,), "terminated": (), "truncated": ()}
    if critic_observation is not None:
        fields.update(critic_observations=(obs_dim,), next_critic_observations=(obs_dim,))
    source = {"actions": "actions", "rewards": "rewards", "terminated": "terminations",
              "truncated": "truncations"}
    def new_block():
        return {k: np.empty((block_steps, *shape), np.float32) for k, shape in fields.items()}

    block, parts, fill = new_block(), {k: [] for k in fields}, 0

    def flush():
        # A fresh host block after each transfer: on a CPU device_put may alias its input, and
        # elsewhere the transfer may still be reading it.
        nonlocal block, fill
        for k in fields:
            parts[k].append(jax.device_put(block[k][:fill], device))
        block, fill = new_block(), 0

    seeds = np.empty((len(lengths),), np.int64)
    episodes = _checked_episodes(main, meta_file, stats, root / STATS_FILE, obs_dim, act_dim,
                                 verify, False)
    for i, seed, arrays in episodes:
        seeds[i] = seed
        o = arrays[f"observations/{observation}"]
        rows = {"observations": o[:-1], "next_observations": o[1:],
                **{k: arrays[v] for k, v in source.items()}}
        if critic_observation is not None:
            c = arrays[f"observations/{critic_observation}"]
            rows.update(critic_observations=c[:-1], next_critic_observations=c[1:])
        done, length = 0, int(lengths[i])
        while done < length:  # an episode may straddle two blocks
            take = min(length - done, block_steps - fill)
            for k in fields:
                block[k][fill : fill + take] = rows[k][done : done + take]
            fill, done = fill + take, done + take
            if fill == block_steps:
                flush()
    if fill:
        flush()
    if not np.array_equal(seeds, stats["seeds"]):
        raise DatasetError(f"{main}: episode seeds disagree with {root / STATS_FILE}")
    joined = {k: v[0] if len(v) == 1 else jnp.concatenate(v) for k, v in parts.items()}
    transitions = Transitions(**joined)
    offline_data.check(transitions, obs_dim=obs_dim, act_dim=act_dim)
    normalizer = _normalizer(stats, "" if observation == "noisy" else "clean_")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    info = {"seeds": seeds, "episode_lengths": lengths.astype(np.int64), "episode_starts": starts,
            "action_min": stats["act_min"].astype(np.float32),
            "action_max": stats["act_max"].astype(np.float32), "metadata": meta, "path": root}
    if critic_observation is not None:
        critic = _normalizer(stats, "" if critic_observation == "noisy" else "clean_")
        info["critic_normalizer"] = jax.device_put(critic, device)
    return transitions, jax.device_put(normalizer, device), info


def load_offline_dataset(path: str | os.PathLike, **kwargs) -> OfflineDataset:
    """`load_transitions` packed into one pytree (host arrays; see `to_device`)."""
    transitions, normalizer, info = load_transitions(path, **kwargs)
    return OfflineDataset(
        transitions=transitions,
        clean_observations=info["clean_observations"],
        next_clean_observations=info["next_clean_observations"],
        normalizer=normalizer,
    )


def to_device(tree, device: jax.Device | None = None):
    """Put a `Transitions` / `OfflineDataset` / `Normalizer` / dict of arrays on the device."""
    return jax.device_put(tree, device)
