"""The host loop: chunks up to a total, records, lines and checkpoints on their cadence, the
next chunk queued ahead, and a run's folder that a second call resumes from."""

import json
import os
import shutil
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax.training import checkpoint, loop, records
from tests.training import toys


class FakeRun:
    """What run_chunks asks of a run's files: a record written, a state saved."""

    def __init__(self):
        self.records, self.saved = [], []

    def write(self, record):
        self.records.append(dict(record))

    def save(self, state):
        self.saved.append(state)


def _chunks(runs, total, chunk=10, state=None, **kw):
    """run_chunks on toy states; returns (final state, each call's n, lines, seconds left)."""
    calls, lines, lefts = [], [], []

    def run_chunk(s, n):
        calls.append(n)
        return toys.run_chunk(s, n)

    def to_records(s, metrics, step, chunk_rate, evaluate):
        assert chunk_rate > 0
        return [{"step": step, "loss": records.json_value(metrics["loss"]), "evaluate": evaluate}
                for _ in runs]

    def line(j, record, left):
        lefts.append(left)
        return (j, record["step"])

    state = toys.toy() if state is None else state
    # Each run its own state to save, told apart by w.
    to_saved = lambda s: [s.replace(w=s.w + j) for j in range(len(runs))]
    final = loop.run_chunks(run_chunk, state, int(state.step), total, chunk, runs, to_records,
                            line, to_saved, print_fn=lines.append, **kw)
    return final, calls, lines, lefts


def _by_hand(state, ns):
    for n in ns:
        state, _ = toys.run_chunk(state, n)
    return state


def _assert_states_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_runs_exactly_the_chunks_to_total_the_last_one_shorter():
    final, calls, _, _ = _chunks([FakeRun()], 25)
    assert calls == [10, 10, 5] and int(final.step) == 25
    # Each chunk starts from the one before's state.
    _assert_states_equal(final, _by_hand(toys.toy(), calls))


def test_nothing_runs_at_the_total():
    run = FakeRun()
    final, calls, lines, _ = _chunks([run], 20, state=toys.toy(20))
    assert calls == [] and lines == [] and run.records == [] and int(final.step) == 20


def test_every_chunk_writes_a_record_for_every_run():
    runs = [FakeRun(), FakeRun()]
    _chunks(runs, 25, log_every=5, checkpoint_every=5)
    for run in runs:
        assert [r["step"] for r in run.records] == [10, 20, 25]
        walls = [r["wall_seconds"] for r in run.records]
        assert walls == sorted(walls) and walls[0] >= 0


def test_lines_and_checkpoints_follow_their_cadence_and_the_last_chunk():
    run = FakeRun()
    _, _, lines, _ = _chunks([run], 70, log_every=3, checkpoint_every=2)
    # Every 3rd and every 2nd chunk of 10 steps, and the last (step 70) for both.
    assert [step for _, step in lines] == [30, 60, 70]
    assert [int(s.step) for s in run.saved] == [20, 40, 60, 70]


def test_each_run_saves_its_own_state_and_gets_its_own_line():
    runs = [FakeRun(), FakeRun()]
    final, _, lines, _ = _chunks(runs, 20)
    assert lines == [(0, 10), (1, 10), (0, 20), (1, 20)]
    for j, run in enumerate(runs):
        np.testing.assert_array_equal(np.asarray(run.saved[-1].w), np.asarray(final.w + j))


def test_seconds_left_reach_zero_on_the_last_chunk():
    _, _, _, lefts = _chunks([FakeRun()], 30)
    assert all(left > 0 for left in lefts[:-1]) and lefts[-1] == 0


def test_to_records_is_told_which_chunks_are_evaluated():
    run = FakeRun()
    _chunks([run], 50, evaluates=lambda step: step % 20 == 0)
    assert [r["evaluate"] for r in run.records] == [False, True, False, True, False]
    plain = FakeRun()
    _chunks([plain], 20)
    assert not any(r["evaluate"] for r in plain.records)


def test_a_call_from_a_checkpoint_checkpoints_where_an_uninterrupted_one_does():
    whole, first, rest = FakeRun(), FakeRun(), FakeRun()
    _chunks([whole], 60, checkpoint_every=2)
    middle, _, _, _ = _chunks([first], 40, checkpoint_every=2)
    _chunks([rest], 60, state=middle, checkpoint_every=2)
    steps = lambda run: [int(s.step) for s in run.saved]
    assert steps(first) + steps(rest) == steps(whole)


# overlapped_chunks on its own: integer states, chunk k's metrics the state it started from.

def _count(s, n):
    return s + n, {"start": jnp.asarray(s)}


def test_overlapped_chunks_go_from_step_to_total():
    got = [(state, n, step, metrics["start"], evaluate) for state, metrics, n, step, _, evaluate
           in loop.overlapped_chunks(_count, 3, 3, 25, 10, lambda s: s == 13)]
    assert [(n, step) for _, n, step, _, _ in got] == [(10, 13), (10, 23), (2, 25)]
    assert [state for state, *_ in got] == [13, 23, 25]
    assert [int(m) for *_, m, _ in got] == [3, 13, 23]
    assert [e for *_, e in got] == [True, False, False]
    # The caller gets host values, not device arrays.
    assert not any(isinstance(m, jax.Array) for *_, m, _ in got)


def test_the_next_chunk_is_queued_ahead_except_after_an_evaluation():
    started, cond = [], threading.Condition()

    def run_chunk(s, n):
        with cond:
            started.append(s)
            cond.notify_all()
        return s + n, {}

    def starts(k, timeout):
        with cond:
            return cond.wait_for(lambda: len(started) >= k, timeout)

    for _, _, _, step, _, evaluate in loop.overlapped_chunks(run_chunk, 0, 0, 4, 1,
                                                             lambda s: s == 2):
        if step < 4:
            # While the caller holds chunk `step`'s results, the one from `step` runs, unless
            # the caller evaluates at `step`: that one waits for the caller.
            assert starts(step + 1, 0.2 if evaluate else 10.0) != evaluate, (step, started)
    assert started == [0, 1, 2, 3]


def test_a_queued_chunks_error_reaches_the_caller():
    def run_chunk(s, n):
        if s >= 2:
            raise RuntimeError("chunk failed")
        return s + n, {}

    steps = []
    with pytest.raises(RuntimeError, match="chunk failed"):
        for _, _, _, step, _, _ in loop.overlapped_chunks(run_chunk, 0, 0, 5, 1, lambda s: False):
            steps.append(step)
    assert steps == [1, 2]


def test_stopping_early_leaves_no_chunk_running():
    started, finished = [], []

    def run_chunk(s, n):
        started.append(s)
        time.sleep(0.05)  # so that the chunk queued ahead is still running when the caller stops
        finished.append(s)
        return s + n, {}

    chunks = loop.overlapped_chunks(run_chunk, 0, 0, 10, 1, lambda s: False)
    next(chunks)
    chunks.close()
    assert started == finished and len(started) <= 2


# RunFiles: a run's folder on disk, resumed by a second call.

def _train(workdir, total, calls=None, fail_at=None, seed=0, printed=None, max_to_keep=3,
           checkpoint_every=1, view=None):
    """A learner's host side in miniature: check, resume, run_chunks; returns the state."""
    calls = [] if calls is None else calls
    printed = [] if printed is None else printed
    keep = view or (lambda s: s)

    def run_chunk(s, n):
        if len(calls) == fail_at:
            raise RuntimeError("killed")
        calls.append(int(s.step))
        return toys.run_chunk(s, n)

    def to_records(s, metrics, step, chunk_rate, evaluate):
        return [{"step": step, "loss": records.json_value(metrics["loss"])}]

    make = lambda: [loop.RunFiles(str(workdir), "toy", toys.config(), toys.normalizer(), seed,
                                  "[toy]", max_to_keep)]
    fresh = toys.toy().replace(scratch=jnp.asarray([7, 7]))
    unview = (lambda v, f: v.replace(scratch=f.scratch)) if view else (lambda v, f: v)
    with loop.opened(make) as files:
        files[0].check()
        state = files[0].resume(fresh, total, "update", printed.append, keep, unview)
        return loop.run_chunks(run_chunk, state, int(state.step), total, 10, files, to_records,
                               lambda j, r, left: f"step {r['step']}", lambda s: [keep(s)],
                               print_fn=printed.append, checkpoint_every=checkpoint_every)


def _steps(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line)["step"] for line in f]


def _checkpoint_steps(workdir):
    mngr = checkpoint.checkpoint_manager(str(workdir))
    try:
        return list(mngr.all_steps())
    finally:
        mngr.close()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("uninterrupted"), 50)


def test_a_second_call_resumes_from_the_last_checkpoint(tmp_path, uninterrupted):
    first, second, printed = [], [], []
    _train(tmp_path, 30, calls=first, printed=printed)
    assert first == [0, 10, 20] and any("starting fresh" in m for m in printed)
    state = _train(tmp_path, 50, calls=second, printed=printed)
    assert second == [30, 40]  # no chunk run twice
    assert any("resuming from update 30 of 50" in m for m in printed)
    assert _steps(tmp_path) == [10, 20, 30, 40, 50]
    _assert_states_equal(state, uninterrupted)


def test_a_killed_run_resumes_at_its_checkpoint_without_duplicate_records(tmp_path, uninterrupted):
    # Killed in the 4th chunk: records of steps 10-30 written, the checkpoint of step 20 kept.
    with pytest.raises(RuntimeError, match="killed"):
        _train(tmp_path, 50, fail_at=3, checkpoint_every=2)
    assert _steps(tmp_path) == [10, 20, 30] and _checkpoint_steps(tmp_path) == [20]
    calls = []
    state = _train(tmp_path, 50, calls=calls, checkpoint_every=2)
    assert calls == [20, 30, 40]
    assert _steps(tmp_path) == [10, 20, 30, 40, 50]
    _assert_states_equal(state, uninterrupted)


def test_another_runs_checkpoint_is_refused_before_anything_runs(tmp_path):
    _train(tmp_path, 10)
    calls = []
    with pytest.raises(ValueError, match=r"seed: checkpoint 0 != current 1"):
        _train(tmp_path, 20, calls=calls, seed=1)
    assert calls == [] and _steps(tmp_path) == [10]


def test_a_fresh_start_drops_the_records_of_a_lost_run(tmp_path):
    _train(tmp_path, 20)
    for step in _checkpoint_steps(tmp_path):
        shutil.rmtree(tmp_path / "checkpoints" / str(step))
    printed = []
    _train(tmp_path, 10, printed=printed)
    assert any("starting fresh" in m for m in printed) and _steps(tmp_path) == [10]


def test_max_to_keep_keeps_the_newest_checkpoints(tmp_path):
    _train(tmp_path, 50, max_to_keep=2)
    assert _checkpoint_steps(tmp_path) == [40, 50]


def test_records_go_to_tensorboard_too(tmp_path):
    pytest.importorskip("tensorboardX")
    _train(tmp_path, 10)
    assert any(name.startswith("events.") for name in os.listdir(tmp_path / "tb"))


def test_resume_restores_through_the_view(tmp_path):
    # The view keeps `scratch` off disk; the resumed state takes it from the fresh one.
    view = lambda s: s.replace(scratch=None)
    _train(tmp_path, 20, view=view)
    state = _train(tmp_path, 20, view=view)
    assert int(state.step) == 20
    np.testing.assert_array_equal(np.asarray(state.scratch), [7, 7])
    _assert_states_equal(view(state), view(_by_hand(toys.toy(), [10, 10])))


class FakeFiles:
    def __init__(self, closed):
        self.closed = closed

    def close(self):
        self.closed.append(self)


def test_opened_closes_the_files_opened_before_one_fails():
    closed, made = [], []

    def make():
        for i in range(3):
            if i == 2:
                raise OSError("cannot open")
            made.append(FakeFiles(closed))
            yield made[-1]

    with pytest.raises(OSError, match="cannot open"):
        with loop.opened(make):
            pass
    assert closed == made and len(made) == 2


class FailingFiles(FakeFiles):
    def close(self):
        super().close()
        raise OSError("a save failed")


def test_opened_closes_every_file_when_one_fails_to_close_and_says_so():
    closed = []
    with pytest.raises(OSError, match="a save failed"):
        with loop.opened(lambda: [FailingFiles(closed), FakeFiles(closed)]) as files:
            pass
    assert closed == files


def test_opened_closes_the_files_however_the_block_ends():
    closed = []
    with pytest.raises(KeyError):
        with loop.opened(lambda: [FakeFiles(closed), FakeFiles(closed)]) as files:
            raise KeyError("in the block")
    assert closed == files


def test_check_says_whether_the_run_resumes_and_refuses_another_run(tmp_path):
    files = lambda seed: loop.RunFiles(str(tmp_path), "toy", toys.config(), toys.normalizer(),
                                       seed, "[toy]")
    with loop.opened(lambda: [files(0)]) as (f,):
        assert f.check() is False
    _train(tmp_path, 10)
    with loop.opened(lambda: [files(0), files(1)]) as (same, other):
        assert same.check() is True
        with pytest.raises(ValueError, match="seed"):
            other.check()
