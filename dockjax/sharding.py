"""Data parallelism over every visible device: one 1-D mesh, axis 'data'.

Batches (envs, episodes, minibatches) are split along their leading axis over 'data';
parameters are replicated. The same code runs on 1 device (a 1-device mesh is a no-op
sharding) or N, and on several hosts once `maybe_initialize_distributed()` has run.

Why GSPMD (`jit` with in/out shardings) and not `shard_map`: the rollouts and evaluations
draw per-env keys with `jax.random.split(key, B)` over the *global* batch, and read
`keys[0]`; under `shard_map` each shard would see its local batch and its own `keys[0]`,
so the numbers would change with the device count. With GSPMD the program keeps its
single-device meaning exactly and the compiler partitions the vmapped batch axis (every
env is independent, so nothing in the scan needs to cross devices).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

AXIS = "data"

# Set by a cluster launcher when more than one process takes part; one process alone
# (e.g. `srun -n 1`, `mpirun -n 1`) needs no coordinator.
_COORDINATOR_VARS = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")
_WORLD_SIZE_VARS = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE")


def _env_int(names: Sequence[str]) -> int | None:
    for name in names:
        value = os.environ.get(name)
        if value:
            return int(value)
    return None


def maybe_initialize_distributed() -> bool:
    """Join a multi-process JAX job when the environment says there is one; else no-op.

    Call it first thing, before any JAX computation (initialization must precede backend
    start-up). Returns whether this process is (now) part of a distributed job.
    """
    if jax.distributed.is_initialized():
        return True
    address = next((os.environ[v] for v in _COORDINATOR_VARS if os.environ.get(v)), None)
    if address is not None:
        jax.distributed.initialize(
            coordinator_address=address,
            num_processes=_env_int(("JAX_NUM_PROCESSES", "NUM_PROCESSES")),
            process_id=_env_int(("JAX_PROCESS_ID", "PROCESS_ID")),
        )
        return True
    if (_env_int(_WORLD_SIZE_VARS) or 1) > 1:
        # SLURM / Open MPI: JAX's own cluster detection finds address, size and rank.
        jax.distributed.initialize()
        return True
    return False


def data_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh over `devices` (default: every device of every process), axis 'data'."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("data_mesh: no devices given")
    # Auto axes: the compiler propagates the sharding through the program (GSPMD); explicit
    # axes would make every op's sharding part of its type and reject ambiguous ones.
    return Mesh(np.asarray(devs), (AXIS,), axis_types=(AxisType.Auto,))


def num_shards(mesh: Mesh) -> int:
    return int(mesh.shape[AXIS])


def batch_sharding(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Arrays split along dimension `axis` over 'data' (trailing dimensions whole)."""
    return NamedSharding(mesh, PartitionSpec(*([None] * axis), AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def pad_to_multiple(n: int, mesh: Mesh) -> int:
    """The least multiple of the device count that is >= n (and >= one per device)."""
    k = num_shards(mesh)
    return max(k, -(-int(n) // k) * k)


def _leading_size(tree: Any, axis: int = 0) -> int:
    sizes = {int(np.shape(x)[axis]) for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"batch leaves disagree on the size of axis {axis}: {sorted(sizes)}")
    return sizes.pop()


def check_divisible(n: int, mesh: Mesh) -> None:
    k = num_shards(mesh)
    if n % k:
        raise ValueError(
            f"batch size {n} is not divisible by the {k} devices of the '{AXIS}' mesh axis; "
            f"pad it to {pad_to_multiple(n, mesh)} (dockjax.sharding.pad_batch)"
        )


def shard_batch(tree: Any, mesh: Mesh, axis: int = 0) -> Any:
    """Place every leaf of `tree` split along `axis` over 'data'."""
    if not jax.tree.leaves(tree):
        return tree
    check_divisible(_leading_size(tree, axis), mesh)
    return jax.device_put(tree, batch_sharding(mesh, axis))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place a full copy of every leaf of `tree` on every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))


def pad_batch(tree: Any, size: int) -> Any:
    """Grow the leading axis of every leaf to `size` by repeating its last row: a padded
    entry is a real (duplicated) sample, so it cannot produce NaNs or new compile shapes."""
    n = _leading_size(tree)
    if size < n:
        raise ValueError(f"pad_batch: size {size} < batch size {n}")
    if size == n:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], size - n, axis=0)]), tree)


def sharded_jit(
    fn: Callable,
    mesh: Mesh,
    batch_argnums: Sequence[int],
    replicated_argnums: Sequence[int] = (),
    out_shardings: Any = None,
    **jit_kwargs,
) -> Callable:
    """`jax.jit(fn)` with batch arguments split on 'data' and the others replicated.

    `out_shardings` defaults to the batch sharding for every output (leading axis = batch);
    pass a pytree prefix of shardings for other layouts (e.g. time-major trajectories, see
    `batch_sharding(mesh, 1)`). The returned function places its arguments itself (with
    the divisibility check of `shard_batch`), so host arrays and arrays committed to one
    device are both accepted. `.jitted` is the underlying jitted function (for `.lower`).
    """
    batch_argnums = tuple(batch_argnums)
    replicated_argnums = tuple(replicated_argnums)
    if set(batch_argnums) & set(replicated_argnums):
        raise ValueError("an argument cannot be both batch-sharded and replicated")
    nargs = max(batch_argnums + replicated_argnums, default=-1) + 1
    in_shardings = tuple(
        batch_sharding(mesh) if i in batch_argnums else replicated(mesh) for i in range(nargs)
    )
    jitted = jax.jit(
        fn,
        in_shardings=in_shardings,
        out_shardings=batch_sharding(mesh) if out_shardings is None else out_shardings,
        **jit_kwargs,
    )

    def call(*args):
        if len(args) != nargs:
            raise TypeError(f"expected {nargs} positional arguments, got {len(args)}")
        placed = [shard_batch(a, mesh) if i in batch_argnums else replicate(a, mesh)
                  for i, a in enumerate(args)]
        return jitted(*placed)

    call.jitted = jitted
    return call


def to_host(tree: Any) -> Any:
    """numpy copies of (possibly sharded, possibly multi-host) arrays: on several processes a
    global array is not addressable in full here, so gather it first."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)
