"""The env on Brax's contract, checked with Brax itself: `reset` and `step` agree leaf for
leaf (so a jitted loop compiles once and a scan's carry keeps its type), `step` carries the
keys wrappers add, Brax's own training wrappers drive it, and Brax's PPO trainer trains and
evaluates it."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_wrappers
from brax.training.agents.ppo import networks as brax_ppo_networks
from brax.training.agents.ppo import train as brax_ppo

from dockjax.sim import ACTION_SIZE, State


def _avals(tree):
    """path -> (shape, dtype, weak_type) of every leaf."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): (tuple(x.shape), jnp.dtype(x.dtype),
                                      bool(getattr(x, "weak_type", False))) for p, x in leaves}


def _action_aval():
    return jax.ShapeDtypeStruct((ACTION_SIZE,), jnp.float32)


def test_reset_and_step_return_the_same_leaves(env):
    """Every leaf of step's State has reset's shape, dtype and weak type, and the trees have
    one structure: jit keys its cache on these, so a loop fed its own output hits it."""
    reset = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    stepped = jax.eval_shape(env.step, reset, _action_aval())
    assert jax.tree.structure(stepped) == jax.tree.structure(reset)
    want, got = _avals(reset), _avals(stepped)
    assert len(want) > 20  # the whole state, pipeline_state's mjx.Data included
    diff = {k: (want[k], got[k]) for k in want if want[k] != got[k]}
    assert not diff, diff


def test_step_carries_the_keys_a_wrapper_added(env):
    """Keys step does not set itself come out as they went in (the same traced value, not
    a copy of their shape): Brax's EvalWrapper adds metrics['reward'], EpisodeWrapper
    info['episode_metrics']."""
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    extra_metric = jax.ShapeDtypeStruct((), jnp.float32)
    extra_info = {"count": jax.ShapeDtypeStruct((3,), jnp.int32)}
    s = s.replace(metrics={**s.metrics, "reward": extra_metric},
                  info={**s.info, "wrapper_own": extra_info})
    closed = jax.make_jaxpr(env.step)(s, _action_aval())
    in_paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path((s, None))[0]]
    out = jax.eval_shape(env.step, s, _action_aval())
    out_paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(out)[0]]
    jaxpr = closed.jaxpr
    for key in (".metrics['reward']", ".info['wrapper_own']['count']"):
        i = in_paths.index(f"[0]{key}")
        o = out_paths.index(key)
        assert jaxpr.outvars[o] is jaxpr.invars[i], key
    # ...while the keys step does set are new values.
    o = out_paths.index(".metrics['penalty']")
    assert jaxpr.outvars[o] is not jaxpr.invars[in_paths.index("[0].metrics['penalty']")]


def test_brax_training_wrappers_drive_the_env(contract_env):
    """Brax's own vmap, episode and auto-reset wrappers (`envs.training.wrap`); their jitted
    step, fed its own output, is traced (and so compiled) once in three calls."""
    wrapped = brax_wrappers.wrap(contract_env, episode_length=3)
    s = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    assert isinstance(s, State)
    traces = []

    def traced_step(state, action):
        traces.append(1)  # runs at trace time only: one entry per jit cache miss
        return wrapped.step(state, action)

    step = jax.jit(traced_step)
    hover = jnp.zeros((2, ACTION_SIZE))
    nan_first = hover.at[0, 0].set(jnp.nan)  # env 0 fails at once, env 1 flies on
    s1 = step(s, nan_first)
    assert np.asarray(s1.done).tolist() == [1.0, 0.0]
    # The failed env is back at its first state; the other one has moved on.
    np.testing.assert_array_equal(s1.pipeline_state.step, [0, 1])
    np.testing.assert_allclose(s1.obs[0], s.obs[0])
    np.testing.assert_allclose(s1.pipeline_state.data.qpos[0], s.pipeline_state.data.qpos[0])
    # The episode wrapper's sums of the env's own metrics: the failure's penalty is in them.
    penalty = float(contract_env.config.fail_penalty)
    np.testing.assert_allclose(s1.info["episode_metrics"]["penalty"], [penalty, 0.0])
    s2 = step(s1, hover)
    # The env writes its own step count into info['steps'] (the step an episode ends at);
    # Brax's EpisodeWrapper adds its +1 on top, so its time-out comes one env step early: at
    # env step 2 for episode_length 3. It is a time-out, never a failure.
    assert float(s2.done[1]) == 1.0 and float(s2.info["truncation"][1]) == 1.0
    assert int(s2.info["failure"][1]) == 0
    s3 = step(s2, hover)
    # Env 0 (restarted at step 1) times out likewise; env 1 restarted and flew one step.
    assert float(s3.done[0]) == 1.0 and float(s3.info["truncation"][0]) == 1.0
    np.testing.assert_array_equal(s3.pipeline_state.step, [0, 1])
    assert np.isfinite(np.asarray(s3.obs)).all()
    assert len(traces) == 1


def _device_put_replicated(x, devices):
    """`jax.device_put_replicated`, which Brax's PPO still calls and today's JAX removed: `x`
    stacked once per device, each copy on its device (the layout pmap takes)."""
    mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
    spread = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))

    def one(a):
        a = jnp.asarray(a)
        return jax.device_put(jnp.broadcast_to(a, (len(devices), *a.shape)), spread)
    return jax.tree.map(one, x)


@pytest.fixture
def brax_jax(monkeypatch):
    if not hasattr(jax, "device_put_replicated"):
        monkeypatch.setattr(jax, "device_put_replicated", _device_put_replicated, raising=False)


def test_brax_ppo_trains_and_evaluates_the_env(contract_env, brax_jax):
    """Brax's PPO trainer, unchanged, on the env: one epoch of 3 training iterations, then its
    evaluator's episodes (EvalWrapper over the training wrappers), at tiny sizes. One
    evaluation, not one before training too: Brax's initial parameters hold a weakly typed
    leaf that its trained ones do not, so a second evaluation would compile its program again."""
    del brax_jax
    progress = []
    episode_length = 20
    per_iteration = 4 * 5 * 2  # batch_size * unroll_length * num_minibatches env steps
    make_policy, params, metrics = brax_ppo.train(
        environment=contract_env, num_timesteps=3 * per_iteration, episode_length=episode_length,
        num_envs=4, batch_size=4, num_minibatches=2, unroll_length=5, num_updates_per_batch=2,
        num_evals=1, num_eval_envs=4, normalize_observations=True, seed=0,
        network_factory=functools.partial(brax_ppo_networks.make_ppo_networks,
                                          policy_hidden_layer_sizes=(16,),
                                          value_hidden_layer_sizes=(16,)),
        progress_fn=lambda step, m: progress.append((step, dict(m))),
    )
    assert [s for s, _ in progress] == [3 * per_iteration]
    m = progress[0][1]
    # The evaluator summed the env's own reward terms over each episode.
    for k in ("eval/episode_reward", "eval/episode_r_pos", "eval/episode_penalty"):
        assert np.isfinite(m[k]), (k, m)
    assert m["eval/episode_r_pos"] < 0  # a distance penalty: negative while not docked
    assert 1 <= m["eval/avg_episode_length"] <= episode_length
    assert np.isfinite(m["training/policy_loss"]) and np.isfinite(m["training/v_loss"])
    assert metrics["eval/episode_reward"] == m["eval/episode_reward"]
    # The trained policy acts in the env's action space.
    s = contract_env.reset(jax.random.PRNGKey(3))
    action, _ = make_policy(params, deterministic=True)(s.obs[None], jax.random.PRNGKey(4))
    assert action.shape == (1, ACTION_SIZE) and np.isfinite(np.asarray(action)).all()
