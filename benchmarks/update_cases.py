"""The cases and command line that the per-update benchmarks share (extensions_cost.py).

Each case is the default preset's learner (8 envs, one update per agent step, K = 8 updates per `learn` call)
with a small replay, for the default preset's network and for the Nature CNN at 84x84.
"""

from __future__ import annotations

import argparse
import json
from datetime import UTC, datetime

from throughput import ROOT

from jax_ddqn.config import Config, preset
from jax_ddqn.loop import run_info

CASES = {  # name: preset overrides; K = 8 updates per call, the default preset's own (8 envs, 1 update per step)
    "a3c42 42x42 batch 32 (default preset)": dict(),
    "nature 84x84 batch 32": dict(architecture="nature", screen_size=84, crop_top=0, crop_bottom=0),
}


def case_config(overrides: dict) -> Config:
    """A case's config: the default preset's learner (8 envs, one update per agent step) with a small replay."""
    return preset(
        "default", num_envs=8, env_steps_per_update=1, replay_capacity=8_000, warmup_env_steps=1_000, **overrides
    )


def run_cases_and_write(doc: str, run_case, out_name: str) -> str:
    """The command line of an update benchmark: every case of CASES through `run_case`, rows to a results JSON
    (its path is returned, for the caller to write its page from; with `--from-json`, measured nothing)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=8, help="learn calls (K=8 updates each) per timed round")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / out_name))
    ap.add_argument("--from-json", action="store_true", help="measure nothing: rewrite the page from --out")
    args = ap.parse_args()
    if args.from_json:
        return args.out
    rows = [row for name, overrides in CASES.items() for row in run_case(name, overrides, args.rounds, args.calls)]
    result = dict(
        run_info(),
        date=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        rounds=args.rounds,
        calls=args.calls,
        rows=rows,
    )  # run_info() names the machine: CPU model, family/model, flags
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")
    return args.out
