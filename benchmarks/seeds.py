"""S seeds in one program (`--num-seeds S`) against S separate processes, side by side on this machine.

    python benchmarks/seeds.py [--seeds 1 2 4 8 --steps 1600 --rounds 1 --preset default]
        [--out benchmarks/results/seeds.json --page docs/seeds.md]

For each S, in turn (one program, then S processes started together, then the next S, and again per round, so
drift in machine speed hits both), train the preset from scratch for a short warm-up (`--warmup`, random actions,
no learning) and `--steps` learning agent steps per seed. The figure per leg is the aggregate agent steps/s over
all seeds: per process, the median of its learning train records' steps/s with the first dropped (it holds the
compilation), summed over the processes; per seed, that divided by S. Learning at the preset's replay ratio is
what costs: an agent step of `default` is one gradient update. The S = 1 pair is one run twice: its gap is the
noise floor.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from jax_ddqn.config import preset
from jax_ddqn.loop import run_info
from jax_ddqn.machine import describe
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]
LOG_EVERY = 200


def flags(args, seed: int, num_seeds: int, run_dir: Path) -> list[str]:
    return [sys.executable, "train.py", "--preset", args.preset, "--seed", str(seed), "--num-seeds", str(num_seeds),
            "--warmup-env-steps", str(args.warmup), "--total-steps", str(args.warmup + args.steps),
            "--log-every-env-steps", str(LOG_EVERY), "--eval-every", "0", "--checkpoint-every", "0",
            "--no-checkpoint-buffer", "--no-progress", "--run-dir", str(run_dir)]


def learning_sps(run_dir: Path, warmup: int) -> float:
    sps = [r["steps_per_s"] for r in read_metrics(run_dir) if r["kind"] == "train" and r["env_step"] > warmup]
    return statistics.median(sps[1:])


def leg(args, num_seeds: int, mode: str) -> dict:
    """One program of `num_seeds` seeds, or `num_seeds` single-seed processes at once."""
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        if mode == "one program":
            # A one-seed "program" is a plain run: it writes to its own directory, not to s0/.
            run_dirs = [Path(tmp) / "multi" / f"s{s}" for s in range(num_seeds)] if num_seeds > 1 else [Path(tmp) / "multi"]
            procs = [subprocess.Popen(flags(args, 0, num_seeds, Path(tmp) / "multi"), cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)]
        else:
            run_dirs = [Path(tmp) / f"s{s}" for s in range(num_seeds)]
            procs = [subprocess.Popen(flags(args, s, 1, d), cwd=ROOT, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE) for s, d in enumerate(run_dirs)]
        for proc in procs:
            _, err = proc.communicate()
            if proc.returncode:
                raise RuntimeError(f"{mode} S={num_seeds} failed:\n{err.decode()[-2000:]}")
        per_process = ([learning_sps(run_dirs[0], args.warmup) * num_seeds] if mode == "one program"
                       else [learning_sps(d, args.warmup) for d in run_dirs])
    total = sum(per_process)
    print(f"S={num_seeds:<2} {mode:<20} {total:7.1f} agent steps/s in all, {total / num_seeds:6.1f} per seed", flush=True)
    # The 1-minute load average before the leg: above about 0 it says other work shared the machine.
    return dict(num_seeds=num_seeds, mode=mode, steps_per_s=total, per_seed=total / num_seeds, load_before=load_before)


PAGE = """# Many seeds in one program, against one process per seed

`python benchmarks/seeds.py {argv}` at commit `{commit}`, on {machine}. Preset `{preset}`, from scratch: {warmup}
random warm-up steps, then {steps:,} learning agent steps per seed ({updates}); the figure is the median over the learning log windows after the first (the compilation), summed over the seeds;
{rounds} round(s), one program and separate processes alternating per S. Median over rounds:

{rows}

{verdict}

The 1-minute load average before each leg (0 on an idle machine; each leg's own processes add to it only once
they run): {loads}.
"""


TABLE_HEAD = ("| seeds S | one program: agent steps/s, all seeds | per seed | S processes at once: all seeds | per seed "
              "| one program / processes |\n| --- | --- | --- | --- | --- | --- |")


def table(result: dict) -> tuple[str, str]:
    """The markdown table (median over rounds per S and mode) and a sentence that reads it."""
    rows, ratios = [TABLE_HEAD], {}
    for s in result["seeds"]:
        one, many = (statistics.median(leg["steps_per_s"] for leg in result["legs"]
                                       if leg["num_seeds"] == s and leg["mode"] == mode)
                     for mode in ("one program", "processes"))
        ratios[s] = one / many
        rows.append(f"| {s} | {one:.1f} | {one / s:.1f} | {many:.1f} | {many / s:.1f} | {one / many:.2f} |")
    several = {s: r for s, r in ratios.items() if s > 1}
    best = max(several, key=several.get)
    verdict = (f"Of S > 1, one program did best against separate processes at S = {best} ({several[best]:.2f}x their "
               f"aggregate); a ratio below 1 means separate processes were faster. The S = 1 row is the same run "
               f"twice, so how far its ratio is from 1 is the noise of this measurement.")
    return "\n".join(rows), verdict


def page(result: dict) -> str:
    rows, verdict = table(result)
    every = preset(result["args"]["preset"]).env_steps_per_update
    updates = "one gradient update per agent step" if every == 1 else f"one gradient update per {every} agent steps"
    loads = ", ".join(f"S={leg['num_seeds']} {leg['mode']}: {leg['load_before']:.1f}" for leg in result["legs"])
    return PAGE.format(rows=rows, verdict=verdict, loads=loads, machine=describe(result["machine"]), updates=updates,
                       commit=(result["git_commit"] or "?")[:7], **result["args"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--steps", type=int, default=1_600)
    ap.add_argument("--warmup", type=int, default=1_600)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/seeds.json")
    ap.add_argument("--page", type=Path, default=ROOT / "docs/seeds.md")
    args = ap.parse_args()
    legs = [leg(args, s, mode) for _ in range(args.rounds) for s in args.seeds for mode in ("one program", "processes")]
    result = dict(seeds=args.seeds, legs=legs, args=dict(vars(args), out=str(args.out), page=str(args.page),
                                                         argv=" ".join(sys.argv[1:])), **run_info())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    args.page.write_text(page(result))
    print(f"wrote {args.out} and {args.page}")


if __name__ == "__main__":
    main()
