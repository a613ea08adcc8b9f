"""Data parallelism over devices: one replay shard per device, gradients summed so every device holds one learner.

A `Config` describes one device: its shard holds `replay_capacity` transitions of its `num_envs` lanes and it
samples `batch_size` of them per update, so the global batch is D * batch_size. The learner state is replicated
(`REPLICATED`); replay shards and the step rows written into them carry a leading [D] axis split over the
devices (`SHARDED`), one slice each. Inside `shard_map` the learner (`make_learner(..., data_axis=DATA_AXIS)`)
sums what the update needs over the devices, so its step is the one-device step on the devices' batches
concatenated.

Several processes (`initialize`, one per host or accelerator) run the same program over one mesh of every
process's devices: each builds the [D, ...] arrays from the slices of its own devices (`shard`, `from_local`)
and reads back only those (`local_part`), and each keeps its own run files in `process_dir` (process 0's is the
run directory itself).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import sys
import traceback
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jax_ddqn import replay
from jax_ddqn.config import Config, ConfigError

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


PEER_LOST_EXIT = 75  # EX_TEMPFAIL: another process died; the run resumes from its last checkpoint


def initialize(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """`jax.distributed.initialize` for one of `num_processes` processes, or nothing when all three are None.

    Must run before anything touches a device (JAX fixes the device list when its backend starts). Every argument
    is checked first, so a typo is a ConfigError here instead of a coordinator waited on for minutes. On CPUs
    the processes' collectives go over gloo (`jax_cpu_collectives_implementation`, gloo by default)."""
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if not any(given):
        return
    if not all(given):
        raise ConfigError(
            "--coordinator, --num-processes and --process-id go together: give all three on every "
            "process (none for a one-process run)"
        )
    host_port = re.fullmatch(r"([^\s:]+|\[[0-9a-fA-F:]+\]):(\d+)", coordinator)  # host, or [IPv6]
    if host_port is None or not 0 < int(host_port[2]) < 65536:
        raise ConfigError(
            f"invalid --coordinator {coordinator!r}: must be HOST:PORT (process 0's address and a free "
            f"port on it, e.g. 10.0.0.1:1234), the same on every process"
        )
    if num_processes < 1:
        raise ConfigError(f"invalid --num-processes {num_processes}: must be >= 1")
    if not 0 <= process_id < num_processes:
        raise ConfigError(
            f"invalid --process-id {process_id}: must be from 0 to {num_processes - 1} "
            f"(--num-processes {num_processes}), a different one on each process"
        )
    jax.distributed.initialize(coordinator, num_processes, process_id)


def process_index() -> int:
    """This process's index among the `initialize`d ones (0 for a run of one), without starting JAX's backend."""
    return jax.process_index() if jax.distributed.is_initialized() else 0


def several_processes() -> bool:
    """Whether this run has processes besides this one: every collective below is a no-op when it has not."""
    return jax.process_count() > 1


def is_lead() -> bool:
    """Process 0, which logs the run, evaluates and keeps best/ (the only process of a run of one)."""
    return process_index() == 0


def process_dir(run_dir: str | Path) -> Path:
    """Where this process keeps its config and checkpoints: the run directory for process 0, RUN_DIR/process<i>
    for process i. One directory per process, so hosts need no shared filesystem and never write the same file."""
    index = process_index()
    return Path(run_dir) if index == 0 else Path(run_dir) / f"process{index}"


def signal_on_any(name: str | None) -> str | None:
    """The stop signal this or any other process received (None if none did): every process must leave the loop
    at the same pass, or the others wait forever in the next chunk's collectives. Collective: all processes call."""
    if not several_processes():
        return name
    received = [int(n) for n in all_processes(np.int32(signal.Signals[name] if name else 0)) if n]
    return signal.Signals(received[0]).name if received else None


def all_processes(x: np.ndarray) -> np.ndarray:
    """Every process's `x` (one shape on all), stacked [P, ...] in process order. Collective: all processes call."""
    return np.reshape(multihost_utils.process_allgather(x), (jax.process_count(), *np.shape(x)))


# How long the others wait for process 0's evaluation, at a coordination-service barrier with this timeout of its own
# rather than inside the next device collective, whose timeout is the collective implementation's: a long
# evaluation (many episodes, a slow game) must not look like a lost peer.
EVAL_WAIT_S = 3 * 3600


def wait_for_all(name: str, timeout_s: float = EVAL_WAIT_S) -> None:
    """Every process waits here until all have come (process 0 from its evaluation). Collective: all call, with the
    same `name` (unique per use)."""
    if several_processes():
        from jax._src import distributed  # the client's barrier has no public wrapper in the JAX releases we support

        distributed.global_state.client.wait_at_barrier(name, timeout_in_ms=int(timeout_s * 1000))


# What a failed collective or barrier says when another process is gone: gloo's transport ("Gloo AllGather
# failed: ... Connection reset by peer", raised as a ValueError by the collective's dispatch) or the coordination
# service's (a missed heartbeat, an unavailable task, a barrier that timed out).
PEER_LOST_MARKS = re.compile(
    r"gloo|connection (reset|closed|refused)|heartbeat|barrier|DEADLINE_EXCEEDED|UNAVAILABLE|coordination service",
    re.IGNORECASE,
)


def lost_peer(error: BaseException) -> bool:
    """Whether `error` is how this process learns that another one is gone (`PEER_LOST_MARKS`). Any other exception
    is this process's own, to be reported as itself."""
    return bool(PEER_LOST_MARKS.search(f"{type(error).__name__}: {error}"))


@contextlib.contextmanager
def exit_if_peer_lost(run_dir: str, kept: Callable[[], str]):
    """Around a multi-process run: a lost peer (`lost_peer`) exits this process with PEER_LOST_EXIT, naming the
    checkpoint `kept()` gives; any other exception is this process's own, reported as itself (its traceback) before
    it exits 1. Both leave with `os._exit`: at a normal exit JAX waits in a shutdown barrier for the peers, which are
    gone or about to go, until a heartbeat times out, then aborts with a core dump. A run of one raises as usual."""
    try:
        yield
    except Exception as e:
        if not several_processes():
            raise
        if lost_peer(e):
            exit_peer_lost(e, run_dir, kept())
        traceback.print_exc()
        print(
            f"error: process {process_index()} of {jax.process_count()} stopped by its own error above",
            file=sys.stderr,
            flush=True,
        )
        sys.stdout.flush()
        os._exit(1)


def exit_peer_lost(error: BaseException, run_dir: str, kept: str) -> None:
    """Leave at once, exit code PEER_LOST_EXIT, after a collective with the other processes failed.

    `os._exit` rather than an exception: at a normal exit JAX waits in a shutdown barrier for the dead peer until
    its heartbeat times out, then aborts with a core dump."""
    print(
        f"error: process {process_index()} of {jax.process_count()} lost contact with the other processes "
        f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}); another process has most "
        f"likely died. Stopped without a final checkpoint; last checkpoint kept: {kept}. Restart every process "
        f"with --resume {run_dir} to continue from the newest checkpoint they all have.",
        file=sys.stderr,
        flush=True,
    )
    sys.stdout.flush()
    os._exit(PEER_LOST_EXIT)


def data_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh, axis `DATA_AXIS`, over the first `num_devices` of `jax.devices()` (all by default).

    With several processes it must span all of them (every process steps the envs of its own devices)."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else num_devices
    if not 1 <= n <= len(devices):
        raise ValueError(f"num_devices={num_devices}: must be from 1 to the {len(devices)} devices there are")
    if several_processes() and n != len(devices):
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
