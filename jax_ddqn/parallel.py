"""Data parallelism over devices: one replay shard per device, gradients summed so every device holds one learner.

A `Config` describes one device: its shard holds `replay_capacity` transitions of its `num_envs` lanes and it
samples `batch_size` of them per update, so the global batch is D * batch_size. The learner state is replicated
(`REPLICATED`); replay shards and the step rows written into them carry a leading [D] axis split over the
devices (`SHARDED`), one slice each. Inside `shard_map` the learner (`make_learner(..., data_axis=DATA_AXIS)`)
sums what the update needs over the devices, so its step is the one-device step on the devices' batches
concatenated.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jax_ddqn import replay
from jax_ddqn.config import Config
from jax_ddqn.learner import make_learner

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
    """A 1-D mesh, axis `DATA_AXIS`, over the first `num_devices` of `jax.devices()` (all by default)."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else num_devices
    if not 1 <= n <= len(devices):
        raise ValueError(f"num_devices={num_devices}: must be from 1 to the {len(devices)} devices there are")
    return jax.make_mesh((n,), (DATA_AXIS,), devices=devices[:n])


def replicate(tree, mesh: Mesh):
    """`tree` (a LearnerState) placed whole on every device of `mesh`."""
    return jax.device_put(tree, NamedSharding(mesh, REPLICATED))


def shard(per_device: Sequence, mesh: Mesh):
    """Pytrees of one structure, one per device (replay shards, step rows), stacked [D, ...], slice d on device d.

    Stacked in host memory, so each device receives only its own slice and no device ever holds all D.
    """
    if len(per_device) != mesh.size:
        raise ValueError(f"{len(per_device)} pytrees for a mesh of {mesh.size} devices: need one per device")
    return jax.device_put(jax.tree.map(lambda *xs: np.stack(xs), *per_device), NamedSharding(mesh, SHARDED))


def init_replay(c: Config, mesh: Mesh) -> replay.ReplayState:
    """An empty replay shard per device of `mesh`, each as `replay.init` makes one for `c`, stacked [D, ...].

    Built inside jit with sharded outputs, so each device allocates only its own shard: stacking D buffers
    first would hold all D on one device, which at Atari scale is more than a GPU has.
    """
    def stacked():
        one = replay.init(c.replay_capacity, c.num_envs, (c.screen_size, c.screen_size), c.frame_stack,
                          prioritized=c.per_alpha > 0)
        return jax.tree.map(lambda x: jnp.stack([x] * mesh.size), one)

    return jax.jit(stacked, out_shardings=NamedSharding(mesh, SHARDED))()


def on_devices(f: Callable, mesh: Mesh, in_specs: tuple, out_specs) -> Callable:
    """`f` written for one device's arguments, run on every device of `mesh` inside `shard_map`.

    A `SHARDED` argument or result has its leading [D] axis outside and none inside, where each device sees
    its own slice; a `REPLICATED` one is the same pytree outside and in. A spec may also be a pytree of specs
    over a prefix of its argument's pytree (a NamedTuple of specs, one per field, for a carry that mixes the
    two). `out_specs` is one spec for a single result, or a tuple of them for a tuple of results.
    """
    def each_sharded(transform, specs, tree):
        return jax.tree.map(lambda spec, sub: jax.tree.map(transform, sub) if spec == SHARDED else sub,
                            specs, tree, is_leaf=lambda spec: isinstance(spec, P))

    def body(*args):
        out = f(*each_sharded(lambda x: x[0], in_specs, args))
        return each_sharded(lambda x: x[None], out_specs, out)

    return shard_map(body, mesh, in_specs, out_specs)


def first_device(tree):
    """A replicated pytree's copy on its mesh's first device: what code written for one device (evaluation) takes."""
    return jax.tree.map(lambda x: min(x.addressable_shards, key=lambda shard: shard.device.id).data, tree)


def make_data_parallel_learn(c: Config, n_actions: int, mesh: Mesh) -> Callable:
    """Jitted (state, shards) -> (state, shards, metrics): `Learner.learn`'s K updates on every device at once.

    Each device samples from its own shard and sets its own PER priorities; the state and the metrics are
    the global batch's, identical on every device. The shards are donated, as `Learner.learn`'s buffer.
    """
    learner = make_learner(c, n_actions, data_axis=DATA_AXIS)
    learn = on_devices(learner.learn, mesh, (REPLICATED, SHARDED), (REPLICATED, SHARDED, REPLICATED))
    return jax.jit(learn, donate_argnums=1)


def make_data_parallel_add(c: Config, mesh: Mesh) -> Callable:
    """Jitted (shards, rows) -> shards: `replay.add` of rows [D, N, ...] (slice d into shard d); shards donated."""
    add = partial(replay.add, frame_stack=c.frame_stack)
    return jax.jit(on_devices(add, mesh, (SHARDED, SHARDED), SHARDED), donate_argnums=0)
