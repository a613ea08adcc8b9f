"""Multi-host runs: train.py on two processes joined by jax.distributed (--coordinator, --num-processes, --process-id).

Two local processes on localhost, one CPU device each, train the tiny preset on real Pong with --num-devices 2 over
gloo (JAX's CPU collectives). One module fixture launches the run twice through the CLI: fresh to TOTAL with a
checkpoint every FIRST agent steps, process 1 SIGKILLed as soon as its FIRST checkpoint is on disk; then both
processes with --resume, to TOTAL. Every subprocess runs under a timeout, so a hang fails the test instead of
blocking the suite. Mutations each test was run against and caught are named in its docstring.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import train as train_cli
from jax_ddqn import checkpoint, multihost
from jax_ddqn.multihost import PEER_LOST_EXIT
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]
# Global agent steps (8 per iteration: 4 lanes on each process's device); warm-up is the preset's 256, so the FIRST
# checkpoint holds 32 updates and TOTAL 95. 50-step episodes (200 frames): every lane ends one by FIRST.
FIRST, TOTAL = 512, 1_024
FLAGS = [
    "--preset",
    "tiny",
    "--num-devices",
    "2",
    "--total-steps",
    str(TOTAL),
    "--checkpoint-every-env-steps",
    str(FIRST),
    "--log-every-env-steps",
    "128",
    "--max-episode-frames",
    "200",
    "--no-progress",
]
LAUNCH_TIMEOUT_S = 300  # one launch, compile included (about 100 s on 2 busy cores)
PEER_LOST_WAIT_S = 60  # how long the survivor may take to notice (it took about 1 s)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def launch(out: Path, name: str, args: list[str], script: Path = ROOT / "train.py") -> list[subprocess.Popen]:
    """Processes 0 and 1 of one run of `script` (train.py's command line), their output in out/<name>-<i>.log."""
    # rbg keys for the reason tests/test_parallel.py gives (threefry's network init compiles ~3x slower on XLA:CPU).
    # Not jax_share_binary_between_hosts (one compile instead of two at once): process 1 then waits on the binary
    # while process 0's first collective gives up after gloo's 30 s context timeout.
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_DEFAULT_PRNG_IMPL": "rbg",
        "XLA_FLAGS": "--xla_force_host_platform_device_count=1",
    }
    coordinator, procs = f"localhost:{free_port()}", []
    for i in (0, 1):
        with open(out / f"{name}-{i}.log", "w") as log:
            procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        str(script),
                        "--coordinator",
                        coordinator,
                        "--num-processes",
                        "2",
                        "--process-id",
                        str(i),
                        *args,
                    ],
                    cwd=ROOT,
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
    return procs


def wait_all(procs: list[subprocess.Popen], timeout_s: float) -> list[int]:
    """Exit codes; a process still running at the deadline is killed (with the others) and fails the test."""
    deadline = time.monotonic() + timeout_s
    try:
        return [p.wait(timeout=max(0.0, deadline - time.monotonic())) for p in procs]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"a process was still running after {timeout_s} s: a hang")


def learner_digest(ckpt: Path) -> str:
    return hashlib.sha256((ckpt / "learner.msgpack").read_bytes()).hexdigest()


def steps(run_dir: Path) -> list[int]:
    return [checkpoint.read_meta(p)["env_steps"] for p in checkpoint.list_checkpoints(run_dir)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("multihost")
    run_dir = out / "run"
    first = launch(out, "first", [*FLAGS, "--run-dir", str(run_dir)])
    marker = run_dir / "process1" / "checkpoints" / f"step_{FIRST:012d}"
    deadline = time.monotonic() + LAUNCH_TIMEOUT_S
    while not marker.exists() and time.monotonic() < deadline and first[1].poll() is None:
        time.sleep(0.05)
    first[1].send_signal(signal.SIGKILL)
    killed_at = time.monotonic()
    rc_first = wait_all(first, PEER_LOST_WAIT_S)
    noticed_s = time.monotonic() - killed_at
    after_kill = {
        "process0": steps(run_dir),
        "process1": steps(run_dir / "process1"),
        "digests": [learner_digest(d / "checkpoints" / f"step_{FIRST:012d}") for d in (run_dir, run_dir / "process1")],
    }
    # Process 0 one checkpoint ahead, as when process 1 dies while both write one: the resume must start both at
    # the step they share. A copy of FIRST's learner under a later step, so a resume from it would also show.
    ahead = run_dir / "checkpoints" / f"step_{FIRST + 256:012d}"
    shutil.copytree(run_dir / "checkpoints" / f"step_{FIRST:012d}", ahead)
    meta = json.loads((ahead / "meta.json").read_text())
    meta["env_steps"] = meta["counters"]["env_steps"] = FIRST + 256
    meta["counters"]["iteration"] += 256 // 8
    (ahead / "meta.json").write_text(json.dumps(meta))
    rc_resumed = wait_all(launch(out, "resumed", ["--resume", str(run_dir), "--no-progress"]), LAUNCH_TIMEOUT_S)
    return {
        "out": out,
        "run_dir": run_dir,
        "rc_first": rc_first,
        "noticed_s": noticed_s,
        "after_kill": after_kill,
        "rc_resumed": rc_resumed,
    }


def test_the_survivor_of_a_killed_process_exits_at_once_with_a_clear_message(runs):
    """Process 0 leaves within seconds with PEER_LOST_EXIT and a message naming the checkpoint kept, no traceback
    or abort, and no checkpoint written after the kill.

    Caught: the loop's failed collective left to raise (exit 1 with a traceback, then JAX's shutdown barrier
    aborts the process once the dead peer's heartbeat times out, 100 s later)."""
    rc0, rc1 = runs["rc_first"]
    log = (runs["out"] / "first-0.log").read_text()
    assert rc1 == -signal.SIGKILL, "process 1 ended before it was killed: the kill came too late"
    assert rc0 == PEER_LOST_EXIT, log[-3000:]
    assert runs["noticed_s"] < 30
    assert "error: process 0 of 2 lost contact with the other processes" in log, log[-3000:]
    assert f"last checkpoint kept: {runs['run_dir']}/checkpoints/step_{FIRST:012d}" in log
    assert f"with --resume {runs['run_dir']} to continue" in log
    assert "Traceback" not in log and "Check failure" not in log
    assert runs["after_kill"]["process0"] == runs["after_kill"]["process1"] == [FIRST]


def test_both_processes_hold_the_same_learner_after_training_past_warmup(runs):
    """Each process checkpoints its own copy of the learner (params, target, Adam state, update count, rng): the
    files are identical at FIRST (32 updates past warm-up) and at TOTAL, and the learner moved between them.

    Caught: the learner made without data_axis (each process steps on its own device's batch: the digests part)."""
    run_dir = runs["run_dir"]
    assert len(set(runs["after_kill"]["digests"])) == 1
    total = [learner_digest(d / "checkpoints" / f"step_{TOTAL:012d}") for d in (run_dir, run_dir / "process1")]
    assert total[0] == total[1] and total[0] != runs["after_kill"]["digests"][0]
    updates = {m["env_step"]: m["updates"] for m in read_metrics(run_dir) if m["kind"] == "train"}
    assert updates[FIRST] == 32 and updates[TOTAL] == 95  # a resumed segment's first step has no row to add yet


def test_each_process_checkpoints_only_its_own_devices_replay_shard(runs):
    """Caught: act_key not folded with the device index (both devices take the same actions)."""
    run_dir = runs["run_dir"]
    shards = []
    for d in (run_dir, run_dir / "process1"):
        with np.load(d / "checkpoints" / f"step_{TOTAL:012d}" / "replay.npz") as f:
            shards.append({k: f[k] for k in ("frames", "action", "size")})
    assert all(s["frames"].shape[0] == 1 and int(s["size"][0]) > 0 for s in shards)  # [D_local = 1, ...]
    rows = int(shards[0]["size"][0])
    assert not np.array_equal(shards[0]["frames"][0, :rows], shards[1]["frames"][0, :rows])
    assert (shards[0]["action"][0, :rows] != shards[1]["action"][0, :rows]).mean() > 0.5


def test_resume_on_both_processes_continues_from_their_last_shared_checkpoint_to_the_end(runs):
    """Both exit 0 at TOTAL; process 0 (which also held a later checkpoint of its own) resumed at FIRST with the
    replay restored, its metrics cut back to FIRST; only process 0 writes TensorBoard events.

    Caught: each process resuming from its own latest checkpoint (process 0 at FIRST + 256: the start record, and a
    hang, as process 1 runs 32 iterations more)."""
    run_dir = runs["run_dir"]
    assert runs["rc_resumed"] == [0, 0], (runs["out"] / "resumed-0.log").read_text()[-3000:]
    metrics = read_metrics(run_dir)
    starts = [(m["env_step"], m["note"]) for m in metrics if m["kind"] == "start"]
    assert starts == [(0, "fresh run"), (FIRST, f"resumed at {FIRST} env steps with the replay buffer restored")]
    assert [m["env_step"] for m in metrics if m["kind"] == "end"] == [TOTAL]
    assert steps(run_dir / "process1") == [FIRST, TOTAL] and steps(run_dir)[-1] == TOTAL
    assert (run_dir / "tb").is_dir() and not (run_dir / "process1" / "tb").exists()


# The faults run: process 0's first evaluation takes longer than the 30 s the issue gives as gloo's collective
# timeout, then process 1 raises an error of its own, at FAULT_AT agent steps (a chunk is 128).
SLOW_EVAL_S, FAULT_AT = 35, FIRST + 128
FAULTY_TRAIN = f"""
import sys, time
sys.path.insert(0, {str(ROOT)!r})
import train
from jax_ddqn import loop, multihost

real_evaluate, real_count = loop.evaluate, loop.count


def slow_evaluate(*args, **kwargs):  # only process 0 evaluates
    time.sleep({SLOW_EVAL_S})
    return real_evaluate(*args, **kwargs)


def faulty_count(run, *args):
    real_count(run, *args)
    if multihost.process_index() == 1 and run.counters.env_steps >= {FAULT_AT}:
        raise RuntimeError("planted fault on process 1")


loop.evaluate, loop.count = slow_evaluate, faulty_count
sys.exit(train.main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def faults(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("multihost-faults")
    script = out / "faulty_train.py"
    script.write_text(FAULTY_TRAIN)
    flags = [*FLAGS, "--eval-every-env-steps", str(FIRST), "--eval-episodes", "1", "--run-dir", str(out / "run")]
    rcs = wait_all(launch(out, "faults", flags, script), LAUNCH_TIMEOUT_S + SLOW_EVAL_S)
    return dict(rcs=rcs, logs=[(out / f"faults-{i}.log").read_text() for i in (0, 1)], run_dir=out / "run")


def test_an_evaluation_longer_than_the_collectives_timeout_does_not_stop_the_other_process(faults):
    """Process 1 waits out process 0's 35 s evaluation and trains on to FAULT_AT, where the planted fault is raised.

    It now waits at a coordination-service barrier with a timeout of its own (`multihost.wait_for_all`), not inside
    the next device collective, whose timeout is gloo's. Not a discriminating test on this JAX (0.10.2): the code
    before the barrier, run against this test, also waited out a 45 s and a 150 s evaluation inside its next
    collective (2026-12-21), so the 30 s collective timeout the issue reports did not show here. It holds the
    behaviour; a collective implementation with a shorter timeout is what the barrier guards against."""
    evals = [m["env_step"] for m in read_metrics(faults["run_dir"]) if m["kind"] == "eval"]
    assert evals == [FIRST], faults["logs"][0][-3000:]
    assert "planted fault on process 1" in faults["logs"][1], faults["logs"][1][-3000:]


def test_a_processes_own_exception_is_reported_as_itself_and_the_other_process_as_a_lost_peer(faults):
    """Process 1 exits 1 with the planted error's traceback, not as a lost peer; process 0, whose collective with it
    then fails, exits PEER_LOST_EXIT.

    Caught: every exception of a multi-process run treated as a lost peer (process 1 exited PEER_LOST_EXIT saying
    it had lost contact, its own error unreported)."""
    rc0, rc1 = faults["rcs"]
    log0, log1 = faults["logs"]
    assert rc1 == 1, log1[-3000:]
    assert "Traceback" in log1 and "RuntimeError: planted fault on process 1" in log1, log1[-3000:]
    assert "lost contact" not in log1
    assert rc0 == PEER_LOST_EXIT and "error: process 0 of 2 lost contact" in log0, log0[-3000:]


@pytest.mark.parametrize(
    "flags,message",
    [
        (
            ["--coordinator", "localhost:1234", "--num-processes", "2"],
            "--coordinator, --num-processes and --process-id go together",
        ),
        (
            ["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"],
            "invalid --coordinator 'localhost': must be HOST:PORT",
        ),
        (
            ["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "2"],
            "invalid --process-id 2: must be from 0 to 1",
        ),
    ],
)
def test_bad_process_flags_are_refused_before_jax_starts(flags, message, capsys, tmp_path):
    assert train_cli.main([*flags, "--preset", "tiny", "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "error,lost",
    [
        (ValueError("UNKNOWN: Gloo AllGather failed: [pair.cc:538] Read error: Connection reset by peer"), True),
        (RuntimeError("DEADLINE_EXCEEDED: Barrier timed out. Id: eval at 512"), True),
        (RuntimeError("planted fault on process 1"), False),
        (ValueError("invalid eps -1: must be in [0, 1]"), False),
    ],
)
def test_only_a_failed_collective_or_barrier_counts_as_a_lost_peer(error, lost):
    """What the survivors of the runs above raised, and errors of a process's own (caught: any exception a peer)."""
    assert multihost.lost_peer(error) is lost
