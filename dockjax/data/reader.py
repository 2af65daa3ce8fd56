"""Reading a dataset back (its layout in `dockjax.data.layout`): flat transitions on the
host, or streamed onto the device a block at a time, every episode's shapes and sha256
checked on the way."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Any

import h5py
import jax
import jax.numpy as jnp
import numpy as np

from dockjax.data.layout import (
    CORE_KEYS,
    DATA_DIR,
    INFO_FIELDS,
    MAIN_FILE,
    METADATA_FILE,
    OBS_KEYS,
    STATS_FILE,
    DatasetError,
    hash_arrays,
    split_infos,
)
from dockjax.data.transitions import Transitions, check
from dockjax.normalization import Normalizer
from dockjax.sim.env import ACTION_SIZE, OBS_SIZE


def _read(group_id, key: str) -> np.ndarray:
    # h5py's high-level indexing costs ~0.3 ms per dataset; 5000 episodes x 16 datasets add up.
    dset = h5py.h5d.open(group_id, key.encode())
    out = np.empty(dset.shape, dset.dtype)
    dset.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out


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
    path: str | os.PathLike, *, obs_dim: int = OBS_SIZE, act_dim: int = ACTION_SIZE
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


def _normalizer(stats: dict[str, np.ndarray], observation: str) -> Normalizer:
    prefix = "clean_" if observation == "clean" else ""
    return Normalizer(
        obs_mean=jnp.asarray(stats[f"{prefix}obs_mean"], jnp.float32),
        obs_std=jnp.asarray(stats[f"{prefix}obs_std"], jnp.float32),
        act_mean=jnp.asarray(stats["act_mean"], jnp.float32),
        act_std=jnp.asarray(stats["act_std"], jnp.float32),
        eps=float(stats["eps"]),
    )


def normalizer_of(stats: dict[str, np.ndarray], observation: str = "noisy") -> Normalizer:
    """The eq. (9) normaliser of a dataset's statistics (`read_stats`, or a writer's
    `stats()`), for its noisy or clean observations."""
    if observation not in OBS_KEYS:
        raise ValueError(f"observation must be one of {OBS_KEYS}, got {observation!r}")
    return _normalizer(stats, observation)


def read_normalizer(path: str | os.PathLike, *, observation: str = "noisy") -> Normalizer:
    """The eq. (9) normaliser saved beside a dataset, for its noisy or clean observations,
    without loading the episodes."""
    return normalizer_of(read_stats(path), observation)


@dataclasses.dataclass(frozen=True)
class _Opened:
    """A dataset whose metadata and statistics agree: what the loaders read episodes from."""

    root: pathlib.Path
    meta: dict[str, Any]
    stats: dict[str, np.ndarray]

    @property
    def main(self) -> pathlib.Path:
        return self.root / DATA_DIR / MAIN_FILE

    @property
    def meta_file(self) -> pathlib.Path:
        return self.root / DATA_DIR / METADATA_FILE

    @property
    def stats_file(self) -> pathlib.Path:
        return self.root / STATS_FILE

    @property
    def lengths(self) -> np.ndarray:
        return self.stats["episode_lengths"]

    @property
    def starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)


def _open_checked(path, obs_dim, act_dim) -> _Opened:
    """Metadata and stats of a dataset, cross-checked."""
    root, data = _resolve(path)
    meta, meta_file = read_metadata(root), data / METADATA_FILE
    obs_shapes, act_shape = _space_dims(meta, meta_file)
    for key, shape in obs_shapes.items():
        if shape != [obs_dim]:
            raise DatasetError(
                f"{meta_file}: observation_space['{key}'] has shape {shape}, expected [{obs_dim}]"
            )
    if act_shape != [act_dim]:
        raise DatasetError(f"{meta_file}: action_space has shape {act_shape}, expected [{act_dim}]")
    ds = _Opened(root, meta, read_stats(root, obs_dim=obs_dim, act_dim=act_dim))
    num_ep, n = ds.meta["total_episodes"], ds.meta["total_steps"]
    stats_ep, stats_n = int(ds.stats["total_episodes"]), int(ds.stats["total_steps"])
    if stats_ep != num_ep or stats_n != n:
        raise DatasetError(f"{ds.stats_file}: describes {stats_ep} episodes / {stats_n} steps but "
                           f"{ds.meta_file} says {num_ep} / {n}")
    if int(ds.lengths.sum()) != n:
        raise DatasetError(f"{ds.stats_file}: episode_lengths sum to {int(ds.lengths.sum())}, "
                           f"metadata total_steps is {n}")
    if not ds.main.is_file():
        raise DatasetError(f"{ds.main}: missing HDF5 data file")
    return ds


def _checked_episodes(ds: _Opened, obs_dim, act_dim, verify, with_infos):
    """Yield (index, seed, arrays) of each episode in order, every shape and digest checked."""
    keys = CORE_KEYS + (tuple(f"infos/{name}" for name, _, _ in INFO_FIELDS) if with_infos else ())
    try:
        f = h5py.File(ds.main, "r")
    except OSError as e:
        raise DatasetError(f"{ds.main}: cannot be opened as HDF5, truncated or corrupt ({e})") from e
    with f:
        groups = [k for k in f.keys() if k.startswith("episode_")]
        if len(groups) != len(ds.lengths):
            raise DatasetError(f"{ds.main}: holds {len(groups)} episodes, {ds.meta_file} "
                               f"total_episodes is {len(ds.lengths)}")
        for i in range(len(ds.lengths)):
            where = f"{ds.main}:/episode_{i}"
            try:
                g = f[f"episode_{i}"]
                length, seed = int(g.attrs["total_steps"]), int(g.attrs["seed"])
                arrays = {k: _read(g.id, k) for k in keys}
            except KeyError as e:
                raise DatasetError(f"{where}: missing {e}") from e
            except OSError as e:  # a truncated chunk, a failed filter
                raise DatasetError(f"{where}: unreadable data ({e})") from e
            if length != ds.lengths[i]:
                raise DatasetError(f"{where}: total_steps attribute {length} != {ds.lengths[i]} in "
                                   f"{ds.stats_file}")
            _check_shapes(arrays, length, obs_dim, act_dim, where)
            if verify:
                _check_digests(arrays, ds, i, with_infos, where)
            yield i, seed, arrays


def _check_shapes(arrays, length, obs_dim, act_dim, where) -> None:
    for key, arr in arrays.items():
        rows = length + 1 if key.startswith("observations/") else length
        if arr.shape[:1] != (rows,):
            raise DatasetError(
                f"{where}/{key}: {arr.shape[0] if arr.ndim else 'scalar'} rows, expected {rows}"
            )
        want = {"observations": (obs_dim,), "actions": (act_dim,)}.get(key.split("/")[0])
        if want is not None and arr.shape[1:] != want:
            raise DatasetError(f"{where}/{key}: shape {arr.shape}, expected ({rows}, {want[0]})")


def _check_digests(arrays, ds: _Opened, i, with_infos, where) -> None:
    core, extra = split_infos(arrays)
    checks = [("episode_sha256", core)] + ([("episode_infos_sha256", extra)] if with_infos else [])
    for field, items in checks:
        if hash_arrays(items).encode() != ds.stats[field][i]:
            raise DatasetError(f"{where}: content checksum mismatch with {ds.stats_file} ({field}; "
                               "data altered or corrupt)")


def _check_seeds(ds: _Opened, seeds) -> None:
    if not np.array_equal(seeds, ds.stats["seeds"]):
        raise DatasetError(f"{ds.main}: episode seeds disagree with {ds.stats_file}")


def _episode_info(ds: _Opened, seeds) -> dict[str, Any]:
    return {"seeds": seeds, "episode_lengths": ds.lengths.astype(np.int64),
            "episode_starts": ds.starts, "action_min": ds.stats["act_min"].astype(np.float32),
            "action_max": ds.stats["act_max"].astype(np.float32), "metadata": ds.meta,
            "path": ds.root}


def _keep(observation, keep):
    if observation not in OBS_KEYS:
        raise ValueError(f"observation must be one of {OBS_KEYS}, got {observation!r}")
    keep = tuple(OBS_KEYS) if keep is None else tuple(keep)
    if observation not in keep or not set(keep) <= set(OBS_KEYS):
        raise ValueError(f"keep = {keep!r}: must be a subset of {OBS_KEYS} holding {observation!r}")
    return keep


# The stored arrays behind each `Transitions` field (observations come from two sequences).
_STORED = {"actions": "actions", "rewards": "rewards", "terminated": "terminations",
           "truncated": "truncations"}


def load_transitions(
    path: str | os.PathLike,
    *,
    observation: str = "noisy",
    obs_dim: int = OBS_SIZE,
    act_dim: int = ACTION_SIZE,
    verify: bool = True,
    with_infos: bool = False,
    keep: tuple[str, ...] | None = None,
) -> tuple[Transitions, Normalizer, dict[str, Any]]:
    """Flat host (numpy) transitions of every episode, the eq. (9) normaliser, and extras.

    `observation` ("noisy" or "clean") picks what goes into `Transitions.observations` and which
    observation statistics the returned normaliser carries. The info dict holds
    `clean_observations`, `next_clean_observations`, both keys under `observations` /
    `next_observations`, `seeds`, `episode_lengths`, `episode_starts`, `action_min`,
    `action_max`, `normalizers` (per key), `metadata`, `path`, and with `with_infos` the flat
    per-step `infos`. `verify` checks every episode read (core arrays; infos too with
    `with_infos`) against the sha256 digests saved at write time. `keep` names the observation
    kinds held in memory (default both); `("noisy",)` halves the host memory of a load that
    needs only the policy's input, and leaves the clean keys out of the info dict.
    `load_transitions_to_device` holds far less on the host.
    """
    keep = _keep(observation, keep)
    ds = _open_checked(path, obs_dim, act_dim)
    n = int(ds.lengths.sum())
    obs, next_obs = ({k: np.empty((n, obs_dim), np.float32) for k in keep} for _ in range(2))
    table = {k: np.empty((n, act_dim) if k == "actions" else (n,), np.float32) for k in _STORED}
    infos: dict[str, np.ndarray] = {}
    seeds, starts = np.empty((len(ds.lengths),), np.int64), ds.starts
    for i, seed, arrays in _checked_episodes(ds, obs_dim, act_dim, verify, with_infos):
        seeds[i] = seed
        rows = slice(starts[i], starts[i] + ds.lengths[i])
        for k in keep:
            o = arrays[f"observations/{k}"]
            obs[k][rows], next_obs[k][rows] = o[:-1], o[1:]
        for field, stored in _STORED.items():
            table[field][rows] = arrays[stored]
        for name, _, _ in INFO_FIELDS if with_infos else ():
            a = arrays[f"infos/{name}"]
            infos.setdefault(name, np.empty((n, *a.shape[1:]), a.dtype))[rows] = a
    _check_seeds(ds, seeds)
    transitions = Transitions(observations=obs[observation], next_observations=next_obs[observation],
                              **table)
    check(transitions, obs_dim=obs_dim, act_dim=act_dim)
    normalizers = {k: _normalizer(ds.stats, k) for k in OBS_KEYS}
    info = {**_episode_info(ds, seeds), "observations": obs, "next_observations": next_obs,
            "normalizers": normalizers}
    if "clean" in keep:
        info.update(clean_observations=obs["clean"], next_clean_observations=next_obs["clean"])
    if with_infos:
        info["infos"] = infos
    return transitions, normalizers[observation], info


class _DeviceBlocks:
    """Rows gathered in host blocks of `size` rows, each block put on the device once full,
    so that host memory stays O(block) however large the table."""

    def __init__(self, fields: dict[str, tuple], size: int, device):
        self.fields, self.size, self.device = fields, size, device
        self.parts: dict[str, list] = {k: [] for k in fields}
        self._fresh()

    def _fresh(self) -> None:
        # A fresh host block after each transfer: on a CPU device_put may alias its input, and
        # elsewhere the transfer may still be reading it.
        self.block = {k: np.empty((self.size, *shape), np.float32) for k, shape in self.fields.items()}
        self.fill = 0

    def _flush(self) -> None:
        for k in self.fields:
            self.parts[k].append(jax.device_put(self.block[k][: self.fill], self.device))
        self._fresh()

    def add(self, rows: dict[str, np.ndarray], length: int) -> None:
        done = 0
        while done < length:  # an episode may straddle two blocks
            take = min(length - done, self.size - self.fill)
            for k in self.fields:
                self.block[k][self.fill : self.fill + take] = rows[k][done : done + take]
            self.fill, done = self.fill + take, done + take
            if self.fill == self.size:
                self._flush()

    def arrays(self) -> dict[str, jax.Array]:
        if self.fill:
            self._flush()
        # The blocks give way to one array a field, so that a second call copies nothing.
        self.parts = {k: v if len(v) <= 1 else [jnp.concatenate(v)] for k, v in self.parts.items()}
        return {k: v[0] for k, v in self.parts.items()}


def _device_rows(arrays, observation: str, critic_observation: str | None) -> dict[str, np.ndarray]:
    o = arrays[f"observations/{observation}"]
    rows = {"observations": o[:-1], "next_observations": o[1:],
            **{field: arrays[stored] for field, stored in _STORED.items()}}
    if critic_observation is not None:
        c = arrays[f"observations/{critic_observation}"]
        rows.update(critic_observations=c[:-1], next_critic_observations=c[1:])
    return rows


class DeviceTable:
    """The table `load_transitions_to_device` gives, gathered episode by episode as a
    `DatasetWriter(on_episode=table.add)` writes them: a process that has just written a
    dataset trains on it without reading it back (the same rows, in the same blocks, from the
    arrays the writer stored and hashed). `result(path)` is `load_transitions_to_device(path,
    ...)`'s result once the writer has closed, or once `seal` gave it the writer's final
    statistics and metadata (its files may still be being written; the info's metadata then
    lacks `dataset_size`); None when the dataset holds episodes this table did not see (a
    writer that resumed a partial dataset), for the caller to load it."""

    def __init__(self, *, observation: str = "noisy", critic_observation: str | None = None,
                 device: jax.Device | None = None, block_steps: int = 1 << 18,
                 obs_dim: int = OBS_SIZE, act_dim: int = ACTION_SIZE):
        if not (isinstance(block_steps, int) and block_steps >= 1):
            raise ValueError(f"block_steps = {block_steps!r}: must be an integer >= 1")
        _keep(observation, None)
        if critic_observation is not None:
            _keep(critic_observation, None)
        self.observation, self.critic_observation = observation, critic_observation
        self.device, self.obs_dim, self.act_dim = device, obs_dim, act_dim
        fields = {"observations": (obs_dim,), "next_observations": (obs_dim,),
                  "actions": (act_dim,), "rewards": (), "terminated": (), "truncated": ()}
        if critic_observation is not None:
            fields.update(critic_observations=(obs_dim,), next_critic_observations=(obs_dim,))
        self._blocks = _DeviceBlocks(fields, block_steps, device)
        self._seeds: list[int] = []
        self._lengths: list[int] = []
        self._sealed: _Opened | None = None

    def seal(self, path: str | os.PathLike, stats: dict[str, np.ndarray],
             metadata: dict[str, Any]) -> None:
        """The dataset at `path` is complete as its writer's `stats()` and `metadata()` say."""
        self._sealed = _Opened(pathlib.Path(path), metadata, stats)

    @property
    def stats(self) -> dict[str, np.ndarray] | None:
        """The sealed dataset's statistics (`read_stats`' arrays); None before `seal`."""
        return None if self._sealed is None else self._sealed.stats

    def add(self, arrays: dict[str, np.ndarray], seed: int) -> None:
        """One episode's arrays as stored (`observations/<kind>` one row longer than the rest)."""
        length = int(arrays["actions"].shape[0])
        self._blocks.add(_device_rows(arrays, self.observation, self.critic_observation), length)
        self._seeds.append(int(seed))
        self._lengths.append(length)

    def _from(self, ds: _Opened) -> tuple[Transitions, Normalizer, dict[str, Any]]:
        seeds = np.asarray(self._seeds, np.int64)
        _check_seeds(ds, seeds)
        transitions = Transitions(**self._blocks.arrays())
        check(transitions, obs_dim=self.obs_dim, act_dim=self.act_dim)
        info = _episode_info(ds, seeds)
        if self.critic_observation is not None:
            info["critic_normalizer"] = jax.device_put(
                _normalizer(ds.stats, self.critic_observation), self.device)
        return transitions, jax.device_put(_normalizer(ds.stats, self.observation), self.device), info

    def result(self, path: str | os.PathLike) -> tuple[Transitions, Normalizer, dict[str, Any]] | None:
        sealed = self._sealed is not None and self._sealed.root == pathlib.Path(path)
        ds = self._sealed if sealed else _open_checked(path, self.obs_dim, self.act_dim)
        if (len(self._seeds) != len(ds.lengths) or self._lengths != ds.lengths.tolist()
                or self._seeds != ds.stats["seeds"].tolist()):
            return None
        return self._from(ds)


def load_transitions_to_device(
    path: str | os.PathLike,
    *,
    observation: str = "noisy",
    critic_observation: str | None = None,
    device: jax.Device | None = None,
    block_steps: int = 1 << 18,
    obs_dim: int = OBS_SIZE,
    act_dim: int = ACTION_SIZE,
    verify: bool = True,
) -> tuple[Transitions, Normalizer, dict[str, Any]]:
    """`load_transitions` straight onto the device, a block of `block_steps` rows at a time, so
    that host memory stays O(block) instead of O(dataset); the same checks, the same values.
    The info dict holds `seeds`, `episode_lengths`, `episode_starts`, `action_min`,
    `action_max`, `metadata`, `path`. With `critic_observation` ("clean" or "noisy") the table
    also holds that kind as `critic_observations` (what the critics see), and the info dict its
    normaliser as `critic_normalizer`."""
    table = DeviceTable(observation=observation, critic_observation=critic_observation,
                        device=device, block_steps=block_steps, obs_dim=obs_dim, act_dim=act_dim)
    ds = _open_checked(path, obs_dim, act_dim)
    for _, seed, arrays in _checked_episodes(ds, obs_dim, act_dim, verify, False):
        table.add(arrays, seed)
    return table._from(ds)
