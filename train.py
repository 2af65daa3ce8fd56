"""dockjax's main job.

    python train.py [--config=configs/pipeline.py] [--workdir=runs/NAME] [--config.FIELD=VALUE]

Today the job flies the simulator: a batch of episodes in which A hovers and B's goal moves
toward the docked pose under the position/attitude cascade, scanned in jitted chunks, with
progress (steps/s, ETA, success so far) and a summary written to the workdir. Later stages
(expert data, TD3BC, PPO fine-tune, evaluation, report) grow from here.
"""

from __future__ import annotations

import datetime
import json
import os
import time

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", "pipeline.py"),
    "Path to an ml_collections config file; fields can be overridden by --config.FIELD=VALUE.",
    lock_config=True,
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run folder (default: runs/<date-time>).")


def validate(config) -> None:
    """Check the job's own fields before anything compiles."""
    for name in ("num_envs", "episode_steps", "chunk_steps"):
        v = config[name]
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"config.{name} = {v!r}: must be an integer >= 1")
    if not (isinstance(config.approach_speed, int | float) and 0 < config.approach_speed <= 2.0):
        raise ValueError(f"config.approach_speed = {config.approach_speed!r}: must be in (0, 2] m/s")
    if not isinstance(config.seed, int):
        raise ValueError(f"config.seed = {config.seed!r}: must be an integer")


def main(argv) -> None:
    del argv
    config = _CONFIG.value
    validate(config)
    from dockjax.sim import config as env_config

    env_config.validate(config.env)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from dockjax import flight
    from dockjax.sim import FAILURE_NAMES, DockingEnv

    workdir = _WORKDIR.value or os.path.join(
        "runs", datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    )
    os.makedirs(workdir, exist_ok=True)
    backend = jax.default_backend()
    device = jax.devices()[0].device_kind
    print(f"dockjax: backend {backend} ({device}), workdir {workdir}")
    if backend == "cpu":
        print("  no GPU found: running on the CPU, which is slow; configs/quick.py is sized for it")

    env = DockingEnv(config.env)
    fp = flight.make_params(config.flight, env.config)
    a_target = jnp.asarray(env.config.a_target)
    b_target = a_target - jnp.array([0.0, env.config.docked_offset, 0.0])
    dt = env.config.ctrl_dt

    def policy(state):
        q, v = state.pipeline_state.data.qpos, state.pipeline_state.data.qvel
        obs = state.info["clean_obs"]
        t = state.pipeline_state.step.astype(jnp.float32) * dt
        start_y = state.info["b_start"][1]
        goal_y = jnp.minimum(start_y + config.approach_speed * t, b_target[1])
        goal_b = b_target.at[1].set(goal_y)
        vel_b = jnp.zeros(3).at[1].set(jnp.where(goal_y < b_target[1], config.approach_speed, 0.0))
        act_a = flight.action(fp, q[0:3], v[0:3], obs[6:15].reshape(3, 3), v[3:6], a_target,
                              jnp.zeros(3))
        act_b = flight.action(fp, q[7:10], v[6:9], obs[30:39].reshape(3, 3), v[9:12], goal_b,
                              vel_b)
        return jnp.concatenate([act_a, act_b])

    def reset(key):
        s = env.reset(key)
        s.info["b_start"] = s.pipeline_state.data.qpos[7:10]
        s.info["finished"] = jnp.zeros((), jnp.float32)
        s.info["outcome_success"] = jnp.zeros((), jnp.float32)
        s.info["outcome_failure"] = jnp.zeros((), jnp.int32)
        return s

    def chunk(state):
        def body(s, _):
            nxt = env.step(s, policy(s))
            # Episodes that already ended are frozen: keep their state and outcome.
            live = s.info["finished"] == 0
            nxt = jax.tree.map(lambda a, b: jnp.where(live, a, b), nxt, s)
            newly = live & (nxt.done > 0)
            nxt.info["finished"] = jnp.where(newly, 1.0, s.info["finished"])
            nxt.info["outcome_success"] = jnp.where(newly, nxt.info["success"],
                                                    s.info["outcome_success"])
            nxt.info["outcome_failure"] = jnp.where(newly, nxt.info["failure"],
                                                    s.info["outcome_failure"])
            return nxt, None

        return jax.lax.scan(body, state, None, length=config.chunk_steps)[0]

    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_envs)
    t0 = time.time()
    state = jax.jit(jax.vmap(reset))(keys)
    chunk_fn = jax.jit(jax.vmap(chunk))
    n_chunks = -(-config.episode_steps // config.chunk_steps)
    compile_s = None
    steps_done = 0
    t_run = time.time()
    for i in range(n_chunks):
        tc = time.time()
        state = chunk_fn(state)
        jax.block_until_ready(state.obs)
        if compile_s is None:
            compile_s = time.time() - t0
            t_run = time.time()
        else:
            steps_done += config.chunk_steps
        rate = steps_done * config.num_envs / max(time.time() - t_run, 1e-9)
        finished = float(state.info["finished"].mean())
        succ = float(state.info["outcome_success"].mean())
        eta = (n_chunks - i - 1) * (time.time() - tc)
        print(f"  step {(i + 1) * config.chunk_steps:5d}/{n_chunks * config.chunk_steps}  "
              f"{rate:12,.0f} env-steps/s  ETA {eta:6.1f}s  finished {finished:6.1%}  "
              f"success {succ:6.1%}", flush=True)
    outcome = np.asarray(state.info["outcome_failure"])
    finished = np.asarray(state.info["finished"]) > 0
    success = np.asarray(state.info["outcome_success"]) > 0
    summary = {
        "backend": backend,
        "device": device,
        "episodes": int(config.num_envs),
        "steps_per_episode": int(n_chunks * config.chunk_steps),
        "success": int(success.sum()),
        "running_at_end": int((~finished).sum()),
        "failures": {FAILURE_NAMES[k]: int(((outcome == k) & finished & ~success).sum())
                     for k in range(1, len(FAILURE_NAMES))},
        "compile_s": round(compile_s, 2),
        "env_steps_per_s": round(steps_done * config.num_envs / max(time.time() - t_run, 1e-9)),
    }
    with open(os.path.join(workdir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print("summary:", json.dumps(summary))
    print("  (this flight is the position cascade alone, not the docking expert; "
          "it shows the simulator and its speed)")


if __name__ == "__main__":
    app.run(main)
