"""A learner config as jit sees it: frozen, and its matmul precision checked and applied."""

import jax
import ml_collections
import pytest

from dockjax.training import config as training_config


def _with_precision(value):
    c = ml_collections.ConfigDict()
    c.matmul_precision = training_config.matmul_precision_field(value)
    return c


def test_freeze_gives_a_hashable_frozen_config_of_the_same_fields():
    c = ml_collections.ConfigDict({"lr": 0.1, "net": {"width": 8}, "sizes": [4, 4]})
    frozen = training_config.freeze(c)
    assert isinstance(frozen, ml_collections.FrozenConfigDict)
    assert hash(frozen) == hash(training_config.freeze(c))  # a static jit argument's cache key
    assert frozen.lr == 0.1 and frozen.net.width == 8 and tuple(frozen.sizes) == (4, 4)


def test_freeze_of_a_frozen_config_is_that_config():
    frozen = training_config.freeze(ml_collections.ConfigDict({"lr": 0.1}))
    assert training_config.freeze(frozen) is frozen


@pytest.mark.parametrize("value", training_config.MATMUL_PRECISIONS)
def test_every_listed_precision_passes_the_check(value):
    training_config.check_matmul_precision(_with_precision(value))
    training_config.check_matmul_precision(training_config.freeze(_with_precision(value)))


def test_a_config_without_the_field_passes_the_check():
    training_config.check_matmul_precision(ml_collections.ConfigDict({"lr": 0.1}))


def test_an_unlisted_precision_is_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"ppo\.matmul_precision = 'tf32'"):
        training_config.check_matmul_precision(_with_precision("tf32"), where="ppo")
    with pytest.raises(ValueError, match=r"^config\.matmul_precision"):
        training_config.check_matmul_precision(_with_precision("highest"))


def test_the_field_takes_only_strings():
    c = _with_precision(None)
    c.matmul_precision = "float32"
    with pytest.raises(TypeError):
        c.matmul_precision = 3


@pytest.mark.parametrize("value", [v for v in training_config.MATMUL_PRECISIONS if v])
def test_the_scope_sets_the_precision_while_open(value):
    outside = jax.config.jax_default_matmul_precision
    with training_config.matmul_precision_scope(training_config.freeze(_with_precision(value))):
        assert jax.config.jax_default_matmul_precision == value
    assert jax.config.jax_default_matmul_precision == outside


def test_the_scope_of_no_precision_leaves_jax_default():
    outside = jax.config.jax_default_matmul_precision
    with training_config.matmul_precision_scope(_with_precision(None)):
        assert jax.config.jax_default_matmul_precision == outside


@pytest.mark.parametrize("value, asks", [("float32", "precision = [HIGHEST, HIGHEST]"),
                                         ("BF16_BF16_F32", "lhs_precision_type = bf16")])
def test_a_program_traced_in_the_scope_asks_for_its_precision(value, asks):
    x = jax.numpy.ones((2, 2), jax.numpy.float32)
    with training_config.matmul_precision_scope(_with_precision(value)):
        text = jax.jit(lambda a, b: a @ b).lower(x, x).as_text()
    assert asks in text
    assert asks not in jax.jit(lambda a, b: a @ b).lower(x, x).as_text()
