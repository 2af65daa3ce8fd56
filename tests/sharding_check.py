"""Run by tests/test_sharding.py in a fresh process with 2 host devices (XLA_FLAGS must be set
before jax starts, which the test process is past): evaluates the same episodes on a 1-device
and a 2-device mesh and prints the outcomes as one JSON line.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/sharding_check.py [STEPS]
"""

import json
import os
import re
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/dockjax-jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dockjax import evaluate, sharding  # noqa: E402
from dockjax.sim import DockingEnv  # noqa: E402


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
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 60
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    devices = jax.devices()
    assert len(devices) == 2, devices
    env, spec = DockingEnv(), tumbling_policy()
    n = 6
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    cond = jax.tree.map(lambda x: jnp.repeat(x[None], n), evaluate.condition())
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
            res["collectives"] = sorted(set(re.findall(
                r"\b(all-gather|all-reduce|all-to-all|collective-permute|reduce-scatter)\b",
                lowered.compile().as_text())))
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


if __name__ == "__main__":
    main()
