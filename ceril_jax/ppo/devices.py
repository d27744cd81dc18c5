"""Data parallelism on JAX's own runtime: one `Mesh` over a `data` axis.

The env batch (env states, encoder carries, episode statistics) is sharded over the
mesh's devices along the env axis; parameters, optimiser states, keys and counters are
replicated. The trainer's jitted programs take and return the runner with these
shardings, so XLA partitions the rollout, event synthesis and updates over the devices
and inserts the all-reduces the gradients (means over the global minibatch) need. The
numbers are those of one device up to float32 reassociation: the same global batch, the
same random streams (JAX's partitionable threefry draws the same values however an
array is sharded).

Several processes (`jax.distributed.initialize`) run the same program on a mesh of
every process's devices; each process steps the envs of its own devices.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA = "data"
# Runner fields with the env batch as their leading axis; everything else is replicated.
BATCHED_FIELDS = ("env_state", "carry", "reset", "stats")


def mesh_devices(count: int = 0) -> list:
    """The first `count` devices of every process (0: all of them), process by process."""
    chosen = []
    for process in range(jax.process_count()):
        local = [d for d in jax.devices() if d.process_index == process]
        chosen += local[: count or None]
    return chosen


def check(devices: int, num_envs: int) -> None:
    """Named errors for a device count the machine or the env batch cannot take."""
    available = jax.local_device_count()
    if isinstance(devices, bool) or not isinstance(devices, int) or not 0 <= devices <= available:
        raise ValueError(
            f"devices={devices!r} is invalid: allowed values are 0 (all) to {available}, "
            f"the local {jax.default_backend()} devices of this process"
        )
    total = (devices or available) * jax.process_count()
    if num_envs % total:
        raise ValueError(
            f"ppo.num_envs={num_envs} is invalid with devices={devices or available} x {jax.process_count()} "
            f"process(es): the env batch is split evenly over {total} devices, so ppo.num_envs must divide by {total}"
        )


def data_mesh(devices: int = 0) -> Mesh:
    return Mesh(np.array(mesh_devices(devices)), (DATA,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def per_shard(f, mesh: Mesh):
    """`f` over arguments batched along axis 0, run on each device's shard of the batch
    separately (`shard_map`): a host-bridged env's host call then takes that device's
    envs alone, from its own host vector."""
    spec = PartitionSpec(DATA)
    return jax.shard_map(f, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)


def runner_shardings(runner: Any, mesh: Mesh) -> Any:
    """The runner's shardings (a pytree of its structure): the env batch split over
    `data`, the rest replicated."""
    batched, whole = NamedSharding(mesh, PartitionSpec(DATA)), replicated(mesh)
    fields = {
        name: jax.tree.map(lambda _: batched if name in BATCHED_FIELDS else whole, getattr(runner, name))
        for name in runner.__dataclass_fields__
    }
    return runner.replace(**fields)
