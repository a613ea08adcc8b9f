"""One training process per run directory: a second one (a resume started while the first still runs) would
interleave its metrics, checkpoints and TensorBoard events with the first's.

An advisory `flock` on RUN_DIR/.lock, held while `train` runs. The kernel drops it when the holder exits however it
exits (SIGKILL included), so a crashed run never leaves a stale lock, and a run directory moved between machines
carries none. This process may reopen a directory it holds (a notebook training then resuming in one kernel)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import IO

LOCK_FILE = ".lock"
_held: dict[Path, IO[str]] = {}  # run directory (resolved) -> its open, flocked lock file


class RunDirInUseError(RuntimeError):
    pass


def lock_run_dir(run_dir: Path) -> None:
    """Take `run_dir` for this process until `holding_run_dirs` exits, or raise RunDirInUseError naming the holder."""
    key = run_dir.resolve()
    if key in _held:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = open(run_dir / LOCK_FILE, "a+")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        who = lock.read().strip() or "a process that did not say which"
        lock.close()
        raise RunDirInUseError(
            f"run directory {run_dir} is in use by another training process ({who}); let it finish or stop it "
            f"first (kill -TERM <pid> saves a checkpoint, then --resume continues), or train into another "
            f"--run-dir"
        ) from None
    lock.truncate(0)
    lock.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    lock.flush()
    _held[key] = lock


def holder_pid(run_dir: Path) -> int | None:
    """The PID of the process on this machine that holds `run_dir` (as `lock_run_dir` wrote it into the lock), or
    None when no process holds it, or one on another host does."""
    path = run_dir / LOCK_FILE
    if not path.is_file():
        return None
    with open(path) as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            words = lock.read().split()  # "pid N on HOST"
            return int(words[1]) if words[:1] == ["pid"] and words[2:] == ["on", socket.gethostname()] else None
        fcntl.flock(lock, fcntl.LOCK_UN)  # free: nothing holds it
        return None


@contextlib.contextmanager
def holding_run_dirs() -> Iterator[None]:
    """Every run directory locked inside is released on the way out, by a return or an exception alike."""
    try:
        yield
    finally:
        while _held:
            _held.popitem()[1].close()
