"""Checkpoints of a state with its normaliser, and the refusal of one that is not this run's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax.training import checkpoint
from tests.training import toys

ALGO, SEED = "toy", 3


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture
def mngr(tmp_path):
    m = checkpoint.checkpoint_manager(str(tmp_path), max_to_keep=3)
    yield m
    m.close()


def _save(mngr, state, **kw):
    args = dict(algo=ALGO, config=toys.config(), normalizer=toys.normalizer(), seed=SEED) | kw
    step = checkpoint.save_checkpoint(mngr, args["algo"], args["config"], state,
                                      args["normalizer"], args["seed"])
    mngr.wait_until_finished()
    return step


def _restore(mngr, template=None, **kw):
    args = dict(algo=ALGO, config=toys.config(), normalizer=toys.normalizer(), seed=SEED) | kw
    return checkpoint.restore_checkpoint(mngr, args["algo"], args["config"],
                                         template or toys.toy(), args["normalizer"],
                                         args["seed"], step=kw.get("step"))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A checkpoint at step 5 that the refusal tests restore against."""
    m = checkpoint.checkpoint_manager(str(tmp_path_factory.mktemp("saved")))
    _save(m, toys.toy(5, 1.5))
    yield m
    m.close()


def test_round_trip_restores_every_leaf_and_dtype(mngr):
    state = toys.toy(7, 2.5).replace(w=jnp.asarray([1.0, -3.0, 0.125]))
    assert _save(mngr, state) == 7
    _assert_trees_equal(_restore(mngr), state)


def test_restore_takes_the_latest_step_unless_told(mngr):
    for step in (1, 2, 3):
        _save(mngr, toys.toy(step, float(step)))
    _assert_trees_equal(_restore(mngr), toys.toy(3, 3.0))
    _assert_trees_equal(_restore(mngr, step=1), toys.toy(1, 1.0))


def test_max_to_keep_keeps_the_newest(tmp_path):
    m = checkpoint.checkpoint_manager(str(tmp_path), max_to_keep=2)
    for step in (1, 2, 3, 4):
        _save(m, toys.toy(step))
    assert list(m.all_steps()) == [3, 4]
    m.close()


def test_restore_without_a_checkpoint_is_file_not_found(mngr):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        _restore(mngr)


REFUSALS = {
    "algo": (dict(algo="other"), r"algo: checkpoint 'toy' != current 'other'"),
    "seed": (dict(seed=SEED + 1), rf"seed: checkpoint {SEED} != current {SEED + 1}"),
    "config value": (dict(config=toys.config(lr=0.2)), r"config field 'lr': checkpoint 0.1"),
    "nested config value": (dict(config=toys.config(net={"width": 9})),
                            r"config field 'net\.width'"),
    "new config field": (dict(config=toys.config(extra=1)),
                         r"config field 'extra' not in checkpoint"),
    "normaliser eps": (dict(normalizer=toys.normalizer(eps=0.0)), r"normalizer\.eps"),
}


@pytest.mark.parametrize("what", list(REFUSALS))
def test_a_checkpoint_of_another_run_is_refused_naming_what_differs(saved, what):
    changed, message = REFUSALS[what]
    with pytest.raises(ValueError, match=message) as err:
        _restore(saved, **changed)
    assert "checkpoint at step 5" in str(err.value)
    with pytest.raises(ValueError, match=message):
        checkpoint.check_checkpoint(saved, changed.get("algo", ALGO),
                                    changed.get("config", toys.config()),
                                    changed.get("normalizer", toys.normalizer()),
                                    changed.get("seed", SEED))


def test_check_passes_a_checkpoint_of_this_run(saved):
    checkpoint.check_checkpoint(saved, ALGO, toys.config(), toys.normalizer(), SEED)


def test_every_difference_is_named_at_once(saved):
    with pytest.raises(ValueError) as err:
        _restore(saved, seed=SEED + 1, config=toys.config(lr=0.2))
    assert "seed:" in str(err.value) and "'lr'" in str(err.value)


def test_a_leaf_of_another_shape_is_refused(saved):
    template = toys.toy().replace(w=jnp.zeros((4,), jnp.float32))
    with pytest.raises(ValueError, match=r"leaf 'state/w': checkpoint shape \(3,\)"):
        _restore(saved, template=template)


def test_a_leaf_of_another_dtype_is_refused(saved):
    template = toys.toy().replace(w=jnp.zeros((3,), jnp.int32))
    with pytest.raises(ValueError, match=r"leaf 'state/w'.*float32.*int32"):
        _restore(saved, template=template)


def test_leaves_missing_on_either_side_are_refused(saved):
    grown = toys.toy().replace(scratch=jnp.zeros(()))
    with pytest.raises(ValueError, match=r"leaf 'state/scratch' missing from checkpoint"):
        _restore(saved, template=grown)
    shrunk = toys.toy().replace(params={"dense": toys.toy().params["dense"]})
    with pytest.raises(ValueError, match=r"checkpoint leaf 'state/params/count' not in current"):
        _restore(saved, template=shrunk)


def test_changed_normaliser_statistics_are_refused(saved):
    # Same eps and shapes, other statistics: only the arrays themselves tell.
    with pytest.raises(ValueError, match=r"normalizer\.obs_mean differs"):
        _restore(saved, normalizer=toys.normalizer(shift=1.0))


def test_flatten_with_names_names_attributes_keys_and_indices():
    names = checkpoint.flatten_with_names({"a": [1, 2], "s": toys.toy()})
    assert set(names) == {"a/0", "a/1", "s/step", "s/w", "s/params/dense/kernel",
                          "s/params/count"}
