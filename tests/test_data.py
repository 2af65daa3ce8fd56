"""Minari round trip, flat loading, statistics and corruption detection of dockjax.data."""

import json
import shutil
import threading
import time

import h5py
import jax
import minari
import numpy as np
import pytest

from dockjax import data, normalization
from dockjax.data import transitions
from dockjax.rollout import REWARD_TERMS, Trajectory

T, B, OBS, ACT = 12, 5, 42, 8
# (length, terminated, truncated) at the last valid step. Env 0 is still running when the
# buffer ends: the writer stores it as truncated there.
EPISODES = [(12, 0, 0), (5, 1, 0), (8, 0, 1), (1, 1, 0), (12, 1, 0)]
SEEDS = np.array([101, 7, 3_000_000_123, 0, 42], np.int64)
DATASET_ID = "dockjax/test-expert-v0"


def make_traj(rng, episodes=EPISODES, num_t=T):
    """A numpy `Trajectory` whose next_obs[t] == obs[t+1] inside episodes, garbage after them."""
    batch = len(episodes)
    seq = rng.normal(size=(num_t + 1, batch, OBS)).astype(np.float32)
    clean_seq = rng.normal(size=(num_t + 1, batch, OBS)).astype(np.float32)
    lengths = np.array([e[0] for e in episodes])
    valid = np.arange(num_t)[:, None] < lengths[None]
    obs, nxt = seq[:-1].copy(), seq[1:].copy()
    cobs, cnxt = clean_seq[:-1].copy(), clean_seq[1:].copy()
    for a in (obs, nxt, cobs, cnxt):  # frozen-state padding must never reach the file
        a[~valid] = rng.normal(size=(int((~valid).sum()), OBS))
    terminated = np.zeros((num_t, batch), np.float32)
    truncated = np.zeros((num_t, batch), np.float32)
    for i, (length, term, trunc) in enumerate(episodes):
        terminated[length - 1, i] = term
        truncated[length - 1, i] = trunc
    f32 = lambda *s: rng.normal(size=s).astype(np.float32)
    return Trajectory(
        obs=obs,
        clean_obs=cobs,
        action=f32(num_t, batch, ACT),
        reward=f32(num_t, batch),
        terms={t: f32(num_t, batch) for t in REWARD_TERMS},
        next_obs=nxt,
        next_clean_obs=cnxt,
        terminated=terminated,
        truncated=truncated,
        success=(rng.random((num_t, batch)) < 0.3).astype(np.float32),
        failure=rng.integers(0, 4, (num_t, batch)).astype(np.int32),
        depth=f32(num_t, batch),
        lateral=f32(num_t, batch),
        contact_wrench=f32(num_t, batch, 6),
        valid=valid,
    )


def expected_truncations(episodes=EPISODES, num_t=T):
    out = []
    for length, term, trunc in episodes:
        tr = np.zeros(length, bool)
        tr[-1] = bool(trunc) or (length == num_t and not term)
        out.append(tr)
    return out


@pytest.fixture(scope="module")
def traj():
    return make_traj(np.random.default_rng(0))


@pytest.fixture(scope="module")
def written(traj, tmp_path_factory):
    """The test dataset where minari.load_dataset(DATASET_ID) looks under MINARI_DATASETS_PATH."""
    root = tmp_path_factory.mktemp("minari")
    path = root / DATASET_ID
    data.write_minari(path, traj, SEEDS, dataset_id=DATASET_ID, env_config={"noise": True, "dt": 0.01})
    return root, path


@pytest.fixture
def copy(written, tmp_path):
    """A private copy to corrupt."""
    dst = tmp_path / "ds"
    shutil.copytree(written[1], dst)
    return dst


def test_minari_load_dataset_round_trip_bit_for_bit(traj, written, monkeypatch):
    root, path = written
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset(DATASET_ID)
    lengths = [e[0] for e in EPISODES]
    assert ds.total_episodes == B and ds.total_steps == sum(lengths)
    assert ds.spec.dataset_id == DATASET_ID and ds.env_spec is None
    assert set(ds.observation_space.spaces) == {"noisy", "clean"}
    assert ds.action_space.shape == (ACT,)
    assert DATASET_ID in minari.list_local_datasets()
    truncs = expected_truncations()
    for i, ep in enumerate(ds.iterate_episodes()):
        n = lengths[i]
        for key, o, nx in (
            ("noisy", traj.obs, traj.next_obs),
            ("clean", traj.clean_obs, traj.next_clean_obs),
        ):
            want = np.concatenate([o[:n, i], nx[n - 1 : n, i]])
            assert ep.observations[key].dtype == np.float32
            np.testing.assert_array_equal(ep.observations[key], want)
        np.testing.assert_array_equal(ep.actions, traj.action[:n, i])
        np.testing.assert_array_equal(ep.rewards, traj.reward[:n, i])
        assert ep.actions.dtype == ep.rewards.dtype == np.float32
        np.testing.assert_array_equal(ep.terminations, traj.terminated[:n, i] > 0)
        np.testing.assert_array_equal(ep.truncations, truncs[i])
        for t in REWARD_TERMS:
            np.testing.assert_array_equal(ep.infos[t], traj.terms[t][:n, i])
        np.testing.assert_array_equal(ep.infos["contact_wrench"], traj.contact_wrench[:n, i])
        np.testing.assert_array_equal(ep.infos["failure"], traj.failure[:n, i])
        np.testing.assert_array_equal(ep.infos["success"], traj.success[:n, i] > 0)
        np.testing.assert_array_equal(ep.infos["depth"], traj.depth[:n, i])
        np.testing.assert_array_equal(ep.infos["lateral"], traj.lateral[:n, i])
    metas = list(ds.storage.get_episode_metadata(range(B)))
    assert [m["seed"] for m in metas] == SEEDS.tolist()
    assert [int(m["total_steps"]) for m in metas] == lengths
    # The data directory alone loads too (no MINARI_DATASETS_PATH needed).
    assert minari.MinariDataset(path / "data").total_steps == sum(lengths)


def test_load_transitions_flat(traj, written):
    _, path = written
    tr, norm, info = data.load_transitions(path, with_infos=True)
    lengths = np.array([e[0] for e in EPISODES])
    mask = traj.valid.T  # episode-major order, as stored
    take = lambda a: np.swapaxes(a, 0, 1)[mask]
    assert tr.size == lengths.sum()
    np.testing.assert_array_equal(tr.observations, take(traj.obs))
    np.testing.assert_array_equal(tr.next_observations, take(traj.next_obs))
    np.testing.assert_array_equal(info["clean_observations"], take(traj.clean_obs))
    np.testing.assert_array_equal(info["next_clean_observations"], take(traj.next_clean_obs))
    np.testing.assert_array_equal(tr.actions, take(traj.action))
    np.testing.assert_array_equal(tr.rewards, take(traj.reward))
    np.testing.assert_array_equal(tr.terminated, take(traj.terminated))
    np.testing.assert_array_equal(tr.truncated, np.concatenate(expected_truncations()).astype(np.float32))
    np.testing.assert_array_equal(info["infos"]["contact_wrench"], take(traj.contact_wrench))
    np.testing.assert_array_equal(info["seeds"], SEEDS)
    np.testing.assert_array_equal(info["episode_lengths"], lengths)
    for s, n in zip(info["episode_starts"], lengths, strict=True):
        np.testing.assert_array_equal(tr.next_observations[s : s + n - 1], tr.observations[s + 1 : s + n])
        assert tr.terminated[s : s + n - 1].sum() == tr.truncated[s : s + n - 1].sum() == 0
        assert tr.terminated[s + n - 1] + tr.truncated[s + n - 1] == 1
    assert tr.observations.dtype == tr.rewards.dtype == tr.terminated.dtype == np.float32
    # Clean observations in the transitions, with their own statistics.
    tr_c, norm_c, _ = data.load_transitions(path, observation="clean", verify=False)
    np.testing.assert_array_equal(tr_c.observations, take(traj.clean_obs))
    assert norm.eps == norm_c.eps == normalization.DEFAULT_EPS


def test_normalization_stats_match_numpy(traj, written):
    _, path = written
    _, norm, info = data.load_transitions(path, verify=False)
    v = traj.valid
    obs, act = traj.obs[v].astype(np.float64), traj.action[v].astype(np.float64)
    stats = data.read_stats(path)
    np.testing.assert_allclose(stats["obs_mean"], obs.mean(0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(stats["obs_std"], obs.std(0), rtol=1e-12)
    np.testing.assert_allclose(stats["act_mean"], act.mean(0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(stats["act_std"], act.std(0), rtol=1e-12)
    np.testing.assert_allclose(
        stats["clean_obs_std"], traj.clean_obs[v].astype(np.float64).std(0), rtol=1e-12
    )
    np.testing.assert_allclose(np.asarray(norm.obs_std), obs.std(0).astype(np.float32), rtol=1e-6)
    np.testing.assert_array_equal(info["action_min"], traj.action[v].min(0))
    np.testing.assert_array_equal(info["action_max"], traj.action[v].max(0))
    ref = normalization.from_data(traj.obs[v], traj.action[v])
    np.testing.assert_allclose(np.asarray(norm.obs_mean), np.asarray(ref.obs_mean), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(norm.act_std), np.asarray(ref.act_std), rtol=1e-6)


def test_read_normalizer_matches_the_loaded_one(written):
    _, path = written
    for obs in ("noisy", "clean"):
        _, loaded, _ = data.load_transitions(path, observation=obs)
        alone = data.read_normalizer(path, observation=obs)
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(loaded), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="observation"):
        data.read_normalizer(path, observation="raw")


def test_load_keeps_only_the_observation_kind_asked_for(written):
    _, written = written
    full, _, info = data.load_transitions(written, observation="noisy")
    half, norm, info_half = data.load_transitions(written, observation="noisy", keep=("noisy",))
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(half), strict=True):
        np.testing.assert_array_equal(a, b)
    assert "clean_observations" not in info_half and set(info_half["observations"]) == {"noisy"}
    want = info["normalizers"]["noisy"].obs_mean
    np.testing.assert_array_equal(np.asarray(norm.obs_mean), np.asarray(want))
    _, _, clean = data.load_transitions(written, observation="clean", keep=("clean",))
    np.testing.assert_array_equal(clean["clean_observations"], info["clean_observations"])
    with pytest.raises(ValueError, match="keep"):
        data.load_transitions(written, observation="clean", keep=("noisy",))


def test_writer_streams_several_batches(tmp_path):
    rng = np.random.default_rng(1)
    first, second = make_traj(rng), make_traj(rng, [(3, 1, 0), (7, 0, 1)], num_t=7)
    path = tmp_path / "two"
    with data.DatasetWriter(path) as w:
        w.append(first, SEEDS)
        w.append(second, np.array([5, 6]))
    tr, norm, info = data.load_transitions(path)
    assert tr.size == sum(e[0] for e in EPISODES) + 10
    np.testing.assert_array_equal(info["seeds"], np.concatenate([SEEDS, [5, 6]]))
    all_obs = np.concatenate([first.obs[first.valid], second.obs[second.valid]]).astype(np.float64)
    np.testing.assert_allclose(data.read_stats(path)["obs_std"], all_obs.std(0), rtol=1e-12)


@pytest.mark.parametrize("critic_observation", [None, "clean"])
def test_table_gathered_while_writing_equals_the_device_load(tmp_path, critic_observation):
    """The rows a writer hands over as it writes (two batches, blocks that episodes straddle)
    are the device loader's rows of the dataset written, with its normalisers and info."""
    rng = np.random.default_rng(4)
    batches = [make_traj(rng), make_traj(rng, [(3, 1, 0), (7, 0, 1)], num_t=7)]
    kinds = {"observation": "noisy", "critic_observation": critic_observation}
    table = data.DeviceTable(block_steps=4, **kinds)
    path = tmp_path / "kept"
    with data.DatasetWriter(path, on_episode=table.add) as w:
        w.append(batches[0], SEEDS)
        w.append(batches[1], np.array([5, 6]))
    kept, knorm, kinfo = table.result(path)
    dev, dnorm, dinfo = data.load_transitions_to_device(path, block_steps=7, **kinds)
    assert (kept.critic_observations is None) == (critic_observation is None)
    for a, b in zip(jax.tree.leaves((dev, dnorm)), jax.tree.leaves((kept, knorm)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert set(kinfo) == set(dinfo)
    for k in ("seeds", "episode_lengths", "episode_starts", "action_min", "action_max"):
        np.testing.assert_array_equal(kinfo[k], dinfo[k])
    if critic_observation is not None:
        np.testing.assert_array_equal(np.asarray(kinfo["critic_normalizer"].obs_mean),
                                      np.asarray(dinfo["critic_normalizer"].obs_mean))


def test_table_of_a_resumed_writer_is_not_the_dataset(tmp_path):
    """A writer that continued a partial dataset saw only the episodes it wrote: its table
    gives None (the caller loads the dataset) rather than a table missing episodes."""
    rng = np.random.default_rng(6)
    batches = [make_traj(rng), make_traj(rng)]
    path = tmp_path / "resumed"
    with pytest.raises(_Kill):  # killed after its first batch: the partial state is saved
        with data.DatasetWriter(path, resume_key="k") as w:
            w.append(batches[0], SEEDS)
            raise _Kill
    table = data.DeviceTable()
    with data.DatasetWriter(path, resume_key="k", on_episode=table.add) as w:
        assert w.episodes_written == len(SEEDS)
        w.append(batches[1], SEEDS + 10)
    assert table.result(path) is None
    full = data.DeviceTable()
    with data.DatasetWriter(tmp_path / "whole", on_episode=full.add) as w:
        for b, sd in zip(batches, [SEEDS, SEEDS + 10], strict=True):
            w.append(b, sd)
    assert full.result(tmp_path / "whole") is not None


def test_an_episode_hook_runs_in_order_and_its_error_reaches_append(tmp_path):
    """`on_episode` runs beside the writing: in episode order, all of it done when `append`
    returns, and an exception it raised is raised by `append`."""
    rng = np.random.default_rng(8)
    seen = []
    with data.DatasetWriter(tmp_path / "ordered", on_episode=lambda a, s: seen.append(s)) as w:
        w.append(make_traj(rng), SEEDS)
        assert seen == SEEDS.tolist()

    def failing(arrays, seed):
        if seed == SEEDS[1]:
            raise RuntimeError(f"episode {seed} refused")

    with pytest.raises(RuntimeError, match=f"episode {SEEDS[1]} refused"):
        with data.DatasetWriter(tmp_path / "failing", on_episode=failing) as w:
            w.append(make_traj(rng), SEEDS)


def until(condition, what: str, seconds: float = 60.0) -> None:
    """Return once `condition()` holds (a guard against hanging, not a timing)."""
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, f"never {what}"
        time.sleep(0.002)


def _held_writes(monkeypatch) -> threading.Event:
    """An event that the writers' HDF5 writes wait for (until it is set)."""
    gate, real = threading.Event(), data.DatasetWriter._write_group

    def held(self, *args):
        assert gate.wait(30)
        real(self, *args)

    monkeypatch.setattr(data.DatasetWriter, "_write_group", held)
    return gate


def test_a_sealed_table_serves_before_the_files_are_written(tmp_path, monkeypatch):
    """With `wait=False` a writer's appends return while its HDF5 writes are held: its table,
    sealed with the writer's statistics and metadata, gives the rows, normalisers and info of
    the dataset that the files hold once `close` has waited for them."""
    gate = _held_writes(monkeypatch)
    rng = np.random.default_rng(9)
    batches = [make_traj(rng), make_traj(rng, [(3, 1, 0), (7, 0, 1)], num_t=7)]
    kinds = {"observation": "noisy", "critic_observation": "clean"}
    table, path = data.DeviceTable(block_steps=4, **kinds), tmp_path / "held"
    w = data.DatasetWriter(path, on_episode=table.add)
    w.append(batches[0], SEEDS, wait=False)
    w.append(batches[1], np.array([5, 6]), wait=False)
    assert table.stats is None
    table.seal(path, w.stats(), w.metadata())
    kept, knorm, kinfo = table.result(path)
    assert not (path / data.PARTIAL_FILE).exists()  # not one write done yet
    gate.set()
    meta = w.close()
    dev, dnorm, dinfo = data.load_transitions_to_device(path, **kinds)
    for a, b in zip(jax.tree.leaves((dev, dnorm)), jax.tree.leaves((kept, knorm)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in ("seeds", "episode_lengths", "episode_starts", "action_min", "action_max"):
        np.testing.assert_array_equal(kinfo[k], dinfo[k])
    np.testing.assert_array_equal(np.asarray(kinfo["critic_normalizer"].obs_std),
                                  np.asarray(dinfo["critic_normalizer"].obs_std))
    assert kinfo["metadata"] == {k: v for k, v in meta.items() if k != "dataset_size"}
    stats = data.read_stats(path)
    assert stats.keys() == table.stats.keys()
    for k in stats:
        np.testing.assert_array_equal(stats[k], table.stats[k])


def test_an_abandoned_writer_leaves_its_last_written_append_to_resume(tmp_path, monkeypatch):
    """`abandon` with writes queued stops them after the one in progress: the partial dataset
    is that of the last append whose writes were all done, and a writer opened again continues
    it to the dataset of one that never stopped."""
    rng = np.random.default_rng(10)
    batches = [make_traj(rng), make_traj(rng)]
    seeds = [SEEDS, SEEDS + 10]
    with data.DatasetWriter(tmp_path / "whole", resume_key="k") as w:
        for b, sd in zip(batches, seeds, strict=True):
            w.append(b, sd)
    real = data.DatasetWriter._write_group
    writes = []

    def counted(self, eid, *args):
        writes.append(eid)
        if eid >= len(SEEDS) and self is w:  # the second append's, held until the abandon
            until(lambda: self.abandoned, "abandoned")
        real(self, eid, *args)

    monkeypatch.setattr(data.DatasetWriter, "_write_group", counted)
    cut = tmp_path / "cut"
    w = data.DatasetWriter(cut, resume_key="k")
    w.append(batches[0], seeds[0])  # written and saved
    w.append(batches[1], seeds[1], wait=False)
    w.abandon()
    assert writes == list(range(len(SEEDS) + 1))  # the held write finished, the rest skipped
    assert not (cut / data.DATA_DIR / data.METADATA_FILE).exists()
    again = data.DatasetWriter(cut, resume_key="k")
    assert again.episodes_written == len(SEEDS)
    again.append(batches[1], seeds[1])
    again.close()
    _files_equal(tmp_path / "whole", cut)


def test_a_failed_write_reaches_the_next_call(tmp_path, monkeypatch):
    """An HDF5 write that fails in the write thread is raised by the writer's next call, and
    the episodes queued after it are not written."""
    rng = np.random.default_rng(11)
    real = data.DatasetWriter._write_group

    def failing(self, eid, *args):
        if eid == 1:
            raise OSError("disk full")
        real(self, eid, *args)

    monkeypatch.setattr(data.DatasetWriter, "_write_group", failing)
    w = data.DatasetWriter(tmp_path / "failing")
    w.append(make_traj(rng), SEEDS, wait=False)
    with pytest.raises(OSError, match="disk full"):
        w.close()
    with h5py.File(tmp_path / "failing" / data.DATA_DIR / "main_data.hdf5", "r") as f:
        assert list(f.keys()) == ["episode_0"]


def test_table_rejects_a_bad_block():
    with pytest.raises(ValueError, match="block_steps"):
        data.DeviceTable(block_steps=0)
    with pytest.raises(ValueError, match="observation"):
        data.DeviceTable(observation="raw")


def _files_equal(a, b):
    """Same episodes, metadata (less the size, which HDF5 free-space reuse may change) and stats."""
    ta, na, ia = data.load_transitions(a)
    tb, nb, ib = data.load_transitions(b)
    for x, y in zip(jax.tree.leaves((ta, na)), jax.tree.leaves((tb, nb)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(ia["seeds"], ib["seeds"])
    sa, sb = data.read_stats(a), data.read_stats(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(np.asarray(sa[k]), np.asarray(sb[k]), err_msg=k)
    ma, mb = data.read_metadata(a), data.read_metadata(b)
    ma.pop("dataset_size"), mb.pop("dataset_size")
    assert ma == mb


class _Kill(Exception):
    pass


def test_writer_resumes_a_killed_dataset_exactly(tmp_path):
    """Killed during its third batch (half of that batch's episodes already in the file), a
    writer reopened with the same resume key drops the partial batch, continues after the
    second, and ends with the same dataset as a writer that was never stopped."""
    rng = np.random.default_rng(3)
    batches = [make_traj(rng), make_traj(rng, [(3, 1, 0), (7, 0, 1)], num_t=7), make_traj(rng)]
    seeds = [SEEDS, np.array([5, 6]), SEEDS + 10]
    whole = tmp_path / "whole"
    with data.DatasetWriter(whole, resume_key="k") as w:
        for b, sd in zip(batches, seeds, strict=True):
            w.append(b, sd)

    cut = tmp_path / "cut"
    real_save = data.DatasetWriter._save_state
    calls = []

    def save_then_maybe_die(self, state):
        calls.append(state["episodes"])
        if len(calls) == 3:  # the third batch is in the file, but its state is never saved
            raise _Kill
        real_save(self, state)

    data.DatasetWriter._save_state = save_then_maybe_die
    try:
        with pytest.raises(_Kill):
            with data.DatasetWriter(cut, resume_key="k") as w:
                for b, sd in zip(batches, seeds, strict=True):
                    w.append(b, sd)
    finally:
        data.DatasetWriter._save_state = real_save
    assert not (cut / data.DATA_DIR / data.METADATA_FILE).exists()  # not loadable half-written
    with pytest.raises((data.DatasetError, FileNotFoundError, OSError)):
        data.read_metadata(cut)

    w = data.DatasetWriter(cut, resume_key="k")
    done = w.episodes_written
    assert done == len(SEEDS) + 2
    np.testing.assert_array_equal(w.seeds, np.concatenate(seeds[:2]))
    w.append(batches[2], seeds[2])
    w.close()
    assert not (cut / data.PARTIAL_FILE).exists()
    _files_equal(whole, cut)


def test_writer_starts_over_under_another_key(tmp_path):
    rng = np.random.default_rng(4)
    first, second = make_traj(rng), make_traj(rng)
    path = tmp_path / "d"
    w = data.DatasetWriter(path, resume_key={"seed": 0})
    w.append(first, SEEDS)
    w._file.close()  # a kill: no close(), the partial state stays
    for other in ({"seed": 1}, None):
        w2 = data.DatasetWriter(path, resume_key=other, overwrite=True)
        assert w2.episodes_written == 0
        w2._file.close()
    with pytest.raises(ValueError, match="overwrite"):  # no key and no overwrite: refused
        data.DatasetWriter(path)
    w3 = data.DatasetWriter(path, resume_key={"seed": 0})
    assert w3.episodes_written == 0  # the partial file of {"seed": 0} was replaced above
    w3.append(second, SEEDS)
    w3.close()
    _, _, info = data.load_transitions(path)
    assert len(info["episode_lengths"]) == len(SEEDS)


def test_writer_rejects_inconsistent_trajectories(traj, tmp_path):
    holes = traj.valid.copy()
    holes[2, 0] = False
    with pytest.raises(ValueError, match="prefix"):
        data.write_minari(tmp_path / "a", traj.replace(valid=holes), SEEDS)
    bad_next = traj.next_obs.copy()
    bad_next[0, 1] += 1.0
    with pytest.raises(ValueError, match="next_obs"):
        data.write_minari(tmp_path / "b", traj.replace(next_obs=bad_next), SEEDS)
    with pytest.raises(ValueError, match="seeds"):
        data.write_minari(tmp_path / "c", traj, SEEDS[:3])
    with pytest.raises(ValueError, match="exists"):
        data.write_minari(tmp_path / "d", traj, SEEDS)
        data.write_minari(tmp_path / "d", traj, SEEDS)


def _truncate_hdf5(p):
    f = p / "data" / "main_data.hdf5"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _alter_value(p):
    with h5py.File(p / "data" / "main_data.hdf5", "r+") as f:
        f["episode_2/actions"][3, 1] += 1.0


def _alter_info(p):
    with h5py.File(p / "data" / "main_data.hdf5", "r+") as f:
        f["episode_4/infos/depth"][0] += 1.0


def _short_rewards(p):
    with h5py.File(p / "data" / "main_data.hdf5", "r+") as f:
        r = f["episode_1/rewards"][()]
        del f["episode_1/rewards"]
        f["episode_1"].create_dataset("rewards", data=r[:-1])


def _broken_chunk(p):
    """Zeros over the start of one deflate stream: the chunk no longer inflates."""
    f = p / "data" / "main_data.hdf5"
    with h5py.File(f, "r") as h:
        at = h["episode_3/actions"].id.get_chunk_info(0).byte_offset
    with open(f, "r+b") as raw:
        raw.seek(at)
        raw.write(b"\0\0\0\0")


def _edit_metadata(p):
    m = p / "data" / "metadata.json"
    meta = json.loads(m.read_text())
    meta["total_steps"] += 1
    m.write_text(json.dumps(meta))


def _bad_stats_shape(p):
    s = p / data.STATS_FILE
    with np.load(s) as z:
        stats = dict(z)
    stats["obs_mean"] = stats["obs_mean"][:40]
    np.savez(s, **stats)


@pytest.mark.parametrize(
    "corrupt, kwargs, match",
    [
        (_truncate_hdf5, {}, r"main_data\.hdf5.*(truncated|corrupt)"),
        (lambda p: (p / "data" / "metadata.json").unlink(), {}, r"metadata\.json.*missing"),
        (lambda p: (p / "data" / "main_data.hdf5").unlink(), {}, r"main_data\.hdf5: missing"),
        (_alter_value, {}, r"main_data\.hdf5:/episode_2: content checksum mismatch"),
        (_alter_info, {"with_infos": True}, r"episode_4: content checksum mismatch .*episode_infos_sha256"),
        (_short_rewards, {}, r"episode_1/rewards: 4 rows, expected 5"),
        (_broken_chunk, {}, r"main_data\.hdf5:/episode_3: unreadable data"),
        (
            _edit_metadata,
            {},
            r"dockjax_stats\.npz: describes 5 episodes / 38 steps but .*metadata\.json says 5 / 39",
        ),
        (lambda p: (p / data.STATS_FILE).unlink(), {}, r"dockjax_stats\.npz: missing"),
        (_bad_stats_shape, {}, r"dockjax_stats\.npz: field 'obs_mean' has shape \(40,\)"),
        (lambda p: None, {"obs_dim": 40}, r"metadata\.json: observation_space\['clean'\] has shape \[42\]"),
        (lambda p: None, {"act_dim": 4}, r"metadata\.json: action_space has shape \[8\]"),
    ],
    ids=[
        "truncated-hdf5",
        "no-metadata",
        "no-hdf5",
        "altered-value",
        "altered-info",
        "length-mismatch",
        "broken-chunk",
        "total-steps",
        "no-stats",
        "stats-shape",
        "obs-dim",
        "act-dim",
    ],
)
def test_corruption_is_reported(copy, corrupt, kwargs, match):
    corrupt(copy)
    with pytest.raises(data.DatasetError, match=match) as err:
        data.load_transitions(copy, **kwargs)
    assert str(copy) in str(err.value)
    if "with_infos" not in kwargs:  # the device loader runs the same checks
        with pytest.raises(data.DatasetError, match=match):
            data.load_transitions_to_device(copy, block_steps=4, **kwargs)


@pytest.mark.parametrize("block_steps", [1, 4, 7, 10_000])
@pytest.mark.parametrize("observation", ["noisy", "clean"])
def test_device_loader_equals_the_host_loader(written, observation, block_steps):
    """Blocks of any size, episodes straddling them: the same transitions, normaliser, seeds."""
    _, path = written
    host, hnorm, hinfo = data.load_transitions(path, observation=observation)
    dev, dnorm, dinfo = data.load_transitions_to_device(path, observation=observation,
                                                        block_steps=block_steps)
    assert isinstance(dev.observations, jax.Array)
    for a, b in zip(jax.tree.leaves((host, hnorm)), jax.tree.leaves((dev, dnorm)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in ("seeds", "episode_lengths", "episode_starts", "action_min", "action_max"):
        np.testing.assert_array_equal(hinfo[k], dinfo[k])


@pytest.mark.parametrize("block_steps", [4, 10_000])
def test_device_loader_adds_the_critics_clean_observations(written, block_steps):
    """The actor's noisy rows and the critics' clean ones side by side, each with its own
    normaliser: what the offline learners train on."""
    _, path = written
    _, _, hinfo = data.load_transitions(path, observation="noisy")
    dev, dnorm, dinfo = data.load_transitions_to_device(
        path, observation="noisy", critic_observation="clean", block_steps=block_steps)
    np.testing.assert_array_equal(np.asarray(dev.observations), hinfo["observations"]["noisy"])
    np.testing.assert_array_equal(np.asarray(dev.critic_observations), hinfo["clean_observations"])
    np.testing.assert_array_equal(np.asarray(dev.next_critic_observations),
                                  hinfo["next_clean_observations"])
    clean = hinfo["normalizers"]["clean"]
    np.testing.assert_array_equal(np.asarray(dinfo["critic_normalizer"].obs_mean), clean.obs_mean)
    assert not np.array_equal(np.asarray(dinfo["critic_normalizer"].obs_mean),
                              np.asarray(dnorm.obs_mean))


def test_device_loader_rejects_a_bad_block(written):
    with pytest.raises(ValueError, match="block_steps"):
        data.load_transitions_to_device(written[1], block_steps=0)


def test_every_array_is_one_deflated_chunk(written):
    """Ordinary shuffle + deflate datasets (any HDF5 reader undoes them), each one chunk."""
    with h5py.File(written[1] / "data" / "main_data.hdf5", "r") as f:
        ep = f["episode_0"]
        for d in (ep["observations/noisy"], ep["actions"], ep["infos/contact_wrench"], ep["infos/success"]):
            assert d.compression == "gzip" and d.shuffle and not d.fletcher32, d.name
            assert d.chunks == d.shape, d.name


def test_arrays_laid_out_by_another_writer_read_the_same(written, copy):
    """Datasets not laid out as the writer lays them out (other filters, several chunks,
    contiguous) are read through HDF5's own filters: the same values, the digests still hold."""
    with h5py.File(copy / "data" / "main_data.hdf5", "r+") as f:
        for key, layout in [("episode_0/actions", dict(compression="lzf")),
                            ("episode_1/observations/noisy", dict(chunks=(2, 42), compression="gzip",
                                                                  shuffle=True)),
                            ("episode_2/rewards", {})]:
            values = f[key][()]
            del f[key]
            f.create_dataset(key, data=values, **layout)
    want, _, _ = data.load_transitions(written[1])
    got, _, _ = data.load_transitions(copy)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)


def _table(n=40, seed=5):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    return transitions.make(f(n, OBS), f(n, ACT), f(n), f(n, OBS), np.zeros(n),
                            critic_observations=f(n, OBS), next_critic_observations=f(n, OBS))


def test_transitions_make_checks_and_casts():
    tr = _table()
    assert tr.size == 40 and tr.obs_dim == OBS and tr.act_dim == ACT
    assert tr.truncated.dtype == np.float32 and not np.asarray(tr.truncated).any()
    np.testing.assert_array_equal(np.asarray(transitions.critic_inputs(tr)[0]),
                                  np.asarray(tr.critic_observations))
    plain = tr.replace(critic_observations=None, next_critic_observations=None)
    assert transitions.critic_inputs(plain)[1] is plain.next_observations
    with pytest.raises(AssertionError):  # one field a row short
        transitions.make(tr.observations, tr.actions, tr.rewards[:-1], tr.next_observations,
                         tr.terminated)
    with pytest.raises(ValueError, match="give both or neither"):
        transitions.check(tr.replace(next_critic_observations=None))


def test_normalize_maps_inputs_and_leaves_rewards():
    tr = _table()
    actor_nz = normalization.from_data(np.asarray(tr.observations), np.asarray(tr.actions))
    critic_nz = normalization.from_data(np.asarray(tr.critic_observations), np.asarray(tr.actions))
    out = transitions.normalize(tr, actor_nz, critic_nz)
    np.testing.assert_allclose(np.asarray(out.observations).mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.critic_observations).mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.actions).std(0), 1.0, atol=1e-2)
    np.testing.assert_array_equal(np.asarray(out.rewards), np.asarray(tr.rewards))
    # Without their own statistics the critics' rows take the actor's.
    same = transitions.normalize(tr, actor_nz)
    np.testing.assert_array_equal(np.asarray(same.critic_observations),
                                  np.asarray(actor_nz.normalize_obs(tr.critic_observations)))


def test_sample_draws_whole_rows():
    tr = _table()
    batch = transitions.sample(tr, jax.random.PRNGKey(3), 64)
    assert batch.size == 64
    rows = np.asarray(tr.observations)
    idx = [int(np.flatnonzero((rows == o).all(1))[0]) for o in np.asarray(batch.observations)]
    for field in ("actions", "rewards", "next_observations", "critic_observations"):
        np.testing.assert_array_equal(np.asarray(getattr(batch, field)),
                                      np.asarray(getattr(tr, field))[idx], err_msg=field)
    again = transitions.sample(tr, jax.random.PRNGKey(3), 64)
    np.testing.assert_array_equal(np.asarray(again.actions), np.asarray(batch.actions))
