import json
import logging
import os
import shutil
import threading
import time

import jax
import numpy as np
import pytest

from dockjax import normalization, sharding
from dockjax.agents import offline_train, td3bc
from dockjax.data import transitions as table
from dockjax.training import checkpoint, loop

CHUNK, TOTAL = 20, 100


def _config(**overrides):
    c = td3bc.default_config()
    c.hidden_sizes, c.batch_size = (32, 32), 64
    c.update(overrides)
    return c


def _quiet(*_args, **_kwargs):
    pass


def _run(workdir, data, total, config=None, normalizer=None, transitions=None, **kw):
    nz = normalizer or normalization.from_data(data.observations, data.actions)
    return offline_train.run(
        "td3bc", config or _config(), transitions or data.transitions(), nz, str(workdir),
        total_updates=total, chunk_updates=CHUNK, print_fn=kw.pop("print_fn", _quiet), **kw,
    )


def _leaves(state):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]


def _assert_states_equal(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(x, y)


def _steps(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line)["step"] for line in f]


@pytest.fixture(scope="module")
def reference(linear_data, tmp_path_factory):
    """An uninterrupted run, the baseline for every resume scenario."""
    workdir = tmp_path_factory.mktemp("uninterrupted")
    evals = []
    state = _run(workdir, linear_data, TOTAL, eval_every=2,
                 eval_fn=lambda p, nz: evals.append(1) or time.sleep(0.02) or 0.25)
    return workdir, state, len(evals)


def test_run_logs_and_checkpoints(reference):
    workdir, state, n_evals = reference
    assert int(state.step) == TOTAL
    assert _steps(workdir) == [20, 40, 60, 80, 100]
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    assert {"critic_loss", "actor_loss", "q_mean", "updates_per_s"} <= set(records[-1])
    # Evaluated every 2nd chunk plus the final one.
    assert n_evals == 3 and records[1]["eval/success"] == 0.25 and "eval/success" not in records[0]
    # Each evaluation's own seconds, so that the learner's time can be told from the run's.
    assert records[1]["eval/seconds"] >= 0.02 and "eval/seconds" not in records[0]
    mngr = checkpoint.checkpoint_manager(str(workdir))
    assert mngr.latest_step() == TOTAL and len(mngr.all_steps()) == 3
    mngr.close()


def test_checkpoint_roundtrip_restores_identical_actions(reference, linear_data):
    workdir, state, _ = reference
    nz = normalization.from_data(linear_data.observations, linear_data.actions)
    tr = table.normalize(linear_data.transitions(), nz)
    low, high = offline_train.action_range(tr.actions)
    template = td3bc.init(_config(), jax.random.PRNGKey(123), 6, 3, nz, low, high)
    mngr = checkpoint.checkpoint_manager(str(workdir))
    restored = checkpoint.restore_checkpoint(mngr, "td3bc", _config(), template, nz, seed=0)
    mngr.close()
    _assert_states_equal(restored, state)
    actor = td3bc._actor(_config(), 3)
    a = actor.apply({"params": state.actor_params}, tr.observations[:64])
    b = actor.apply({"params": restored.actor_params}, tr.observations[:64])
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_resume_after_lost_checkpoint_matches_uninterrupted(reference, linear_data, tmp_path):
    # Killed after the checkpoint of step 40 but before the one of step 60 became durable:
    # metrics.jsonl has a record for step 60 whose state is lost.
    _run(tmp_path, linear_data, 60, checkpoint_every=2)
    shutil.rmtree(tmp_path / "checkpoints" / "60")
    assert _steps(tmp_path) == [20, 40, 60]
    messages = []
    state = _run(tmp_path, linear_data, TOTAL, checkpoint_every=2, print_fn=messages.append)
    assert any("resuming from update 40" in m for m in messages)
    assert int(state.step) == TOTAL
    assert _steps(tmp_path) == [20, 40, 60, 80, 100]  # no restart from 0, no duplicate 60
    _assert_states_equal(state, reference[1])


def test_resume_after_crash_matches_uninterrupted(reference, linear_data, tmp_path):
    calls = []

    def crashing_eval(actor_params, normalizer):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("simulated kill")
        return 0.0

    with pytest.raises(RuntimeError, match="simulated kill"):
        _run(tmp_path, linear_data, TOTAL, eval_fn=crashing_eval, eval_every=1)
    assert checkpoint.checkpoint_manager(str(tmp_path)).latest_step() == 40
    state = _run(tmp_path, linear_data, TOTAL)
    assert int(state.step) == TOTAL
    _assert_states_equal(state, reference[1])
    # Asking for no more updates than already done is a no-op returning the final state.
    again = _run(tmp_path, linear_data, TOTAL)
    _assert_states_equal(again, state)


def _copy(reference, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(reference[0], dst)
    return dst


def test_mismatched_config_is_refused(reference, linear_data, tmp_path):
    workdir = _copy(reference, tmp_path)
    with pytest.raises(ValueError, match="alpha"):
        _run(workdir, linear_data, 2 * TOTAL, config=_config(alpha=1.0))
    with pytest.raises(ValueError, match="hidden_sizes"):
        _run(workdir, linear_data, 2 * TOTAL, config=_config(hidden_sizes=(32, 16)))
    with pytest.raises(ValueError, match="seed"):
        _run(workdir, linear_data, 2 * TOTAL, seed=1)


def test_mismatched_normalizer_or_shapes_are_refused(reference, linear_data, tmp_path):
    workdir = _copy(reference, tmp_path)
    nz = normalization.from_data(linear_data.observations, linear_data.actions)
    shifted = nz.replace(obs_mean=nz.obs_mean + 1.0)
    with pytest.raises(ValueError, match=r"normalizer\.obs_mean"):
        _run(workdir, linear_data, 2 * TOTAL, normalizer=shifted)
    with pytest.raises(ValueError, match=r"normalizer\.eps"):
        _run(workdir, linear_data, 2 * TOTAL,
             normalizer=normalization.from_data(linear_data.observations, linear_data.actions,
                                                eps=1e-2))
    # One more observation dimension: same config, different parameter shapes.
    tr = linear_data.transitions()
    def pad(x):
        return np.pad(x, ((0, 0), (0, 1)))

    wider = table.make(
        pad(tr.observations), tr.actions, tr.rewards, pad(tr.next_observations), tr.terminated,
        critic_observations=pad(tr.critic_observations),
        next_critic_observations=pad(tr.next_critic_observations),
    )
    nz_wide = normalization.from_data(wider.observations, wider.actions)
    with pytest.raises(ValueError, match=r"state/actor_params/hidden_0/kernel.*shape"):
        _run(workdir, linear_data, 2 * TOTAL, normalizer=nz_wide, transitions=wider)


# --------------------------------------------------------------------------------------------
# Data parallelism (2 devices: tests/test_sharding.py, in a process with 2 host devices)


def test_resume_on_a_one_device_mesh_matches_uninterrupted(reference, linear_data, tmp_path):
    """A run checkpointed without a mesh, resumed on a 1-device mesh: placed (replicated) on
    it and bit for bit the plain run (a 1-device mesh is the same program)."""
    mesh = sharding.data_mesh(jax.devices()[:1])
    _run(tmp_path, linear_data, 40)
    messages = []
    state = _run(tmp_path, linear_data, TOTAL, mesh=mesh, print_fn=messages.append)
    assert any("resuming from update 40" in m for m in messages)
    assert all(x.sharding == sharding.replicated(mesh) for x in jax.tree_util.tree_leaves(state))
    _assert_states_equal(state, reference[1])


def test_mesh_needs_a_divisible_batch():
    three = jax.sharding.AbstractMesh((3,), ("data",))
    with pytest.raises(ValueError, match=r"batch size 64 .* 3 devices"):
        offline_train.train_chunk(td3bc.update, _config(), None, None, 1, mesh=three)


def test_compile_chunk_builds_the_program_run_calls(linear_data, tmp_path, caplog):
    # A config no other test compiles, so the only compilation run could find is compile_chunk's.
    config = _config(hidden_sizes=(24, 16))
    tr = linear_data.transitions()
    offline_train.compile_chunk("td3bc", config, tr.obs_dim, tr.act_dim, tr.size, CHUNK)
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        _run(tmp_path, linear_data, 2 * CHUNK, config=config)
    chunk_compiles = [r for r in caplog.records if "XLA compilation of jit(_chunk)" in r.getMessage()]
    assert not chunk_compiles, chunk_compiles[0].getMessage()
    # and without it, the same run compiles its chunk (so the log check can fail)
    caplog.clear()
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        _run(tmp_path / "b", linear_data, 2 * CHUNK, config=_config(hidden_sizes=(16, 24)))
    assert any("XLA compilation of jit(_chunk)" in r.getMessage() for r in caplog.records)


@pytest.fixture(scope="module")
def second_data():
    """Another dataset, shorter than linear_data: its table is padded beside that one."""
    from tests.agents.conftest import LinearPolicyData

    return LinearPolicyData(n=3000, seed=5)


def _run_of(workdir, data, seed=0, tag=None):
    nz = normalization.from_data(data.observations, data.actions)
    return offline_train.Run(data.transitions(), nz, str(workdir), seed, tag=tag)


@pytest.fixture(scope="module")
def alone(second_data, tmp_path_factory):
    """The second dataset's run, at seed 7, alone."""
    workdir = tmp_path_factory.mktemp("alone")
    return offline_train.train("td3bc", _config(), [_run_of(workdir, second_data, 7)], TOTAL,
                               CHUNK, print_fn=_quiet)[0]


def _assert_states_close(a, b):
    # Side by side, the sums of a batch's rows may run in another order than alone.
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=2e-5)


def test_runs_side_by_side_are_the_runs_alone(reference, alone, linear_data, second_data,
                                              tmp_path):
    """Two runs on tables of different lengths and seeds, trained in one vmapped program,
    end where each ends alone; each has its own records, evaluations and checkpoints."""
    evals, lines = [], []
    runs = [_run_of(tmp_path / "a", linear_data, 0, "[a]"),
            _run_of(tmp_path / "b", second_data, 7, "[b]")]
    states = offline_train.train("td3bc", _config(), runs, TOTAL, CHUNK, eval_every=2,
                                 eval_fn=lambda p, nz: evals.append(nz) or 0.5,
                                 print_fn=lines.append)
    _assert_states_close(states[0], reference[1])
    _assert_states_close(states[1], alone)
    assert not np.allclose(_leaves(states[0])[-1], _leaves(states[1])[-1])
    for d in ("a", "b"):
        assert _steps(tmp_path / d) == [20, 40, 60, 80, 100]
    assert [nz for nz in evals[:2]] == [runs[0].normalizer, runs[1].normalizer]
    assert len(evals) == 2 * 3  # every 2nd chunk and the last, each run with its normaliser
    assert any(m.startswith("[td3bc] 2 runs' tables and states ready") for m in lines)
    assert sum(m.startswith("[b] [") and "100/100" in m for m in lines) == 1


def test_runs_at_different_updates_catch_up_to_the_runs_alone(reference, alone, linear_data,
                                                              second_data, tmp_path):
    """A run killed ahead of the other (its checkpoint at update 40, the other's none) goes
    on beside it: both advance together, then the one behind alone, each ending as alone."""
    offline_train.train("td3bc", _config(), [_run_of(tmp_path / "b", second_data, 7)],
                        2 * CHUNK, CHUNK, print_fn=_quiet)
    lines = []
    runs = [_run_of(tmp_path / "a", linear_data, 0), _run_of(tmp_path / "b", second_data, 7)]
    states = offline_train.train("td3bc", _config(), runs, TOTAL, CHUNK, print_fn=lines.append)
    assert any("resuming from update 40" in m for m in lines)
    _assert_states_close(states[0], reference[1])
    _assert_states_close(states[1], alone)
    assert _steps(tmp_path / "a") == _steps(tmp_path / "b") == [20, 40, 60, 80, 100]


def test_runs_side_by_side_are_evaluated_in_one_call(linear_data, second_data, tmp_path):
    """With `eval_runs`, the runs due at a chunk are evaluated together, and each record
    keeps its own run's result."""
    calls = []

    def eval_runs(indices, actor_params):
        calls.append((list(indices), len(actor_params)))
        return [0.25 * (i + 1) for i in indices]

    runs = [_run_of(tmp_path / "a", linear_data), _run_of(tmp_path / "b", second_data, 7)]
    offline_train.train("td3bc", _config(), runs, TOTAL, CHUNK, eval_every=2,
                        eval_runs=eval_runs, print_fn=_quiet)
    assert calls == [([0, 1], 2)] * 3  # every 2nd chunk and the last
    for d, want in (("a", 0.25), ("b", 0.5)):
        with open(tmp_path / d / "metrics.jsonl") as f:
            got = [json.loads(line).get("eval/success") for line in f]
        assert got == [None, want, None, want, want]


def test_compile_chunk_builds_the_side_by_side_program_train_calls(linear_data, second_data,
                                                                   tmp_path, caplog):
    config = _config(hidden_sizes=(20, 12))  # layers no other test compiles
    n = max(linear_data.transitions().size, second_data.transitions().size)
    offline_train.compile_chunk("td3bc", config, 6, 3, n, CHUNK, runs=2)
    runs = [_run_of(tmp_path / "a", linear_data), _run_of(tmp_path / "b", second_data, 1)]
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        offline_train.train("td3bc", config, runs, 2 * CHUNK, CHUNK, print_fn=_quiet)
    compiles = [r.getMessage() for r in caplog.records
                if "XLA compilation of jit(_side_by_side)" in r.getMessage()]
    assert not compiles, compiles[0]


def _compiled_during(caplog, fn) -> list[str]:
    caplog.clear()
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        jax.block_until_ready(fn())
    return [r.getMessage() for r in caplog.records if "compil" in r.getMessage().lower()]


def test_warm_up_compiles_the_set_up_run_does_before_its_first_chunk(caplog):
    # Layers and a table length no other test uses, so that only warm_up could have compiled.
    config, n, obs_dim, act_dim = _config(hidden_sizes=(28, 20)), 1237, 6, 3
    low, high = -np.ones(act_dim, np.float32), np.ones(act_dim, np.float32)

    def set_up(rows):
        z = jax.numpy.zeros(rows, jax.numpy.float32)
        state = td3bc.init(config, jax.random.PRNGKey(3), obs_dim, act_dim, None, low, high,
                           (-2.0, 2.0))
        return state, table.discounted_returns(z, z, z, float(config.gamma))

    offline_train.warm_up("td3bc", config, obs_dim, act_dim, n)
    assert not _compiled_during(caplog, lambda: set_up(n))
    # and a table of another length compiles its returns (so the log check can fail)
    assert _compiled_during(caplog, lambda: set_up(n + 1))


def test_overlapped_chunks_queues_ahead_except_after_an_evaluation():
    events, threads = [], []

    def run_chunk(state, n):
        events.append(f"queue {state}")
        threads.append(threading.get_ident())
        return state + n, {"m": np.float32(state)}

    def queued_within(seconds, what):
        deadline = time.monotonic() + seconds
        while what not in events and time.monotonic() < deadline:
            time.sleep(0.005)
        return what in events

    for state, metrics, n, step, seconds, evaluate in loop.overlapped_chunks(
            run_chunk, 0, 0, 4, 1, lambda s: s == 2):
        assert state == step and n == 1 and float(metrics["m"]) == step - 1 and seconds >= 0
        if step < 4:
            # The chunk after k is queued before k reaches the caller (a worker thread makes
            # the call), except after the evaluation at step 2: that one waits for the caller.
            queued_ahead = queued_within(0.5 if evaluate else 10.0, f"queue {step}")
            assert queued_ahead != evaluate, (step, events)
        events.append(f"got {step}{' eval' if evaluate else ''}")
    assert events == ["queue 0", "queue 1", "got 1", "got 2 eval", "queue 2", "queue 3", "got 3",
                      "got 4"]
    # The first chunk, which compiles, in the caller's thread; the rest in the worker.
    assert threads[0] == threading.get_ident() and threading.get_ident() not in threads[1:]
