"""What a clone carries: code, pages and each run's small files, not the lab's checkpoints. A done or ended run keeps
config.json and metrics.jsonl (the tuning history's runs a summary.json) and a checkpoint only where a committed
probe names it; a partial run keeps one carry, replaced at each `archive`; the tracked binaries stay within a
budget. A run's full checkpoints live in its live directory (runs/studies/STUDY/RUN) on the machine that trained
it, and every carry the lab ever committed stays in the history."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np

from jax_ddqn import checkpoint
from jax_ddqn.learner import LearnerState
from studies import lab, plans, rundata

# Bytes of tracked files that git would call binary (a NUL byte in the first 8000): checkpoints, pictures, the
# shipped agent's replay-free learner. 19,545,773 bytes (36 files) when the budget was set, after the carries of
# the ten ended runs of the data-efficient study left the tree (55.5 MB, 56 files, before); the four partial runs'
# carries are 15.6 MB of it. The margin holds one more partial run's carry (2 to 5 MB), not a second.
BINARY_BUDGET_BYTES = 25_000_000


def tracked_binaries() -> dict[str, int]:
    """Every tracked file that git's heuristic calls binary, with its size."""
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=plans.ROOT, capture_output=True, check=True).stdout
    sizes = {}
    for name in filter(None, listed.decode().split("\0")):
        path = plans.ROOT / name
        if path.is_file() and b"\0" in path.read_bytes()[:8000]:
            sizes[name] = path.stat().st_size
    return sizes


def test_the_tracked_binaries_stay_within_their_budget():
    sizes = tracked_binaries()
    total = sum(sizes.values())
    largest = sorted(sizes, key=sizes.get, reverse=True)[:5]
    assert any(name.endswith(".msgpack") for name in sizes), "the check found no checkpoint: it reads nothing"
    assert total <= BINARY_BUDGET_BYTES, (
        f"the tracked binaries are {total:,} bytes, past the budget of {BINARY_BUDGET_BYTES:,} (largest: {largest}): "
        "drop the carries of runs that are done or ended (`python studies/lab.py archive`) before raising it"
    )


def test_a_done_or_ended_run_carries_no_checkpoint_but_what_a_probe_reads(monkeypatch):
    monkeypatch.setattr(rundata, "READ_LIVE", False)  # the committed copies, as a clone has them
    probed = lab.read_by_probes()
    heavy, partial = {}, {}
    for name, run in plans.every_run().items():
        carry = run.archive / lab.CARRY
        held = sorted(p.parent for p in carry.rglob("meta.json"))
        if rundata.progress(name)[0] == "partial":
            partial[name] = [p.relative_to(carry) for p in held]
        elif unread := [str(p.relative_to(plans.ROOT)) for p in held if p not in probed]:
            heavy[name] = unread
    assert not heavy, f"done or ended runs still carry checkpoints nothing reads: {heavy}"
    for name, held in partial.items():  # one carry: the newest learner, and best/
        steps = [p for p in held if p.parent.name == "checkpoints"]
        assert len(steps) <= 1 and set(held) - set(steps) <= {Path(checkpoint.BEST)}, (name, held)


def test_every_checkpoint_a_probe_names_in_the_lab_is_there_at_the_probes_steps():
    """A probe names the checkpoint it evaluated; where that lies in a carry, `archive` keeps it, and the learner
    there is still the one probed (a carry's best/ replaced by a later best would no longer be)."""
    for path in sorted(plans.LAB.glob("*/probes/*.json")):
        probe = json.loads(path.read_text())
        named = plans.ROOT / probe.get("checkpoint", probe.get("source", ""))
        if named in lab.read_by_probes():
            assert checkpoint.read_meta(named)["env_steps"] == probe["env_steps"], path


def test_archive_drops_an_ended_runs_carry_but_for_a_probed_checkpoint(tmp_path, live_run):
    run = live_run("a-s0", ended="dropped at 1k")
    state = LearnerState(
        params={"w": np.ones(3)},
        target_params={"w": np.zeros(3)},
        opt_state=(),
        update_count=np.int32(1),
        rng=np.zeros(2, np.uint32),
    )
    carry = run.archive / lab.CARRY
    for where in (carry, run.live):  # the carry of an earlier archive, while the run was partial; the live run
        checkpoint.save(where, 1_000, state, {})
        checkpoint.save_best(where, 500, state, {})

    assert lab.archive(run).startswith("s/a-s0: stopped (1,000 agent steps)")
    assert not carry.exists() and (run.archive / "metrics.jsonl").is_file()

    probe = tmp_path / "studies/s/probes/p.json"
    probe.parent.mkdir(parents=True)
    probe.write_text(json.dumps({"checkpoint": "studies/s/runs/a-s0/carry/best", "env_steps": 500}))
    checkpoint.save(carry, 1_000, state, {})
    checkpoint.save_best(carry, 500, state, {})
    lab.archive(run)
    assert sorted(p.parent.relative_to(carry) for p in carry.rglob("meta.json")) == [Path(checkpoint.BEST)]

    # Ended where it ran, on a machine whose runs/ this one lacks: archive drops the committed carry all the same.
    shutil.rmtree(run.live)
    (run.archive / "config.json").write_text(json.dumps({"config": {"seed": 0}}))
    checkpoint.save(carry, 1_000, state, {})
    assert lab.archive(run).startswith("s/a-s0: stopped (1,000 agent steps), its carry dropped")
    assert sorted(p.parent.relative_to(carry) for p in carry.rglob("meta.json")) == [Path(checkpoint.BEST)]
    assert lab.archive(plans.RunPlan("s", "b-s0", ("--seed", "1"), 2_000, 500)) is None  # nothing to archive
