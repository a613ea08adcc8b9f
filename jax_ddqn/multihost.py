"""Several processes (one per host or accelerator) running one program over one mesh of all their devices.

`initialize` joins this process to the others (`jax.distributed`); each then builds the [D, ...] arrays from the
slices of its own devices and reads back only those (`parallel.shard`, `parallel.local_part`), keeps its own run
files in `process_dir` (process 0's is the run directory itself), and leaves the loop with the others
(`signal_on_any`, `wait_for_all`). A process that loses a peer exits at once (`exit_if_peer_lost`). In a run of
one process every function here is a no-op or its one-process answer.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils

from jax_ddqn.config import ConfigError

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
