"""S seeds in one program (`--num-seeds S`) against S separate processes, side by side on this machine.

    python benchmarks/seeds.py [--seeds 1 2 4 8 --steps 1600 --rounds 1 --preset ddqn]
        [--out benchmarks/results/seeds.json --page docs/seeds.md] [--add | --from-json]

For each S, in turn (one program, then S processes started together, then the next S, and again per round, so
drift in machine speed hits both), train the preset from scratch for a short warm-up (`--warmup`, random actions,
no learning) and `--steps` learning agent steps per seed. The figure per leg is the aggregate agent steps/s over
all seeds. S processes: the agent steps they made within the window in which all of them were learning (from
each one's first learning train record, past its compilation, to the first of their last records; the records
time-stamped by polling), over that window. One program: its median over its learning log windows, the first
(compilation) dropped, times S. Per seed: that divided by S. (Run 1 summed each process's own median for S
processes too, which overstates them where their learning did not overlap; the page says so.) Learning at the
preset's replay ratio is what costs: an agent step of `ddqn` is one gradient update. The S = 1 pair is one run
twice: its gap is the noise floor. With `--add`, this run's rows join the runs already in `--out` (same preset and
machine only), each row labelled by its run, so S = 8 can be measured in a later session without redoing S = 1, 2, 4.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from record import record

from jax_ddqn.config import present_name, preset
from jax_ddqn.machine import describe
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]
LOG_EVERY = 200


def flags(args, seed: int, num_seeds: int, run_dir: Path) -> list[str]:
    return [
        sys.executable,
        "train.py",
        "--preset",
        args.preset,
        "--seed",
        str(seed),
        "--num-seeds",
        str(num_seeds),
        "--warmup-env-steps",
        str(args.warmup),
        "--total-steps",
        str(args.warmup + args.steps),
        "--log-every-env-steps",
        str(LOG_EVERY),
        "--eval-every",
        "0",
        "--checkpoint-every",
        "0",
        "--no-checkpoint-buffer",
        "--no-progress",
        "--run-dir",
        str(run_dir),
    ]


def learning_sps(run_dir: Path, warmup: int) -> float:
    sps = [r["steps_per_s"] for r in read_metrics(run_dir) if r["kind"] == "train" and r["env_step"] > warmup]
    return statistics.median(sps[1:])


def train_records_seen(procs: list[subprocess.Popen], run_dirs: list[Path]) -> list[list[tuple[int, float]]]:
    """Per run, (env_step, host time it was first seen) of each train record, polled while the processes run: the
    runs' own wall_s counts from each one's start, so only the host clock puts the processes on one time line."""
    seen: list[dict[int, float]] = [{} for _ in run_dirs]
    while True:
        running = any(p.poll() is None for p in procs)
        now = time.time()
        for d, rows in zip(run_dirs, seen):
            path = d / "metrics.jsonl"
            lines = path.read_text().split("\n")[:-1] if path.exists() else []  # the last may be half-written
            for r in map(json.loads, lines):
                if r["kind"] == "train":
                    rows.setdefault(r["env_step"], now)
        if not running:
            return [sorted(rows.items()) for rows in seen]
        time.sleep(0.5)


def run_together(commands: list[list[str]], run_dirs: list[Path], tmp: Path, what: str) -> list[list[tuple]]:
    """Start the commands at once (from the repository root, stderr to files in `tmp`), wait for all, and return
    `train_records_seen`'s records; a command that fails raises with the end of its stderr, named `what`."""
    logs = [open(tmp / f"stderr-{i}.log", "w+") for i in range(len(commands))]  # noqa: SIM115
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log) for cmd, log in zip(commands, logs)]
    seen = train_records_seen(procs, run_dirs)
    for proc, log in zip(procs, logs):
        log.seek(0)
        if proc.returncode:
            raise RuntimeError(f"{what} failed:\n{log.read()[-2000:]}")
        log.close()
    return seen


def overlap_sps(seen: list[list[tuple[int, float]]], warmup: int) -> tuple[float | None, float]:
    """Agent steps/s summed over the runs within the window in which all of them were learning (from each one's
    first learning record, past its compilation, to the first of their last records), and that window's length.
    Summing each run's own median instead overstates the total when the runs' learning does not overlap: one that
    finished compiling first has the cores to itself for a while."""
    kept = [[(step, t) for step, t in rows if step > warmup] for rows in seen]
    start, end = max(rows[0][1] for rows in kept), min(rows[-1][1] for rows in kept)
    if end <= start:
        return None, 0.0
    done = [np.interp([start, end], [t for _, t in rows], [step for step, _ in rows]) for rows in kept]
    return sum(b - a for a, b in done) / (end - start), end - start


def figure(leg: dict) -> float:
    """A leg's agent steps/s, all seeds. One program is one process: the median of its learning windows (x S) is
    the robust figure and has no overlap to get wrong. S processes: steps while all were learning (overlap_sps).
    (Run 2's one-program legs stored steps_per_s summed over the S seeds' directories and then multiplied by S once
    more, a bug of that commit; their sum_of_medians, which this reads, is right.)"""
    return leg["sum_of_medians"] if leg["mode"] == "one program" and "sum_of_medians" in leg else leg["steps_per_s"]


def leg(args, num_seeds: int, mode: str) -> dict:
    """One program of `num_seeds` seeds, or `num_seeds` single-seed processes at once."""
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        if mode == "one program":
            # A one-seed "program" is a plain run: it writes to its own directory, not to s0/.
            run_dirs = (
                [Path(tmp) / "multi" / f"s{s}" for s in range(num_seeds)] if num_seeds > 1 else [Path(tmp) / "multi"]
            )
            commands = [flags(args, 0, num_seeds, Path(tmp) / "multi")]
        else:
            run_dirs = [Path(tmp) / f"s{s}" for s in range(num_seeds)]
            commands = [flags(args, s, 1, d) for s, d in enumerate(run_dirs)]
        seen = run_together(commands, run_dirs, Path(tmp), f"{mode} S={num_seeds}")
        medians = (
            [learning_sps(run_dirs[0], args.warmup) * num_seeds]
            if mode == "one program"
            else [learning_sps(d, args.warmup) for d in run_dirs]
        )
    overlap, overlap_s = overlap_sps(seen, args.warmup)
    if overlap is None:
        raise RuntimeError(f"{mode} S={num_seeds}: the runs' learning windows did not overlap; raise --steps")
    measured = dict(
        num_seeds=num_seeds,
        mode=mode,
        overlap_s=overlap_s,
        overlap_steps_per_s=overlap,
        sum_of_medians=sum(medians),
        steps_per_s=overlap,
    )
    total = figure(measured)
    print(
        f"S={num_seeds:<2} {mode:<20} {total:7.1f} agent steps/s in all, {total / num_seeds:6.1f} per seed "
        f"({overlap_s:.0f} s of overlap; the sum of the runs' own medians: {measured['sum_of_medians']:.1f})",
        flush=True,
    )
    # The 1-minute load average before the leg: above about 0 it says other work shared the machine.
    return {**measured, "steps_per_s": total, "per_seed": total / num_seeds, "load_before": load_before}


PAGE = """# Many seeds in one program, against one process per seed

Preset `{preset}`, from scratch: random warm-up steps, then learning agent steps per seed ({updates}); the figure
is agent steps/s of all seeds together past their compilation: for one program its median over its learning log
windows (x S), for S processes the steps they made while all of them were learning over that time (run 1 summed
each one's own median instead: see its line); one program
and separate processes alternate per S, and per round. Median over rounds. Each run (its command below) measured
the S of its rows, on the machine named there; its S = 1 row is the same run twice, so how far that ratio is from 1
is the noise of that run's measurement.

{rows}

{verdict}

{runs}
"""

TABLE_HEAD = (
    "| seeds S | run | one program: agent steps/s, all seeds | per seed | S processes at once: all seeds "
    "| per seed | one program / processes |\n| --- | --- | --- | --- | --- | --- | --- |"
)


def runs_of(result: dict) -> list[dict]:
    """The runs a results file holds (an older file is one run)."""
    return result.get("runs", [result])


def table(result: dict) -> tuple[str, str]:
    """The markdown table (a row per run and S, median over rounds) and a sentence that reads it."""
    rows, ratios = [TABLE_HEAD], {}
    for i, run in enumerate(runs_of(result), 1):
        for s in run["seeds"]:
            one, many = (
                statistics.median(figure(leg) for leg in run["legs"] if leg["num_seeds"] == s and leg["mode"] == mode)
                for mode in ("one program", "processes")
            )
            ratios[(s, i)] = one / many
            rows.append(f"| {s} | {i} | {one:.1f} | {one / s:.1f} | {many:.1f} | {many / s:.1f} | {one / many:.2f} |")
    several = {k: r for k, r in ratios.items() if k[0] > 1}
    best, worst = max(several, key=several.get), min(several, key=several.get)
    verdict = (
        f"Of S > 1, one program did best against separate processes at S = {best[0]} ({several[best]:.2f}x "
        f"their aggregate) and worst at S = {worst[0]} ({several[worst]:.2f}x); a ratio below 1 means separate "
        "processes were faster."
    )
    if max(several.values()) < 1:
        verdict += (
            " So on this machine one program did not pay at any S measured: each agent step of the preset is a "
            "gradient update, the learner's arithmetic already fills the cores, and a vmapped program does S "
            "times that work on the same cores, while separate processes also overlap one's env stepping and "
            "Python with another's learning. What one program saves, one dispatch and one env call per step for "
            "all seeds, pays where per-call overhead dominates, an accelerator, which these runs did not have."
        )
    return "\n".join(rows), verdict


def run_line(i: int, run: dict) -> str:
    loads = ", ".join(f"S={leg['num_seeds']} {leg['mode']}: {leg['load_before']:.1f}" for leg in run["legs"])
    a = run["args"]
    return (
        f"Run {i}: `python benchmarks/seeds.py {a['argv']}` at commit `{(run['git_commit'] or '?')[:7]}`"
        f"{', ' + run['date'] if run.get('date') else ''}, on {describe(run['machine'])}: {a['warmup']:,} warm-up "
        f"and {a['steps']:,} learning agent steps per seed, {a['rounds']} round(s). The 1-minute load average "
        f"before each leg (0 on an idle machine; a leg's own processes add to it only once they run): {loads}. "
        + (
            (
                "For S processes, the seconds in which all were learning, and what summing each one's own median "
                "would have given instead: "
                + ", ".join(
                    f"S={leg['num_seeds']}: {leg['overlap_s']:.0f} s, {leg['sum_of_medians']:.1f}"
                    for leg in run["legs"]
                    if leg["mode"] == "processes"
                )
                + "."
            )
            if "overlap_s" in run["legs"][0]
            else "Its figures sum each run's own median over its learning windows (the method before run 2), which "
            "overstates a leg of several processes where their learning did not overlap."
        )
    )


def page(result: dict) -> str:
    rows, verdict = table(result)
    runs = runs_of(result)
    name = present_name(runs[0]["args"]["preset"])
    every = preset(name).env_steps_per_update
    updates = "one gradient update per agent step" if every == 1 else f"one gradient update per {every} agent steps"
    return PAGE.format(
        rows=rows,
        verdict=verdict,
        updates=updates,
        preset=name,
        runs="\n\n".join(run_line(i, r) for i, r in enumerate(runs, 1)),
    )


def added_to(path: Path, run: dict) -> dict:
    """The results at `path` with `run` added: S measured again replace nothing, they get rows of their own. Only
    runs of one preset on one kind of machine share a table (wall-clock compares on the same machine only)."""
    runs = runs_of(json.loads(path.read_text())) if path.exists() else []
    for old in runs:
        if (old["machine"], present_name(old["args"]["preset"])) != (
            run["machine"],
            present_name(run["args"]["preset"]),
        ):
            raise SystemExit(
                f"{path} holds a run on {describe(old['machine'])} with preset {old['args']['preset']}; "
                f"this one is on {describe(run['machine'])} with {run['args']['preset']}: write it to "
                "another --out (and --page), or without --add"
            )
    return {"runs": [*runs, run]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--steps", type=int, default=1_600)
    ap.add_argument("--warmup", type=int, default=1_600)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--preset", default="ddqn")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/seeds.json")
    ap.add_argument("--page", type=Path, default=ROOT / "docs/seeds.md")
    ap.add_argument("--add", action="store_true", help="add this run's rows to the runs already in --out")
    ap.add_argument("--from-json", action="store_true", help="measure nothing: rewrite --page from --out")
    args = ap.parse_args()
    if args.from_json:  # the same measurements, the text (and each leg's figure) from this commit's code
        args.page.write_text(page(json.loads(args.out.read_text())))
        print(f"wrote {args.page}")
        return
    legs = [leg(args, s, mode) for _ in range(args.rounds) for s in args.seeds for mode in ("one program", "processes")]
    run = record(args, seeds=args.seeds, legs=legs)
    result = added_to(args.out, run) if args.add else {"runs": [run]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    args.page.write_text(page(result))
    print(f"wrote {args.out} and {args.page}")


if __name__ == "__main__":
    main()
