"""Writing the offline dataset (its layout in `dockjax.data.layout`): rollout batches streamed
to disk an episode at a time, deflated on every host core, resumable after a kill."""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import json
import os
import pathlib
import zlib
from collections.abc import Callable, Mapping
from typing import Any

import chex
import h5py
import jax
import numpy as np

from dockjax import normalization
from dockjax.data.layout import (
    DATA_DIR,
    FORMAT_VERSION,
    INFO_FIELDS,
    MAIN_FILE,
    METADATA_FILE,
    OBS_KEYS,
    PARTIAL_FILE,
    STATS_FILE,
    hash_arrays,
    split_infos,
)
from dockjax.rollout import REWARD_TERMS
from dockjax.sim.env import ACTION_SIZE, OBS_SIZE

DEFAULT_DATASET_ID = "dockjax/expert-v0"
_DEFLATE_LEVEL = 1  # level 3 saved 0.1 % more on the observations, at 10 % more time
# Keys the loader/minari interpret; user metadata may not shadow them.
_RESERVED_METADATA = frozenset({
    "total_episodes", "total_steps", "data_format", "jpeg_encoding", "observation_space",
    "action_space", "env_spec", "dataset_id", "minari_version", "dataset_size", "dockjax",
})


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

    @staticmethod
    def of(x: np.ndarray) -> tuple:
        """One episode's (count, mean, m2, min, max), for `merge`: the costly part, which the
        encoding threads compute so that the writing thread only merges."""
        x = x.astype(np.float64)
        mean = x.mean(0)
        return x.shape[0], mean, np.square(x - mean).sum(0), x.min(0), x.max(0)

    def merge(self, k: int, mean_k: np.ndarray, m2_k: np.ndarray, lo, hi) -> None:
        total = self.n + k
        delta = mean_k - self.mean
        self.mean = self.mean + delta * (k / total)
        self.m2 = self.m2 + m2_k + np.square(delta) * (self.n * k / total)
        self.n = total
        self.lo = np.minimum(self.lo, lo)
        self.hi = np.maximum(self.hi, hi)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.n, 1))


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
    return zlib.compress(np.ascontiguousarray(b.T).tobytes(), _DEFLATE_LEVEL)


# The statistics the writer keeps: name -> the stored array whose rows they cover. The last
# observation of an episode has no action after it, so its statistics leave it out.
_MOMENTS = {"noisy": ("observations/noisy", True), "clean": ("observations/clean", True),
            "act": ("actions", False)}


def _encode_episode(traj_np, i, length, truncate_at_end):
    """One episode's arrays, their two digests, their compressed chunks and their moments."""
    arrays = _episode_arrays(traj_np, i, length, truncate_at_end)
    core, extra = split_infos(arrays)
    blobs = {k: _shuffled_deflate(a) for k, a in arrays.items()}
    moments = {name: _Moments.of(arrays[key][:-1] if drop_last else arrays[key])
               for name, (key, drop_last) in _MOMENTS.items()}
    return arrays, hash_arrays(core), hash_arrays(extra), blobs, moments


def _create(group: h5py.Group, name: str, shape: tuple, dtype: np.dtype, blob: bytes) -> None:
    """One array (of `shape` and `dtype`) as one chunk, deflated already (`_shuffled_deflate`)
    and stored as it is: readers (h5py, minari) undo the shuffle and deflate filters as usual.
    No fletcher32: the sha256 covers it. Through h5py's low-level API: 5000 episodes x 16
    arrays make 80,000 datasets, and the high-level path's per-dataset cost (~0.2 ms) was most
    of the write time."""
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_chunk(shape)
    dcpl.set_shuffle()
    dcpl.set_deflate(_DEFLATE_LEVEL)
    dset = h5py.h5d.create(group.id, name.encode(), h5py.h5t.py_create(dtype),
                           h5py.h5s.create_simple(shape), dcpl=dcpl)
    dset.write_direct_chunk((0,) * len(shape), blob)


def _check_trajectory(t: dict[str, Any], seeds, obs_dim: int, act_dim: int):
    """(episode lengths, whether each episode ended at its last valid step) of a batch that is
    one episode per env, each a valid prefix ending in a termination or the buffer's end."""
    valid = t["valid"].astype(bool)
    num_t, batch = valid.shape
    chex.assert_shape([t["obs"], t["clean_obs"], t["next_obs"], t["next_clean_obs"]],
                      (num_t, batch, obs_dim))
    chex.assert_shape(t["action"], (num_t, batch, act_dim))
    chex.assert_shape(t["contact_wrench"], (num_t, batch, 6))
    chex.assert_shape(
        [t[k] for k in ("reward", "terminated", "truncated", "success", "failure", "depth", "lateral")]
        + list(t["terms"].values()), (num_t, batch))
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
    return lengths, last_ended


# The one thread that writes every writer's HDF5 files, in the order they were queued: h5py
# serialises its calls under one lock anyway, and a thread per writer would only contend for
# the interpreter with the work it was meant to leave room for (several training seeds' files
# written while the first seed's learners train).
_WRITES = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="dataset-write")


class DatasetWriter:
    """Streams episodes into a Minari HDF5 dataset, a few episodes' arrays in memory at a time.

    Use `append(traj, seeds)` once per rollout batch (batches may differ in T and B), then
    `close()`; `write_minari` is the one-batch shortcut. Statistics are merged per episode, so
    host memory beyond the caller's trajectory is that of the episodes being encoded ahead
    (twice the encoding threads: 32 episodes, about 30 MB, at most).

    `on_episode(arrays, seed)` is called with each episode's arrays as they are stored, in
    episode order, once encoded (`reader.DeviceTable.add` keeps them on the device for
    training).

    The HDF5 writes run in the process's one writing thread, in episode order. `append` waits for
    them unless `wait=False`: it then returns once the batch is encoded and its statistics,
    digests and `on_episode` calls are done, its compressed chunks queued (held in memory
    until written), so that a caller can go on while the files are written; `stats()` and
    `metadata()` are then already final. `close()` waits for every write; `abandon()` stops
    them after the episode being written and closes the file as a kill would leave it.

    After each `append`'s writes the file is flushed and the writer's state saved beside it,
    so that a writer opened with `resume_key=K` on the same path continues a partial dataset
    started with the same K (and the same format arguments) after the episodes of its last
    `append`; anything else starts over. `episodes_written` says where it continues (the
    episodes appended, written or queued).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        dataset_id: str = DEFAULT_DATASET_ID,
        env_config: Any = None,
        extra_metadata: Mapping[str, Any] | None = None,
        obs_dim: int = OBS_SIZE,
        act_dim: int = ACTION_SIZE,
        action_low=None,
        action_high=None,
        overwrite: bool = False,
        resume_key: Any = None,
        on_episode: Callable[[dict[str, np.ndarray], int], None] | None = None,
    ):
        # minari (and gymnasium with it) takes about 0.5 s to import; only a writer needs it.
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
        box = lambda v, fill: np.broadcast_to(np.asarray(fill if v is None else v, np.float64), (act_dim,))
        self._action_low, self._action_high = box(action_low, -np.inf), box(action_high, np.inf)
        self._num_episodes, self._successes = 0, 0
        self._lengths: list[int] = []
        self._seeds: list[int] = []
        self._digests: list[str] = []
        self._info_digests: list[str] = []
        self._moments = {"noisy": _Moments(obs_dim), "clean": _Moments(obs_dim), "act": _Moments(act_dim)}
        # What a resumed writer must agree on with the one that started the file.
        self._identity = _jsonable({
            "resume_key": resume_key, "dataset_id": dataset_id, "env_config": self._env_config,
            "extra": self._extra, "obs_dim": obs_dim, "act_dim": act_dim,
            "action_low": self._action_low.tolist(), "action_high": self._action_high.tolist(),
        })
        self._on_episode = on_episode
        self._file = None
        self._io = _WRITES
        self._queued: list[concurrent.futures.Future] = []
        self._write_error: BaseException | None = None
        self._abandoned = False
        if resume_key is None or not self._try_resume():
            self._start(overwrite or resume_key is not None)

    def _start(self, replace: bool) -> None:
        targets = (self.data_path / METADATA_FILE, self.data_path / MAIN_FILE, self.path / STATS_FILE,
                   self.path / PARTIAL_FILE)
        existing = [p for p in targets if p.exists()]
        if existing and not replace:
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

    def _state(self) -> dict[str, Any]:
        """What `_save_state` records: the episodes appended so far (taken as a batch's writes
        are queued, and saved once they are done)."""
        m = {k: {"n": v.n, "mean": v.mean.tolist(), "m2": v.m2.tolist(), "lo": v.lo.tolist(),
                 "hi": v.hi.tolist()} for k, v in self._moments.items()}
        return {"identity": self._identity, "episodes": self._num_episodes,
                "lengths": list(self._lengths), "seeds": list(self._seeds),
                "digests": list(self._digests), "info_digests": list(self._info_digests),
                "successes": self._successes, "moments": m}

    def _save_state(self, state: dict[str, Any]) -> None:
        self._file.flush()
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
        else:
            self.abandon()  # leave no metadata.json: the partial dataset cannot be loaded

    def _queue(self, job: Callable[[], None]) -> None:
        """`job` run by the write thread after those queued before it; skipped once a write
        has failed or the writer was abandoned (the episodes after a failed one must not be
        written)."""
        def run():
            if self._write_error is not None or self._abandoned:
                return
            try:
                job()
            except BaseException as e:
                self._write_error = e
                raise

        self._queued.append(self._io.submit(run))

    def wait(self) -> None:
        """Return once every queued write is done; raise the first write's error, if any (its
        future stays queued, so that every later call raises it too)."""
        for done in self._queued:
            done.result()
        self._queued.clear()

    @property
    def abandoned(self) -> bool:
        """Whether `abandon` was called: its queued writes are then dropped."""
        return self._abandoned

    def abandon(self) -> None:
        """Stop the queued writes after the one in progress and close the file, leaving the
        partial dataset of the last `append` whose writes were all done (as a kill would)."""
        self._abandoned = True
        concurrent.futures.wait(self._queued)
        self._queued.clear()
        if self._file is not None:
            self._file.close()
            self._file = None

    def append(self, traj, seeds, *, wait: bool = True) -> None:
        t = _traj_to_numpy(traj)
        seeds = np.asarray(seeds)
        lengths, last_ended = _check_trajectory(t, seeds, self.obs_dim, self.act_dim)
        if self._write_error is not None:
            self.wait()  # raises it
        batch = len(lengths)
        # Episodes are encoded (sliced, hashed and compressed) by a pool of threads a few
        # episodes ahead, and taken here in order: HDF5 itself is serial.
        workers = max(1, min(16, os.cpu_count() or 1))
        pool = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="dataset-encode")
        # `on_episode` (a DeviceTable's copies) runs in a thread of its own, in episode order.
        hook = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="dataset-hook")
        hooked = []

        def encode(i):
            return pool.submit(_encode_episode, t, i, int(lengths[i]), not last_ended[i])

        try:
            ahead = collections.deque(encode(i) for i in range(min(batch, 2 * workers)))
            for i in range(batch):
                arrays, digest, info_digest, blobs, moments = ahead.popleft().result()
                if i + len(ahead) + 1 < batch:
                    ahead.append(encode(i + len(ahead) + 1))
                self._take_episode(arrays, digest, info_digest, blobs, moments, int(lengths[i]),
                                   int(seeds[i]), not last_ended[i],
                                   t["success"][: int(lengths[i]), i])
                if self._on_episode is not None:
                    hooked.append(hook.submit(self._on_episode, arrays, int(seeds[i])))
            for done in hooked:
                done.result()  # its exception, if it raised
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            hook.shutdown(wait=True, cancel_futures=True)
        self._queue(functools.partial(self._save_state, self._state()))
        if wait:
            self.wait()

    def _take_episode(self, arrays, digest, info_digest, blobs, moments, length, seed,
                      end_truncated, success) -> None:
        """One encoded episode into the writer's state, its HDF5 writes queued."""
        eid = self._num_episodes
        shapes = {key: (arr.shape, arr.dtype) for key, arr in arrays.items()}
        self._queue(functools.partial(self._write_group, eid, seed, length, end_truncated,
                                      shapes, blobs))
        self._digests.append(digest)
        self._info_digests.append(info_digest)
        for name, m in moments.items():
            self._moments[name].merge(*m)
        self._lengths.append(length)
        self._seeds.append(seed)
        self._successes += int(np.any(success > 0))
        self._num_episodes += 1

    def _write_group(self, eid, seed, length, end_truncated, shapes, blobs) -> None:
        group = self._file.create_group(f"episode_{eid}", track_order=True)
        group.attrs["id"] = eid
        group.attrs["seed"] = seed
        group.attrs["total_steps"] = length
        group.attrs["buffer_end_truncated"] = bool(end_truncated)
        parents = {"": group}
        for key, (shape, dtype) in shapes.items():
            parent, _, name = key.rpartition("/")
            if parent not in parents:
                parents[parent] = group.create_group(parent)
            _create(parents[parent], name, shape, dtype, blobs[key])

    def close(self) -> dict[str, Any]:
        """Wait for the writes, then finish the files; returns the metadata written."""
        if self._file is None:
            raise ValueError("writer already closed")
        try:
            self.wait()
        except BaseException:
            self.abandon()
            raise
        self._file.close()
        self._file = None
        if self._num_episodes == 0:
            raise ValueError(f"{self.data_path / MAIN_FILE}: no episodes were appended")
        np.savez(self.path / STATS_FILE, **self.stats())
        metadata = self.metadata()
        size = sum(p.stat().st_size for p in self.data_path.glob("**/*") if p.is_file()) / 1e6
        metadata["dataset_size"] = float(np.round(size, 1))
        tmp = self.data_path / (METADATA_FILE + ".tmp")
        with open(tmp, "w") as f:
            json.dump(metadata, f)
        tmp.replace(self.data_path / METADATA_FILE)
        (self.path / PARTIAL_FILE).unlink(missing_ok=True)
        return metadata

    def stats(self) -> dict[str, np.ndarray]:
        """The statistics file's arrays (`reader.read_stats`) of the episodes appended."""
        m = self._moments
        return dict(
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
            total_steps=np.int64(sum(self._lengths)),
            total_episodes=np.int64(self._num_episodes),
            episode_lengths=np.asarray(self._lengths, np.int64),
            seeds=np.asarray(self._seeds, np.int64),
            episode_sha256=np.asarray(self._digests, dtype="S64"),
            episode_infos_sha256=np.asarray(self._info_digests, dtype="S64"),
        )

    def metadata(self) -> dict[str, Any]:
        """The metadata of the episodes appended, but for `dataset_size` (which `close` adds):
        key order and content as minari's MinariStorage.new + update_metadata/update_episodes;
        env_spec is left out when there is none, as minari does."""
        import gymnasium as gym
        import minari
        from minari.serialization import serialize_space

        box = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        act_space = gym.spaces.Box(self._action_low.astype(np.float32),
                                   self._action_high.astype(np.float32), (self.act_dim,), np.float32)
        return {
            "total_episodes": self._num_episodes,
            "total_steps": int(sum(self._lengths)),
            "data_format": "hdf5",
            "jpeg_encoding": False,
            "observation_space": serialize_space(gym.spaces.Dict({k: box for k in OBS_KEYS})),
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


def write_minari(path: str | os.PathLike, traj, seeds, **writer_args) -> pathlib.Path:
    """Write every env of `traj` (a `Trajectory`, numpy or jax) as one episode; returns `path`.
    `writer_args` are `DatasetWriter`'s. For `minari.load_dataset(dataset_id)` to find it,
    `path` must be `$MINARI_DATASETS_PATH/<dataset_id>`; `minari.MinariDataset(path / "data")`
    loads it anywhere."""
    with DatasetWriter(path, **writer_args) as writer:
        writer.append(traj, seeds)
    return pathlib.Path(path)
