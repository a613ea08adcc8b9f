"""The lab's runner: every study's planned runs (STUDY/plan.toml), their state, and their pages.

    python studies/lab.py status [STUDY]              # every planned run: state, agent steps, command to go on
    nohup nice python studies/lab.py run STUDY/RUN &  # start RUN, or resume it from its checkpoint or carry
    python studies/lab.py archive [STUDY]             # commit-sized copies of the runs into STUDY/runs/
    python studies/lab.py report [--committed]        # every STUDY/README.md, results.md/.json, README's table
    python studies/lab.py returns RUN --every 25000 --after 10000   # training returns and ms per agent step
    python studies/lab.py pair STUDY/RUN STUDY/RUN    # two runs side by side, each pinned to one core, niced
    nohup python studies/lab.py queue --core 0 STUDY/RUN ... &  # runs one after another on one core, pinned, niced
    nohup python studies/lab.py stop STUDY/RUN --after-eval 300k &  # SIGTERM it once that evaluation is logged
    python studies/lab.py compare STUDY/ARM STUDY/ARM [--metric M --budget 300k]  # paired seeds, interval, verdict

A run trains in runs/studies/STUDY/RUN, an ordinary run directory (config.json with commit and machine,
metrics.jsonl, checkpoints with the replay), by `python train.py` with the plan's flags. runs/ is not in git and
may not outlive a machine, so `archive` copies each run's config.json and metrics.jsonl to STUDY/runs/RUN/, which
is committed and which every page reads when the live directory is gone; a partial run (neither done nor ended)
also keeps one carry there, replaced at each archive (the newest checkpoint and best/ without the replay, a few
MB), from which `run` rebuilds the directory on another machine and resumes, its replay refilling from empty (say
so in the run's notes). A done or ended run's carry goes, but for a checkpoint a committed probe names.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

if __package__ in (None, ""):  # run as a script: `python studies/lab.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jax_ddqn import checkpoint, run_lock
from jax_ddqn.machine import describe, machine_info
from jax_ddqn.run_log import read_metrics
from studies import compare, figures, pages, rundata
from studies.metrics import METRICS, MetricError
from studies.plans import ROOT, PlanError, RunPlan, every_run, find, runs, settings, studies

CARRY = "carry"  # STUDY/runs/RUN/carry/{checkpoints/step_N, best}: a partial run's learner, no replay


def command(run: RunPlan) -> list[str]:
    """The train.py command that starts the run, or resumes it (to its total steps) from its checkpoint."""
    live = run.live.relative_to(ROOT)
    if checkpoint.list_checkpoints(run.live):
        resume = ["--resume", str(live), "--total-steps", str(run.total_steps), "--no-progress"]
        return [sys.executable, "train.py", *resume]
    return [sys.executable, "train.py", *run.train_flags(), "--run-dir", str(live)]


def archive(run: RunPlan) -> str | None:
    """Copy a started run's small files into the repo and, while it is not done, its carry; what it did. A run with
    no live directory here that its plan has ended (on another machine's runs/) drops its committed carry."""
    if not (run.live / "metrics.jsonl").exists():
        if not run.ended or not (run.archive / CARRY).is_dir():
            return None
        drop_carry(run)
        state, reached = rundata.progress(run.name)
        return f"{run.study}/{run.name}: {state} ({reached:,} agent steps), its carry dropped but for what probes read"
    run.archive.mkdir(parents=True, exist_ok=True)
    for file in rundata.KEPT_FILES:
        shutil.copyfile(run.live / file, run.archive / file)
    state, reached = rundata.progress(run.name)
    carry = run.archive / CARRY
    newest = checkpoint.list_checkpoints(run.live)[-1:]
    kept = ""
    if state != "partial" or run.no_carry:  # done, ended, or too big to carry: none but what a probe reads
        drop_carry(run)
        if state == "partial":
            kept = f", no carry: its checkpoints stay in {run.live.relative_to(ROOT)} ({run.no_carry})"
    else:  # one carry, replaced rather than added to, so the clone does not grow with every leg
        shutil.rmtree(carry, ignore_errors=True)
        if newest:
            checkpoint.save_learner_copy(newest[0], carry / "checkpoints")
            if (run.live / checkpoint.BEST / "meta.json").is_file():
                shutil.copytree(run.live / checkpoint.BEST, carry / checkpoint.BEST)
            kept = f", carry {newest[0].name}"
    return f"{run.study}/{run.name}: {state} ({reached:,} agent steps) -> {run.archive.relative_to(ROOT)}{kept}"


def read_by_probes() -> set[Path]:
    """The checkpoints a committed probe (STUDY/probes/*.json: its `checkpoint`, or a snapshot probe's `source`)
    names inside the lab: what a done or ended run keeps of its carry, so the probe can be checked or rerun."""
    named = set()
    for probe in sorted((ROOT / "studies").glob("*/probes/*.json")):
        held = json.loads(probe.read_text())
        named |= {ROOT / held[key] for key in ("checkpoint", "source") if key in held}
    return {path for path in named if path.is_relative_to(ROOT / "studies")}


def drop_carry(run: RunPlan) -> None:
    """Remove a run's carry but for the checkpoints `read_by_probes` names (a done run's full checkpoints stay in
    its live directory, runs/studies/STUDY/RUN, on the machine that trained it, and in the history)."""
    carry, kept = run.archive / CARRY, read_by_probes()
    for ckpt in [carry / checkpoint.BEST, *sorted((carry / "checkpoints").glob("step_*"))]:
        if ckpt.is_dir() and ckpt not in kept:
            shutil.rmtree(ckpt)
    for folder in (carry / "checkpoints", carry):
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def restore_from_carry(run: RunPlan) -> bool:
    """Rebuild the live directory from the committed files and carry when the machine lacks it; True if it did."""
    carry = run.archive / CARRY
    if run.live.exists() or not (carry / "checkpoints").is_dir():
        return False
    run.live.mkdir(parents=True)
    for file in rundata.KEPT_FILES:
        shutil.copyfile(run.archive / file, run.live / file)
    shutil.copytree(carry / "checkpoints", run.live / "checkpoints")
    if (carry / checkpoint.BEST).is_dir():
        shutil.copytree(carry / checkpoint.BEST, run.live / checkpoint.BEST)
    return True


def start(run: RunPlan) -> None:
    """Become the run's train.py process (so the PID `nohup ... &` prints takes SIGTERM and checkpoints)."""
    here = machine_info()
    if run.cpu and here["cpu_family_model"] != run.cpu:
        sys.exit(f"{run.name} is planned on a CPU of family/model {run.cpu}; this machine is {describe(here)}.")
    state, reached = rundata.progress(run.name)
    if state in ("done", "stopped"):
        sys.exit(f"{run.name} is {state} at {reached:,} agent steps{': ' + run.ended if run.ended else ''}.")
    if restore_from_carry(run):
        print(f"{run.name}: {run.live.relative_to(ROOT)} rebuilt from {run.archive / CARRY} (no replay)")
    elif state == "partial" and not run.live.exists():
        sys.exit(
            f"{run.name} is partial at {reached:,} agent steps, but this machine has no {run.live.relative_to(ROOT)} "
            f"and the lab no carry of it ({run.no_carry or 'none was archived'}); it resumes only on the machine "
            f"whose runs/ holds its checkpoints, or starts over once {run.archive.relative_to(ROOT)} is removed"
        )
    run.live.parent.mkdir(parents=True, exist_ok=True)
    os.chdir(ROOT)
    cmd = command(run)
    os.execv(cmd[0], cmd)


def pinned(run: RunPlan, core: int) -> list[str]:
    """The command that trains `run` as `run` does, niced and pinned to one core."""
    return ["nice", "-n", "10", "taskset", "-c", str(core), sys.executable, __file__, "run", f"{run.study}/{run.name}"]


def run_log(run: RunPlan) -> Path:
    """runs/RUN.log, where a run started in the background appends its output."""
    log = ROOT / "runs" / f"{run.name}.log"
    log.parent.mkdir(exist_ok=True)
    return log


def check_pinning(core: int) -> None:
    if core not in os.sched_getaffinity(0):
        raise PlanError(f"core {core} is not one this process may use: {sorted(os.sched_getaffinity(0))}")
    if shutil.which("taskset") is None:
        raise PlanError("the lab pins each run with taskset (util-linux), which this machine lacks")


def settling_eval(evals: list[dict], rule: dict, budget: int) -> dict | None:
    """The evaluation at which a run has missed its study's stability rule (`stability = { reached, floor }` in
    plan.toml: after the first evaluation >= reached, none below floor) and has run to `budget`, its plan's largest
    comparison budget, so the paired comparisons still have it: the fall, or the first evaluation at or past the
    budget after one. None while the run holds, or has fallen short of the budget."""
    first = rundata.first_at(evals, rule["reached"])
    fall = next((e for e in evals if first and e["env_step"] > first["env_step"] and e["mean"] < rule["floor"]), None)
    if fall is None:
        return None
    return next((e for e in evals if e["env_step"] >= max(fall["env_step"], budget)), None)


def fall_rule(study: str) -> tuple[dict, int] | None:
    """The study's stability rule and its comparisons' largest budget, or None where its plan has no rule."""
    plan = settings(study) if study in studies() else {}
    if "stability" not in plan:
        return None
    return plan["stability"], max((c["budget"] for c in plan.get("comparisons", [])), default=0)


def settled_at(run: RunPlan, rule: tuple[dict, int] | None) -> dict | None:
    """`settling_eval` of the run's evaluations so far under `rule` (`fall_rule`'s; None: never settled)."""
    if rule is None or not run.live.is_dir():
        return None
    return settling_eval([r for r in read_metrics(run.live) if r["kind"] == "eval"], *rule)


@contextmanager
def stopped_at_fall(run: RunPlan, rule: tuple[dict, int] | None, poll_s: float):
    """While the block trains `run`, a watcher SIGTERMs its trainer at the evaluation `settling_eval` names under
    `rule` (no watcher without one). -> a list that then holds that evaluation, or is empty."""
    settled = []
    if rule is None:
        yield settled
        return
    done = threading.Event()

    def watch() -> None:
        while not done.wait(poll_s):
            at = settled_at(run, rule)
            pid = run_lock.holder_pid(run.live) if at else None
            if pid is not None:
                settled.append(at)
                os.kill(pid, signal.SIGTERM)
                return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        yield settled
    finally:
        done.set()
        watcher.join()


def arm(run: RunPlan) -> str:
    """STUDY/ARM of a run named ARM-s<seed> (the run's own name where it is not)."""
    return f"{run.study}/{run.name.rpartition('-s')[0] or run.name}"


def run_queue(queue: list[RunPlan], core: int, poll_s: float = 30.0) -> str:
    """Train `queue`'s runs one after another on one core, each pinned and niced as `pair` runs it, its output
    appended to runs/RUN.log: a core's plan for a session, so it is not idle between two runs while nobody watches.
    A run another process is training (a `pair` started it) is waited for; one done or ended is passed over. A run
    that stops short of its total (`stop`, SIGTERM, a NaN) ends the queue there, so the next run does not take the
    core of one that was meant to stop; a SIGTERM to the queue itself lets its current run go on and starts no other.
    In a study with a stability rule (the stable study's), a run that falls is stopped once it has also reached its
    plan's comparison budget (`settling_eval`), and the queue goes on past its arm's other runs, as the plan's rule
    ends a candidate at its first fall. -> what the queue did, a line."""
    check_pinning(core)
    fallen: dict[str, str] = {}  # STUDY/ARM -> the run of it that fell
    for run in queue:
        if arm(run) in fallen:
            print(f"{run.study}/{run.name} passed over: {fallen[arm(run)]} of its arm fell", flush=True)
            continue
        waited = False
        while run_lock.holder_pid(run.live) is not None:
            waited = True
            time.sleep(poll_s)
        state, reached = rundata.progress(run.name)
        if state in ("done", "stopped"):
            continue
        rule = fall_rule(run.study)
        at = settled_at(run, rule)  # it fell already, trained by another process or an earlier queue
        if at is None and waited:
            return f"{run.study}/{run.name} stopped {state} at {reached:,} agent steps while queued: the queue ends"
        if at is None:
            with open(run_log(run), "a") as out, stopped_at_fall(run, rule, poll_s) as settled:
                code = subprocess.run(pinned(run, core), cwd=ROOT, stdout=out, stderr=subprocess.STDOUT).returncode
            at = settled[0] if settled else None
            state, reached = rundata.progress(run.name)
        if at is not None:
            fallen[arm(run)] = f"{run.study}/{run.name}"
            stability, _ = rule
            print(
                f"{run.study}/{run.name} settled at its {at['env_step']:,} evaluation: it fell below "
                f"{stability['floor']} after its first >= {stability['reached']} ({state} at {reached:,} agent "
                f"steps; give it an `ended` reason in the plan); its arm's later runs in the queue are passed over",
                flush=True,
            )
        elif state != "done":
            return f"{run.study}/{run.name} exited {code}, {state} at {reached:,} agent steps: the queue ends"
    return f"the queue's {len(queue)} run(s) are done, ended, fallen or passed over"


def start_pair(a: RunPlan, b: RunPlan) -> list[int]:
    """Start two runs, the arms of a pair, side by side in the background, each `run` pinned to one core (`taskset
    -c 0` and `-c 1`) and niced, its output appended to runs/RUN.log: a pinned pair did more agent steps per second
    than one run at a time on both cores (docs/pinned-pairs.md), and a pair so run shares its machine's ISA class
    and speed (pinned, a run replays only runs pinned too: docs/reproducibility.md). -> their PIDs, each of which
    takes SIGTERM as `run`'s does (nice, taskset and `run` exec into train.py)."""
    if a.name == b.name:
        raise PlanError(f"pair needs two runs; {a.name} was named twice")
    for core in (0, 1):
        check_pinning(core)
    for run in (a, b):
        state, reached = rundata.progress(run.name)
        if state in ("done", "stopped"):
            raise PlanError(f"{run.name} is {state} at {reached:,} agent steps; pair starts runs that can go on")
    pids = []
    for core, run in enumerate((a, b)):
        with open(run_log(run), "a") as out:
            pids.append(
                subprocess.Popen(
                    pinned(run, core), cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
                ).pid
            )
    return pids


def stop(run: RunPlan, after_eval: int | None, poll_s: float = 10.0) -> str:
    """SIGTERM the run's training process (the holder of its run lock; it checkpoints, then exits) now, or once its
    evaluation at agent step `after_eval` is in metrics.jsonl: a candidate that has missed its study's target can
    end on the step its pages compare at, its core given to the next, without anyone watching for that evaluation."""
    pid = run_lock.holder_pid(run.live)
    if pid is None:
        raise PlanError(
            f"{run.name} is not training on this machine (no process holds {run.live / run_lock.LOCK_FILE})"
        )
    if after_eval is not None and after_eval % run.eval_every:
        raise PlanError(
            f"{run.name} evaluates every {run.eval_every:,} agent steps; --after-eval {after_eval:,} is none"
        )
    while after_eval is not None and not any(
        r["kind"] == "eval" and r["env_step"] == after_eval for r in read_metrics(run.live)
    ):
        if run_lock.holder_pid(run.live) != pid:
            raise PlanError(f"{run.name}'s process {pid} ended before its {after_eval:,} evaluation")
        time.sleep(poll_s)
    os.kill(pid, signal.SIGTERM)
    when = f"after its {after_eval:,} evaluation" if after_eval is not None else "now"
    return f"{run.study}/{run.name}: SIGTERM to PID {pid} {when}; it checkpoints and exits"


def report() -> list[Path]:
    """Every study's page (STUDY/report.py), the shipped agents' pages (studies/agents.py), then the results
    index and the README's table built from them, and the lab page's noise and comparisons (studies/noise.py)."""
    written = []
    for study in studies():
        written += importlib.import_module(f"studies.{study}.report").build()
    written += importlib.import_module("studies.agents").build() + importlib.import_module("studies.index").build()
    return written + importlib.import_module("studies.noise").build()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    sub.add_parser("status").add_argument("study", nargs="?", choices=studies())
    sub.add_parser("run").add_argument("run", help="STUDY/RUN or RUN, as `status` lists them")
    sub.add_parser("archive").add_argument("study", nargs="?", choices=studies())
    sub.add_parser("report").add_argument(
        "--committed", action="store_true", help="read every run from its committed copy, not a live directory"
    )
    returns = sub.add_parser("returns", help="a run's training-return averages and speed, as its notes quote them")
    returns.add_argument("run")
    returns.add_argument("--every", type=int, default=25_000, help="agent steps per average")
    returns.add_argument("--after", type=int, default=0, help="speed from windows after this agent step only")
    pair = sub.add_parser("pair", help="start two runs side by side, each pinned to one core")
    pair.add_argument("a", help="STUDY/RUN")
    pair.add_argument("b", help="STUDY/RUN")
    queue_cmd = sub.add_parser("queue", help="train runs one after another on one core, pinned and niced")
    queue_cmd.add_argument("runs", nargs="+", help="STUDY/RUN ..., in the order to train them")
    queue_cmd.add_argument("--core", type=int, required=True, help="the core to pin them to: 0 or 1")
    stop_cmd = sub.add_parser("stop", help="SIGTERM a run's training process, now or after one evaluation")
    stop_cmd.add_argument("run", help="STUDY/RUN")
    stop_cmd.add_argument("--after-eval", type=figures.steps, help="agent steps: 300k (default: now)")
    compare_cmd = sub.add_parser("compare", help="two arms (STUDY/ARM: its runs ARM-s<seed>) on paired seeds")
    compare_cmd.add_argument("a", help="STUDY/ARM, e.g. extensions/fast")
    compare_cmd.add_argument("b", help="STUDY/ARM, e.g. data_efficient/warm2k-rr2")
    compare_cmd.add_argument("--metric", default=compare.PRIMARY_METRIC, help=f"one of {', '.join(METRICS)}")
    compare_cmd.add_argument("--budget", type=figures.steps, default=compare.BUDGET, help="agent steps: 150k, 300000")
    compare_cmd.add_argument("--seeds", type=int, nargs="+", help="the pairs' seeds (default: both arms' list)")
    args = parser.parse_args(argv)
    chosen = [args.study] if getattr(args, "study", None) else studies()
    if args.what == "status":
        print("\n\n".join(f"{study}:\n{pages.status_table(runs(study))}" for study in chosen))
    elif args.what == "run":
        start(find(args.run))
    elif args.what == "archive":
        done = [archive(run) for run in every_run().values() if run.study in chosen]
        print("\n".join(d for d in done if d) or "no run has a live directory here (runs/studies/)")
    elif args.what == "report":
        rundata.READ_LIVE = not args.committed
        print("\n".join(f"wrote {p.relative_to(ROOT)}" for p in report()))
    elif args.what == "pair":
        a, b = find(args.a), find(args.b)
        for run, pid in zip((a, b), start_pair(a, b)):
            print(f"{run.study}/{run.name}: PID {pid} on core {(a, b).index(run)}, log runs/{run.name}.log")
    elif args.what == "queue":
        print(run_queue([find(r) for r in args.runs], args.core), flush=True)
    elif args.what == "stop":
        print(stop(find(args.run), args.after_eval))
    elif args.what == "compare":
        print(compare.report(compare.paired(args.a, args.b, args.metric, args.budget, args.seeds)))
    else:
        print(rundata.returns_text(find(args.run).name, args.every, args.after))


def cli(argv: list[str] | None = None) -> int:
    """main(), a name the plans lack answered in one line, as train.py answers a bad flag."""
    try:
        main(argv)
    except (PlanError, MetricError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(cli())
