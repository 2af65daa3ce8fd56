"""dockjax.data.reader: the Minari round trip, flat and device loading, statistics and corruption."""

import json

import h5py
import jax
import minari
import numpy as np
import pytest

from dockjax import data, normalization
from dockjax.rollout import REWARD_TERMS
from tests.data.synthetic import (
    ACT,
    DATASET_ID,
    EPISODES,
    SEEDS,
    B,
    expected_truncations,
)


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



def test_table_rejects_a_bad_block():
    with pytest.raises(ValueError, match="block_steps"):
        data.DeviceTable(block_steps=0)
    with pytest.raises(ValueError, match="observation"):
        data.DeviceTable(observation="raw")


