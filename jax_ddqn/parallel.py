"""Data parallelism over devices: one replay shard per device, gradients summed so every device holds one learner.

A `Config` describes one device: its shard holds `replay_capacity` transitions of its `num_envs` lanes and it
samples `batch_size` of them per update, so the global batch is D * batch_size. The learner state is replicated
(`REPLICATED`); replay shards and the step rows written into them carry a leading [D] axis split over the
devices (`SHARDED`), one slice each. Inside `shard_map` the learner (`make_learner(..., data_axis=DATA_AXIS)`)
sums what the update needs over the devices, so its step is the one-device step on the devices' batches
concatenated.

With several processes (jax_ddqn/multihost.py) the mesh spans every process's devices: each builds the [D, ...]
arrays from the slices of its own devices (`shard`, `from_local`) and reads back only those (`local_part`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jax_ddqn import multihost, replay
from jax_ddqn.config import Config

DATA_AXIS = "data"
REPLICATED = P()  # the same value on every device: learner state, metrics
SHARDED = P(DATA_AXIS)  # a leading [D] axis, slice d on device d: replay shards, step rows

if hasattr(jax, "shard_map"):
    _shard_map, _UNCHECKED = jax.shard_map, {"check_vma": False}
else:  # JAX releases before `jax.shard_map` (the keyword was named check_rep then)
    from jax.experimental.shard_map import shard_map as _shard_map

    _UNCHECKED = {"check_rep": False}


def shard_map(f: Callable, mesh: Mesh, in_specs, out_specs) -> Callable:
    """`jax.shard_map` without its replication check, which the data-parallel learner needs (`make_learner`)."""
    return _shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, **_UNCHECKED)


def data_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh, axis `DATA_AXIS`, over the first `num_devices` of `jax.devices()` (all by default).

    With several processes it must span all of them (every process steps the envs of its own devices)."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else num_devices
    if not 1 <= n <= len(devices):
        raise ValueError(f"num_devices={num_devices}: must be from 1 to the {len(devices)} devices there are")
    if multihost.several_processes() and n != len(devices):
        raise ValueError(
            f"num_devices={num_devices}: must be all {len(devices)} devices of the "
            f"{jax.process_count()} processes ({jax.local_device_count()} on this one)"
        )
    return jax.make_mesh((n,), (DATA_AXIS,), devices=devices[:n])


def local_indices(mesh: Mesh) -> list[int]:
    """The mesh positions d of this process's devices, ascending: slices [d] of a SHARDED array it holds."""
    order = list(mesh.devices.flat)
    return sorted(order.index(device) for device in mesh.local_devices)


def replicate(tree, mesh: Mesh):
    """`tree` (a LearnerState) placed whole on every device of `mesh`."""
    return jax.device_put(tree, NamedSharding(mesh, REPLICATED))


def shard(per_device: Sequence, mesh: Mesh):
    """Pytrees of one structure, one per device of this process (`local_indices` order), as one pytree of
    SHARDED [D, ...] arrays over `mesh`: slice d on device d, each process giving its own devices' slices.

    Stacked in host memory, so each device receives only its own slice and no device ever holds all D.
    """
    local = len(mesh.local_devices)
    if len(per_device) != local:
        raise ValueError(
            f"{len(per_device)} pytrees for the {local} devices of the mesh on this process: need one per device"
        )
    return jax.tree.map(partial(from_local, mesh=mesh), jax.tree.map(lambda *xs: np.stack(xs), *per_device))


def from_local(local: np.ndarray, mesh: Mesh) -> jax.Array:
    """A SHARDED [D, ...] array from this process's slices of it, stacked [D_local, ...] in `local_indices` order."""
    return jax.make_array_from_process_local_data(NamedSharding(mesh, SHARDED), np.asarray(local))


def local_part(x) -> np.ndarray:
    """This process's slices of a SHARDED array, stacked [D_local, ...]; the whole array when it is all here."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        return np.asarray(x)
    shards = sorted(x.addressable_shards, key=lambda shard: shard.index[0].start)
    return np.concatenate([np.asarray(shard.data) for shard in shards])


def local_shape(x) -> tuple[int, ...]:
    """The shape `local_part(x)` has, without copying anything to the host."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        return tuple(x.shape)
    return (len(x.addressable_shards) * x.sharding.shard_shape(x.shape)[0], *x.shape[1:])


def to_host(x) -> np.ndarray:
    """The whole of a small SHARDED array on every process (gathered from the others'); collective if several."""
    return (
        np.asarray(x)
        if not isinstance(x, jax.Array) or x.is_fully_addressable
        else multihost_utils.process_allgather(x, tiled=True)
    )


def init_replay(c: Config, mesh: Mesh) -> replay.ReplayState:
    """An empty replay shard per device of `mesh`, each as `replay.init` makes one for `c`, stacked [D, ...].

    Built inside jit with sharded outputs, so each device allocates only its own shard: stacking D buffers
    first would hold all D on one device, which at Atari scale is more than a GPU has.
    """

    def stacked():
        return jax.tree.map(lambda x: jnp.stack([x] * mesh.size), replay.for_config(c))

    return jax.jit(stacked, out_shardings=NamedSharding(mesh, SHARDED))()


def on_devices(f: Callable, mesh: Mesh, in_specs: tuple, out_specs) -> Callable:
    """`f` written for one device's arguments, run on every device of `mesh` inside `shard_map`.

    A `SHARDED` argument or result has its leading [D] axis outside and none inside, where each device sees
    its own slice; a `REPLICATED` one is the same pytree outside and in. A spec may also be a pytree of specs
    over a prefix of its argument's pytree (a NamedTuple of specs, one per field, for a carry that mixes the
    two). `out_specs` is one spec for a single result, or a tuple of them for a tuple of results.
    """

    def each_sharded(transform, specs, tree):
        return jax.tree.map(
            lambda spec, sub: jax.tree.map(transform, sub) if spec == SHARDED else sub,
            specs,
            tree,
            is_leaf=lambda spec: isinstance(spec, P),
        )

    def body(*args):
        out = f(*each_sharded(lambda x: x[0], in_specs, args))
        return each_sharded(lambda x: x[None], out_specs, out)

    return shard_map(body, mesh, in_specs, out_specs)


def first_device(tree):
    """A replicated pytree's copy on its mesh's first device: what code written for one device (evaluation) takes."""
    return jax.tree.map(lambda x: min(x.addressable_shards, key=lambda shard: shard.device.id).data, tree)
