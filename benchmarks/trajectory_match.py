"""Does the same seed give the same run? Compare runs' logged trajectories record by record.

    python benchmarks/trajectory_match.py REFERENCE RUN [RUN ...] [--also REFERENCE RUN ...]
        [--cores REFERENCE RUN ... [--cores REFERENCE RUN ...]] [--upto 20000]

Each argument is a run directory (or its committed copy) holding config.json and metrics.jsonl. Every run is
compared with the first: its episode records (agent step, score, length) and learner records (loss, Q of the
taken actions, |TD|) up to agent step `--upto`, exactly, since a replay of one program on one kind of float
arithmetic is bit for bit. Writes docs/reproducibility.md: which runs match, and where the first that does not
departs. `--also` compares a second group the same way, in a table of its own: runs of another ISA class, which
part from the first group's by design. Each `--cores` group is compared the same way too: runs of one ISA class
and commit on one core or two. The probes it was written for are the default preset's seed 0 on several commits
and machines, and `fast`'s seed 3 on one machine pinned to one core or not (the commands are on the page).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from jax_ddqn.machine import describe
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs/reproducibility.md"
COMPARED = {"episode": ("env_step", "score", "length"), "train": ("env_step", "loss", "q_taken", "td_abs")}


def trajectory(run: Path, upto: int) -> list[tuple]:
    """The run's compared records up to agent step `upto`, in log order, as (kind, values...)."""
    return [
        (r["kind"], *(r[k] for k in COMPARED[r["kind"]]))
        for r in read_metrics(run)
        if r["kind"] in COMPARED and r["env_step"] <= upto and (r["kind"] != "train" or "loss" in r)
    ]


def first_difference(reference: list[tuple], other: list[tuple]) -> tuple[int, tuple | None, tuple | None] | None:
    """(index, reference record, other record) of the first record that differs, or None if every record the
    shorter trajectory has equals the other's."""
    for i, (a, b) in enumerate(zip(reference, other)):
        if a != b:
            return i, a, b
    return None


def label(run: Path) -> str:
    """The run's path from the repo root where it is inside it."""
    run = run.resolve()
    return str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run)


def first_leg(run: Path) -> tuple[dict, str]:
    """The run_info of the leg that wrote the run's first records (config.json keeps a resumed run's earlier legs),
    and a note where that is not the config's own: a run resumed before config.json kept its legs says its commit
    and machine are its last leg's."""
    saved = json.loads((run / "config.json").read_text())
    if saved.get("earlier_legs"):
        return saved["earlier_legs"][0], f" (the first of its {len(saved['earlier_legs']) + 1} legs)"
    resumed = [r["env_step"] for r in read_metrics(run) if r["kind"] == "start" and r["env_step"] > 0]
    if resumed:
        return saved, f" (its last leg's, resumed at {resumed[-1] / 1000:g}k; config.json kept no earlier leg)"
    return saved, ""


def describe_run(run: Path) -> str:
    leg, note = first_leg(run)
    machine = describe(leg["machine"]) if leg.get("machine") else "machine not recorded (code before e5e1e3a)"
    usable = leg.get("machine", {}).get("usable_cores")
    return f"commit {(leg.get('git_commit') or '?')[:7]}, {machine}" + (f", {usable} usable" if usable else "") + note


def page(runs: list[Path], upto: int) -> str:
    reference = trajectory(runs[0], upto)
    lines = [
        f"| run | code, machine | records to {upto // 1000}k | same as {label(runs[0])} |",
        "| --- | --- | --- | --- |",
    ]
    for run in runs:
        own = trajectory(run, upto)
        diff = first_difference(reference, own)
        if run == runs[0]:
            verdict = "(the reference)"
        elif diff is None and len(own) == len(reference):
            verdict = "yes, every record"
        elif diff is None:
            verdict = f"yes, on the {min(len(own), len(reference))} records both have"
        else:
            i, a, b = diff
            if a[0] != b[0]:  # another kind of record: the two logs interleave otherwise from here
                verdict = (
                    f"no: record {i + 1} is the reference's {a[0]} at agent step {a[1]:,}, here a {b[0]} at {b[1]:,}"
                )
            else:
                verdict = (
                    f"no: record {i + 1} ({a[0]} at agent step {a[1]:,}) differs: "
                    f"{', '.join(f'{k} {x} vs {y}' for k, x, y in zip(COMPARED[a[0]], a[1:], b[1:]) if x != y)}"
                )
        lines.append(f"| {label(run)} | {describe_run(run)} | {len(own)} | {verdict} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--also", type=Path, nargs="+", default=[], help="a second group: its reference, then its runs")
    ap.add_argument(
        "--cores", type=Path, nargs="+", action="append", default=[], help="a group on one ISA class: reference, runs"
    )
    ap.add_argument("--upto", type=int, default=20_000)
    args = ap.parse_args()
    PAGE.write_text(full_page(args.runs, args.also, args.cores, args.upto))
    print(f"wrote {PAGE}")


def full_page(runs: list[Path], also: list[Path], cores: list[list[Path]], upto: int) -> str:
    """docs/reproducibility.md: the tables under the command that made them."""
    command = "python benchmarks/trajectory_match.py " + " ".join(label(r) for r in runs)
    if also:
        command += " --also " + " ".join(label(r) for r in also)
    for group in cores:
        command += " --cores " + " ".join(label(r) for r in group)
    return PAGE_TEXT.format(
        table=page(runs, upto),
        also=page(also, upto) if also else "(none)",
        cores="\n\n".join(page(group, upto) for group in cores) or "(none)",
        command=f"{command} --upto {upto}",
    )


PAGE_TEXT = """# Same seed, same run?

`{command}`: every run of the `default` preset, seed 0, compared record by record with the first, through its
episodes (agent step, score, length) and its learner logs (loss, Q of the taken actions, |TD|).

{table}

The probes (`probe-*`, 20k agent steps, committed under benchmarks/results/trajectory/) were made with

```bash
git worktree add /tmp/wt COMMIT && cd /tmp/wt && python train.py --seed 0 --total-steps 20000 --eval-every 25000 \\
    --no-progress --run-dir PROBE   # at 4a882a5 also --learning-rate 0.00025 (its default was 1e-4 then)
```

Both probes ran on one AMD EPYC 23/49 (Zen 2) on 2026-12-18 at 20:57-21:10 UTC; the 4a882a5 code predates the CPU fields
in config.json. What it shows: the learner and loop of 4a882a5, the commit of the `default` rows' tuning runs,
replay bit for bit on the later code (4b028e0, and 0286cf0, which ran the overestimation study's ddqn-s0), and on
two AMD EPYC generations (Zen 2 and Zen 3). So the changes in between (the extensions with every switch off, the
loop rewrite, the multi-seed and multi-device paths) left the default's trajectory untouched. The tuning run itself
(`pretrained/pong` is its seed 0, tuneJ-s0: the same commit, config and seed) departs 4.6k agent steps after
learning starts at 10k, while epsilon is still near 1. It ran on another machine, which its config.json records
only as x86_64 with 2 cores (a Sapphire Rapids, with AVX-512 and AMX, by the issue tracker): XLA compiles other
kernels there, whose float sums round differently, and from the first greedy action that flips, the two runs are
different samples of the same algorithm. A seed names a run only together with the kind of CPU it ran on, and the
`default` rows' seeds and the study's ddqn seeds are six such samples of one program.

The same comparison within the AVX-512 class (`--also`), against `pretrained/pong`, which ran on a Sapphire Rapids:

{also}

These two probes ran on one Intel Xeon (family/model 6/167, AVX-512 and AMX) on 2026-12-21, niced beside a
training run and test runs (which change no number here, only minutes), with the command above: `probe-75aa6a9`
at 75aa6a9, the last commit before the one-path stepper (issue #44: one chunk function, seeds as its vmap, devices
as its shard_map, the RL step written once), and `probe-after-44` at the commit that landed it. Where both replay
`pretrained/pong` through 20k, the rewrite left the default's trajectory untouched on that ISA class too.

## One ISA class, one core or two (`--cores`)

`fast`'s seed 3 on one AMD EPYC 26/2 (Zen 5, AVX-512), each table against its first row: `studies/extensions/runs/
fast-s3`, a lab run of an earlier commit on both cores, and then on one core (`taskset -c 0`, as `lab.py queue
--core N` pins every lab run), the lab run `stable/avg-s3`, pinned as the queue pins it:

{cores}

The probes ran on 2026-12-25 beside two pinned training runs, each to 20k agent steps with

```bash
python train.py --preset fast --seed 3 --total-steps 20000 --eval-every 0 --checkpoint-every 20000 \\
    --no-progress --run-dir PROBE   # probe-fast-s3-1core under taskset -c 0; probe-decay-s3-2cores with
    # --lr-decay-every-updates 150000 --lr-decay-factor 0.25; probe-avg-s3-2cores with
    # --policy-average-tau 0.0002 --eval-policy averaged
```

What it shows: XLA's CPU backend splits its work across the threads it has, so on one core its float sums
partition and round otherwise than on two, and the trajectory parts as it does between ISA classes. A seed names
a run together with its ISA class and its number of usable cores (config.json records both): a run pinned
replays a run pinned, and the `fast` seeds that ran on both cores are other samples of the same program.
Beside that, two recipes that change nothing before some update replay `fast` exactly: the learning-rate decay
before its first cut, and the Polyak average kept beside the online net (which only evaluations read).
"""


if __name__ == "__main__":
    main()
