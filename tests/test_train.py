"""train.py's choice of config: the paper's scale where JAX sees a GPU, the quick config on a
CPU, whatever --config says when it is given; the first line says which and why."""

import os
import sys

import jax
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def train_py():
    sys.path.insert(0, ROOT)
    import train

    return train


@pytest.mark.parametrize("backend,config,why", [("cpu", "configs/quick.py", "no GPU"),
                                                ("gpu", "configs/pipeline.py", "paper's scale")])
def test_no_config_flag_picks_the_machines_config(train_py, monkeypatch, backend, config, why):
    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    argv, line = train_py.choose_config(["train.py", "--workdir=w"])
    assert argv == ["train.py", f"--config={os.path.join(ROOT, config)}", "--workdir=w"]
    assert line.startswith(f"dockjax: config {config}") and why in line, line


@pytest.mark.parametrize("argv", [["train.py", "--config=configs/pipeline.py"],
                                  ["train.py", "--config", "configs/pipeline.py", "--workdir=w"]])
def test_a_given_config_is_kept(train_py, monkeypatch, argv):
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    got, line = train_py.choose_config(list(argv))
    assert got == argv and line == "dockjax: config configs/pipeline.py (given with --config)"


def test_the_chosen_config_loads_with_overrides(train_py, monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    argv, _ = train_py.choose_config(["train.py", "--config.expert.episodes=7", "--workdir=w"])
    config, workdir, debug = train_py.parse(argv)
    assert config.expert.episodes == 7 and config.expert.chunk == 16  # quick.py's chunk
    assert workdir == "w" and debug is False


def test_none_overrides_a_typed_field(train_py, monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    argv, _ = train_py.choose_config(["train.py", "--config.offline.td3bc.critic.input_clip=none",
                                      "--config.offline.iql.critic.output_softness=None",
                                      "--config.offline.iql.critic.input_clip=2.5"])
    config, _, _ = train_py.parse(argv)
    assert config.offline.td3bc.critic.input_clip is None
    assert config.offline.iql.critic.output_softness is None
    assert config.offline.iql.critic.input_clip == 2.5
    assert config.offline.td3bc.critic.output_softness == 0.01  # the others keep their values
    train_py.validate(config)  # None is these fields' "off"
    with pytest.raises(train_py.InputError, match="no field"):
        train_py.parse(["train.py", "--config=configs/quick.py", "--config.offline.nothing=none"])


def test_a_bare_comma_list_sets_a_tuple_field(train_py, monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    argv, _ = train_py.choose_config(["train.py", "--config.offline.algos=td3bc,iql",
                                      "--config.offline.iql.hidden_sizes=64,32",
                                      "--config.offline.bc.hidden_sizes=(16, 16)",
                                      "--config.stages=expert,offline"])
    config, _, _ = train_py.parse(argv)
    assert tuple(config.offline.algos) == ("td3bc", "iql")
    assert tuple(config.offline.iql.hidden_sizes) == (64, 32)
    assert tuple(config.offline.bc.hidden_sizes) == (16, 16)  # the tuple syntax still works
    train_py.validate(config)
