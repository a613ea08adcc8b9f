"""Two presets' cost per agent step, side by side on one machine: the `fast` preset against `ddqn`.

    python benchmarks/preset_ab.py [--presets ddqn fast --steps 10000 --rounds 2]
        [--out benchmarks/results/preset-ab.json]

The wall-clock target of #20 (half of `ddqn`'s minutes, then named `default`, to a first evaluation >= 18, on the
same machine) is agent steps times the cost of each. The study's runs give the agent steps (a seed replays bit for
bit on the AMD EPYCs compared, docs/reproducibility.md) but ran on different CPUs; this gives the cost of each,
measured in one run. Each leg is a fresh `train.py --preset P` run: its warm-up (`warmup_env_steps`, no learning),
then `--steps` agent steps of learning, no evaluation; the figure per leg is the median of its learning train
records' steps/s, the first (which holds the compilation) dropped. Presets alternate leg by leg, so drift in the
machine's speed hits both.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

from jax_ddqn.config import preset
from jax_ddqn.run_dir import run_info
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]
LOG_EVERY = 1_000  # agent steps per timed window: a 10k-step leg gives 9 windows past the compiling one


def leg(name: str, steps: int, flags: tuple[str, ...] = (), tree: Path = ROOT) -> dict:
    """A fresh run of preset `name` (with train.py `flags`, from the checkout `tree`): its warm-up, then `steps`
    agent steps of learning."""
    learn_from = preset(name).warmup_env_steps
    total = learn_from + steps
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / name
        subprocess.run(
            [
                sys.executable,
                "train.py",
                "--preset",
                name,
                "--total-steps",
                str(total),
                "--eval-every",
                "0",
                "--checkpoint-every",
                "0",
                "--log-every-env-steps",
                str(LOG_EVERY),
                "--no-progress",
                "--run-dir",
                str(run),
                *flags,
            ],
            cwd=tree,
            check=True,
            capture_output=True,
        )
        sps = [r["steps_per_s"] for r in read_metrics(run) if r["kind"] == "train" and r["env_step"] > learn_from]
    return dict(preset=name, learning_steps=steps, steps_per_s=statistics.median(sps[1:]), records=sps)


def alternating(arms: dict[str, Callable[[], dict]], rounds: int) -> tuple[list[dict], dict[str, float]]:
    """Each arm's leg once per round, the order flipped every round so drift in the machine's speed hits both. ->
    the legs (each with its "arm" and "round") and each arm's median ms per agent step."""
    names, legs = list(arms), []
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            legs.append(arms[name]() | {"arm": name, "round": r})
            print(f"round {r} {name}: {1000 / legs[-1]['steps_per_s']:.2f} ms per agent step", flush=True)
    return legs, {name: statistics.median(1000 / g["steps_per_s"] for g in legs if g["arm"] == name) for name in names}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs=2, default=["ddqn", "fast"])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/preset-ab.json")
    args = ap.parse_args()
    base, other = args.presets
    legs, ms = alternating({name: partial(leg, name, args.steps) for name in (base, other)}, args.rounds)
    result = dict(
        command=" ".join(["python", "benchmarks/preset_ab.py", *sys.argv[1:]]),
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        ms_per_agent_step=ms,
        ratio=ms[other] / ms[base],
        legs=legs,
        **run_info(),
    )  # run_info names the commit and machine
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"{other} / {base} per agent step: {result['ratio']:.3f}  (wrote {args.out})")


if __name__ == "__main__":
    main()
