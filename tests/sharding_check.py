"""Run by tests/test_sharding.py in a fresh process with 2 host devices (XLA_FLAGS must be set
before jax starts, which the test process is past): evaluates the same episodes on a 1-device
and a 2-device mesh and prints the outcomes as one JSON line.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/sharding_check.py [STEPS]

`agents OUTDIR` instead trains PPO (on the toy env of tests/agents/toy_env.py, no MJX) and the
offline learners with no mesh, a 1-device and a 2-device mesh, including a PPO run killed and
resumed, writes the final states to OUTDIR/*.npz for the test to compare, and prints one JSON
line of what the test checks besides (shardings, collectives, timings):

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/sharding_check.py agents OUT
"""

import json
import os
import re
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tests.*

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dockjax import evaluate, sharding  # noqa: E402
from dockjax.sim import DockingEnv  # noqa: E402
from dockjax.training.config import freeze  # noqa: E402

COLLECTIVES = r"\b(all-gather|all-reduce|all-to-all|collective-permute|reduce-scatter)\b"


def tumbling_policy() -> evaluate.PolicySpec:
    """Hover plus a body-rate command fixed per episode by B's start: hard enough that some
    episodes tip over within a short horizon and the rest time out, so outcomes differ."""

    def init_carry(params, state):
        b = state.info["clean_obs"][24:27]
        return jnp.stack([jnp.sin(89.0 * b[0] + 11.0 * b[2]), jnp.cos(53.0 * b[1] + b[0])]) * 3.0

    def fn(params, carry, state, key):
        return jnp.zeros(8).at[5].set(carry[0]).at[6].set(carry[1]), carry

    return evaluate.PolicySpec(fn=fn, init_carry=init_carry, params=None)


def main() -> None:
    if os.environ.get("DOCKJAX_TEST_CACHE_DIR"):  # as tests/conftest.py: off unless asked
        jax.config.update("jax_compilation_cache_dir", os.environ["DOCKJAX_TEST_CACHE_DIR"])
    if len(sys.argv) > 1 and sys.argv[1] == "agents":
        print("RESULT " + json.dumps(agents_check(jax.devices(), sys.argv[2])))
        return
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 60
    devices = jax.devices()
    assert len(devices) == 2, devices
    env, spec = DockingEnv(), tumbling_policy()
    n = 6
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    cond = evaluate.repeated(evaluate.condition(), n)
    res, times = {}, {}
    for k in (1, 2):
        run = evaluate.make_run(env, spec, steps, mesh=sharding.data_mesh(devices[:k]))
        t0 = time.perf_counter()
        out = run(None, keys, cond)
        res[f"mesh{k}"] = {name: np.asarray(v).tolist() for name, v in out.items()}
        res[f"mesh{k}_devices"] = sorted({d.id for v in out.values() for d in v.sharding.device_set})
        times[f"mesh{k}"] = time.perf_counter() - t0
        if k == 2:
            # 5 episodes pad to 6 and reuse the program just compiled.
            t0 = time.perf_counter()
            out5 = run(None, keys[:5], jax.tree.map(lambda x: x[:5], cond))
            res["mesh2_padded5"] = {name: np.asarray(v).tolist() for name, v in out5.items()}
            times["mesh2_padded5"] = time.perf_counter() - t0
            # Communication inside the compiled program: per-env work must move no batch data.
            mesh = sharding.data_mesh(devices[:2])
            lowered = run.jitted.lower(None, sharding.shard_batch(keys, mesh),
                                       sharding.shard_batch(cond, mesh))
            res["collectives"] = sorted(set(re.findall(COLLECTIVES, lowered.compile().as_text())))
    res["float"] = float_check(devices)
    res["seconds"] = times
    print("RESULT " + json.dumps(res))


def float_check(devices) -> dict:
    """A cheap float program (a vmapped, scanned nonlinear map with replicated params) through
    `sharded_jit` on 1 and 2 devices: MJX's outcomes above are discrete."""

    def fn(params, x):
        def body(h, _):
            h = jnp.tanh(h @ params["w"] + params["b"])
            return h, h.sum(-1)

        return jax.lax.scan(body, x, None, length=20)[1].T  # (B, 20)

    kw, kb, kx = jax.random.split(jax.random.PRNGKey(0), 3)
    params = {"w": jax.random.normal(kw, (16, 16)) / 4, "b": jax.random.normal(kb, (16,))}
    x = jax.random.normal(kx, (8, 16))
    outs = [np.asarray(sharding.sharded_jit(fn, sharding.data_mesh(devices[:k]), (1,), (0,))(params, x))
            for k in (1, 2)]
    return {"max_abs_diff": float(np.abs(outs[0] - outs[1]).max()), "shape": list(outs[0].shape)}


# --------------------------------------------------------------------------------------------
# Learners: PPO on the toy env, the offline learners on synthetic data


class _Killed(Exception):
    pass


def _save(path, tree) -> None:
    np.savez(path, *[np.asarray(x) for x in jax.tree.leaves(tree)])


def _placement(tree) -> list:
    """Per leaf: (device ids, fully replicated), as plain JSON."""
    return [[sorted(d.id for d in x.sharding.device_set), bool(x.sharding.is_fully_replicated)]
            for x in jax.tree.leaves(tree)]


def ppo_check(devices, out: str) -> dict:
    from dockjax import normalization
    from dockjax.agents import ppo
    from tests.agents.toy_env import PointMassEnv

    env = PointMassEnv()
    c = ppo.default_config()
    c.num_envs, c.rollout_steps, c.steps_per_round = 4, 5, 20
    c.num_minibatches, c.update_epochs = 2, 2  # minibatches of 10: 5 per device
    c.actor_lr = c.critic_lr = 3e-3  # big enough that the params move visibly in 3 rounds
    c.actor_hidden_sizes, c.critic_hidden_sizes = (16, 16), (16, 16)
    c.init_log_std, c.rounds = -0.5, 3
    nz = normalization.identity(env.observation_size, env.action_size)
    meshes = {k: sharding.data_mesh(devices[:k]) for k in (1, 2)}
    res, times = {}, {}

    # The 2-device program (one chunk = one round, as `train` runs it below): the gradients
    # of the split minibatches are all-reduced. Compiling it first fills the persistent
    # cache that the runs below then load from.
    t0 = time.perf_counter()
    mesh = meshes[2]
    state = ppo.init(c, env, jax.random.PRNGKey(0))
    _save(os.path.join(out, "ppo_init.npz"), state)
    stacked = ppo.place_state(ppo.stack([state]), mesh)
    text = ppo._sharded_train_chunk(mesh).lower(
        freeze(c), env, sharding.replicate(nz, mesh), stacked, jnp.zeros((1,), jnp.int32), 1,
        jnp.int32(1), None, None, None, None).compile().as_text()
    res["ppo_collectives"] = sorted(set(re.findall(COLLECTIVES, text)))
    times["ppo_lower_mesh2"] = time.perf_counter() - t0

    # Uninterrupted: what `train(seed=0)` does, chunk by chunk.
    for k, mesh in meshes.items():
        t0 = time.perf_counter()
        state = ppo.stack([ppo.init(c, env, jax.random.PRNGKey(0))])  # one run, as `train` stacks it
        for _ in range(c.rounds):
            state, _ = ppo.train_chunk(c, env, nz, state, 1, mesh=mesh)
        times[f"ppo_mesh{k}"] = time.perf_counter() - t0
        res[f"ppo_mesh{k}_per_env"] = _placement((state.env_state, state.ep_return))
        res[f"ppo_mesh{k}_params"] = _placement((state.actor_params, state.critic_opt_state))
        _save(os.path.join(out, f"ppo_mesh{k}.npz"), jax.tree.map(lambda x: x[0], state))

    # `train` killed after round 2's progress line (round 1 checkpointed), then resumed: on
    # 2 devices, and a 1-device run resumed on 2 devices.
    for first, then in ((2, 2), (1, 2)):
        tag, lines = f"resume_mesh{first}_mesh{then}", []

        def dies_second(line, lines=lines):
            lines.append(line)
            if sum("ETA" in m for m in lines) == 2:  # round 2's progress line: round 1 is saved
                raise _Killed

        t0 = time.perf_counter()
        workdir = os.path.join(out, f"ppo_{tag}")
        try:
            ppo.train(c, env, [ppo.Run(workdir)], chunk_rounds=1, mesh=meshes[first],
                      print_fn=dies_second)
        except _Killed:
            pass
        lines.clear()
        (state,), _ = ppo.train(c, env, [ppo.Run(workdir)], chunk_rounds=1, mesh=meshes[then],
                                print_fn=lines.append)
        times[f"ppo_{tag}"] = time.perf_counter() - t0
        res[f"ppo_{tag}_first_line"] = lines[0]
        _save(os.path.join(out, f"ppo_{tag}.npz"), state)
    res["ppo_seconds"] = times
    return res


def offline_check(devices, out: str) -> dict:
    from dockjax import normalization
    from dockjax.agents import offline_train, td3bc
    from dockjax.data import transitions as table
    from tests.agents.conftest import LinearPolicyData

    data = LinearPolicyData(n=512)
    nz = normalization.from_data(data.observations, data.actions)
    c = td3bc.default_config()
    c.hidden_sizes, c.batch_size = (32, 32), 64
    res, times = {}, {}

    t0 = time.perf_counter()
    mesh = sharding.data_mesh(devices[:2])
    tr = offline_train.place(table.normalize(data.transitions(), nz), mesh)
    low, high = offline_train.action_range(tr.actions)
    state = offline_train.place(td3bc.init(c, jax.random.PRNGKey(0), data.obs_dim, data.act_dim,
                                           nz, low, high), mesh)
    _save(os.path.join(out, "td3bc_init.npz"), state)
    text = offline_train._sharded_train_chunk(mesh).lower(
        td3bc.update, freeze(c), state, tr, 10).compile().as_text()
    res["td3bc_collectives"] = sorted(set(re.findall(COLLECTIVES, text)))
    times["td3bc_lower_mesh2"] = time.perf_counter() - t0

    for k in (1, 2):
        t0 = time.perf_counter()
        state = offline_train.run("td3bc", c, data.transitions(), nz,
                                  os.path.join(out, f"td3bc_mesh{k}"), total_updates=30,
                                  chunk_updates=10, print_fn=lambda *a: None,
                                  mesh=sharding.data_mesh(devices[:k]))
        times[f"td3bc_mesh{k}"] = time.perf_counter() - t0
        _save(os.path.join(out, f"td3bc_mesh{k}.npz"), state)
        res[f"td3bc_mesh{k}_state"] = _placement(state)
    res["offline_seconds"] = times
    return res


def agents_check(devices, out: str) -> dict:
    assert len(devices) == 2, devices
    t0 = time.perf_counter()
    res = {**ppo_check(devices, out), **offline_check(devices, out)}
    res["total_seconds"] = time.perf_counter() - t0
    return res


if __name__ == "__main__":
    main()
