"""Both training loops resumed side by side from one real run's checkpoint: late-training steps/s, same machine,
same moment.

    python benchmarks/loop_ab.py runs/default-s2 [--steps 20000 --rounds 2 --out benchmarks/results/loop-ab.json]

throughput.py times the loops over a few thousand steps from a fresh learner at high epsilon. This resumes a
real run (its own config: replay size, chunk length, logging) from its latest checkpoint, once per loop and
round, alternating host and compiled so drift in machine speed hits both; each leg refills the replay
(`warmup_env_steps`, no learning), then learns for `--steps` agent steps. The figure per leg is the median of
its learning train records' steps/s, the first (which holds the compilation) dropped.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from jax_ddqn import checkpoint
from jax_ddqn.run_dir import load_run_config, run_info
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]


def leg(run_dir: Path, loop: str, steps: int) -> dict:
    """Resume a copy of run_dir's latest checkpoint on `loop` for refill + `steps` agent steps."""
    c = load_run_config(run_dir)
    latest = checkpoint.resolve(run_dir)
    start = checkpoint.read_meta(latest)["env_steps"]
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / run_dir.name
        (copy / "checkpoints").mkdir(parents=True)
        for name in ("config.json", "metrics.jsonl"):
            shutil.copy2(run_dir / name, copy / name)
        shutil.copytree(latest, copy / "checkpoints" / latest.name)
        learn_from = start + c.warmup_env_steps
        subprocess.run(
            [
                sys.executable,
                "train.py",
                "--resume",
                str(copy),
                "--loop",
                loop,
                "--no-progress",
                "--total-steps",
                str(learn_from + steps),
            ],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        sps = [r["steps_per_s"] for r in read_metrics(copy) if r["kind"] == "train" and r["env_step"] > learn_from]
    return dict(loop=loop, resumed_at=start, learning_steps=steps, steps_per_s=statistics.median(sps[1:]), records=sps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/loop-ab.json")
    args = ap.parse_args()
    legs = [leg(args.run_dir, loop, args.steps) for _ in range(args.rounds) for loop in ("host", "compiled")]
    median = {
        loop: statistics.median(l["steps_per_s"] for l in legs if l["loop"] == loop) for loop in ("host", "compiled")
    }
    result = dict(
        run_dir=str(args.run_dir),
        legs=legs,
        median_steps_per_s=median,
        compiled_over_host=median["compiled"] / median["host"],
        **run_info(),
    )  # run_info names the machine
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print("| leg | loop | learning agent steps/s (median of records) |\n| --- | --- | --- |")
    for i, l in enumerate(legs):
        print(f"| {i + 1} | {l['loop']} | {l['steps_per_s']:.1f} |")
    print(
        f"\ncompiled / host: {result['compiled_over_host']:.2f}x "
        f"(medians {median['compiled']:.1f} vs {median['host']:.1f})"
    )


if __name__ == "__main__":
    main()
