"""dockjax.data.writer: streaming, resuming and sealing a dataset while it is written."""

import threading

import h5py
import jax
import numpy as np
import pytest

from dockjax import data
from tests.data.synthetic import EPISODES, SEEDS, make_traj, until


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


