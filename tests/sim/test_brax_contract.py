"""The env under wrappers that behave as Brax's training wrappers do (Brax is not a
dependency, so the test carries its own): a vmap wrapper, an episode wrapper that writes
info['steps'] and info['truncation'] itself, and an auto-reset wrapper that swaps in the
first pipeline_state and obs where an episode ended."""

import jax
import jax.numpy as jnp
import numpy as np

from dockjax.sim import State


class EpisodeLike:
    def __init__(self, env, episode_length):
        self.env, self.episode_length = env, episode_length

    def reset(self, rng):
        s = self.env.reset(rng)
        s.info["steps"] = jnp.zeros(rng.shape[:-1])
        s.info["truncation"] = jnp.zeros(rng.shape[:-1])
        return s

    def step(self, s, action):
        s = self.env.step(s, action)
        steps = s.info["steps"] + 1
        done = jnp.where(steps >= self.episode_length, 1.0, s.done)
        s.info["truncation"] = jnp.where(steps >= self.episode_length, 1 - s.done, 0.0)
        s.info["steps"] = steps
        return s.replace(done=done)


class VmapLike:
    def __init__(self, env):
        self.env = env

    def reset(self, rng):
        return jax.vmap(self.env.reset)(rng)

    def step(self, s, a):
        return jax.vmap(self.env.step)(s, a)


class AutoResetLike:
    def __init__(self, env):
        self.env = env

    def reset(self, rng):
        s = self.env.reset(rng)
        s.info["first_pipeline_state"] = s.pipeline_state
        s.info["first_obs"] = s.obs
        return s

    def step(self, s, a):
        if "steps" in s.info:
            s.info["steps"] = jnp.where(s.done, 0, s.info["steps"])
        s = s.replace(done=jnp.zeros_like(s.done))
        s = self.env.step(s, a)

        def where_done(x, y):
            d = s.done.reshape([x.shape[0]] + [1] * (x.ndim - 1)) if x.ndim else s.done
            return jnp.where(d, x, y)

        ps = jax.tree.map(where_done, s.info["first_pipeline_state"], s.pipeline_state)
        return s.replace(pipeline_state=ps, obs=where_done(s.info["first_obs"], s.obs))


def test_brax_style_wrappers_drive_the_env(env):
    wrapped = AutoResetLike(EpisodeLike(VmapLike(env), episode_length=3))
    s = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    assert isinstance(s, State)
    step = jax.jit(wrapped.step)
    hover = jnp.zeros((2, 8))
    nan_first = hover.at[0, 0].set(jnp.nan)  # env 0 fails at once, env 1 flies on
    s1 = step(s, nan_first)
    assert np.asarray(s1.done).tolist() == [1.0, 0.0]
    # The failed env is back at its first state; the other one has moved on.
    first = s.pipeline_state
    np.testing.assert_array_equal(s1.pipeline_state.step, [0, 1])
    np.testing.assert_allclose(s1.obs[0], s.obs[0])
    np.testing.assert_allclose(s1.pipeline_state.data.qpos[0], first.data.qpos[0])
    s2 = step(s1, hover)
    # The env writes its own step count into info['steps'] (SPEC: the step an episode ends
    # at); a Brax EpisodeWrapper adds its +1 on top, so its time-out comes one env step
    # early: at env step 2 for episode_length 3. It is a time-out, never a failure.
    assert float(s2.done[1]) == 1.0 and float(s2.info["truncation"][1]) == 1.0
    assert int(s2.info["failure"][1]) == 0
    s3 = step(s2, hover)
    # Env 0 (restarted at step 1) times out likewise; env 1 restarted and flew one step.
    assert float(s3.done[0]) == 1.0 and float(s3.info["truncation"][0]) == 1.0
    np.testing.assert_array_equal(s3.pipeline_state.step, [0, 1])
    assert np.isfinite(np.asarray(s3.obs)).all()
