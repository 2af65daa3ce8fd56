"""metrics.jsonl and TensorBoard: what a record writes, and what a resume drops."""

import json
import math
import os
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from dockjax.errors import InputError
from dockjax.training import records


def _write_lines(path, steps, mode="w"):
    with open(path, mode) as f:
        for s in steps:
            f.write(json.dumps({"step": s, "loss": s / 10}) + "\n")


def _steps(path):
    with open(path) as f:
        return [json.loads(line)["step"] for line in f]


@pytest.mark.parametrize("value", [np.float32(1.5), np.float64(1.5), jnp.float32(1.5),
                                   jnp.asarray(1.5), np.int64(3), 2])
def test_json_value_makes_a_plain_float_of_numpy_and_jax_scalars(value):
    v = records.json_value(value)
    assert type(v) is float and v == float(np.asarray(value))
    json.dumps(v)


@pytest.mark.parametrize("value", [math.nan, np.float32(np.inf), jnp.asarray(-jnp.inf)])
def test_json_value_of_a_non_finite_number_is_null(value):
    assert records.json_value(value) is None


def test_truncate_drops_records_past_the_step_and_keeps_the_rest_as_written(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    _write_lines(path, [10, 20, 30, 40])
    with open(path) as f:
        kept = f.readlines()[:2]
    records.truncate_metrics(path, 25)
    with open(path) as f:
        assert f.readlines() == kept


def test_truncate_keeps_the_record_of_the_step_itself(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    _write_lines(path, [10, 20, 30])
    records.truncate_metrics(path, 20)
    assert _steps(path) == [10, 20]
    records.truncate_metrics(path, 0)
    assert _steps(path) == []


def test_truncate_leaves_a_file_with_nothing_past_the_step_alone(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    _write_lines(path, [10, 20])
    # A rewrite would replace the file (another inode) even with the same lines.
    before = os.stat(path).st_ino, (tmp_path / "metrics.jsonl").read_text()
    records.truncate_metrics(path, 20)
    assert (os.stat(path).st_ino, (tmp_path / "metrics.jsonl").read_text()) == before


def test_truncate_drops_a_last_line_a_kill_cut_short(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    _write_lines(path, [10, 20])
    with open(path, "a") as f:
        f.write('{"step": 30, "loss": 0.')  # the kill came mid-write
    records.truncate_metrics(path, 30)
    assert _steps(path) == [10, 20]
    records.write_record(path, None, "toy", {"step": 30})  # the next record starts a line
    assert _steps(path) == [10, 20, 30]


def test_truncate_gives_a_whole_last_record_cut_before_its_line_end_its_line_end(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    _write_lines(path, [10])
    with open(path, "a") as f:
        f.write('{"step": 20}')  # the kill came between the record and its newline
    records.truncate_metrics(path, 20)
    records.write_record(path, None, "toy", {"step": 30})
    assert _steps(path) == [10, 20, 30]


def test_truncate_refuses_a_broken_line_before_the_last_naming_it(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    _write_lines(path, [10])
    with open(path, "a") as f:
        f.write("not json\n")
    _write_lines(path, [20], mode="a")
    with pytest.raises(InputError, match=r"metrics.jsonl, line 2: not a JSON record"):
        records.truncate_metrics(path, 10)


def test_truncate_of_a_missing_file_creates_nothing(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    records.truncate_metrics(path, 10)
    assert not os.path.exists(path)


def test_write_record_appends_one_json_line_a_record(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    first, second = {"step": 1, "loss": 0.5}, {"step": 2, "loss": None, "eval/success": 1.0}
    records.write_record(path, None, "toy", first)
    records.write_record(path, None, "toy", second)
    with open(path) as f:
        assert [json.loads(line) for line in f] == [first, second]


def test_write_record_sends_each_scalar_but_the_step_under_the_prefix(tmp_path):
    sent = []
    records.write_record(str(tmp_path / "m.jsonl"), lambda *a: sent.append(a), "toy",
                         {"step": 7, "loss": 0.5, "gap": None, "eval/success": 1.0})
    # A null (a non-finite value) is in the JSON line but not a TensorBoard point.
    assert sorted(sent) == [("toy/eval/success", 1.0, 7), ("toy/loss", 0.5, 7)]


def test_open_tensorboard_writes_event_files(tmp_path):
    pytest.importorskip("tensorboardX")
    logdir = str(tmp_path / "tb")
    scalar, close = records.open_tensorboard(logdir)
    scalar("toy/loss", 0.5, 1)
    close()
    assert any(name.startswith("events.") for name in os.listdir(logdir))


def test_open_tensorboard_without_a_writer_is_none(tmp_path, monkeypatch):
    # None in sys.modules makes an import fail, as a missing package would.
    for name in ("tensorboardX", "flax.metrics.tensorboard"):
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.delattr("flax.metrics.tensorboard", raising=False)
    assert records.open_tensorboard(str(tmp_path / "tb")) == (None, None)
