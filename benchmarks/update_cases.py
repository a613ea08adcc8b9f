"""The cases and command line that the per-update benchmarks share (extensions_cost.py).

Each case is the default preset's learner (8 envs, one update per agent step, K = 8 updates per `learn` call)
with a small replay, for the default preset's network and for the Nature CNN at 84x84.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

from throughput import ROOT

from jax_ddqn.config import Config, preset
from jax_ddqn.run_dir import run_info

CASES = {  # name: preset overrides; K = 8 updates per call, the default preset's own (8 envs, 1 update per step)
    "a3c42 42x42 batch 32 (default preset)": dict(),
    "nature 84x84 batch 32": dict(architecture="nature", screen_size=84, crop_top=0, crop_bottom=0),
}


def case_config(overrides: dict) -> Config:
    """A case's config: the default preset's learner (8 envs, one update per agent step) with a small replay."""
    return preset(
        "ddqn", num_envs=8, env_steps_per_update=1, replay_capacity=8_000, warmup_env_steps=1_000, **overrides
    )


def runs_of(result: dict) -> list[dict]:
    """The runs a results file holds (an older file is one run)."""
    return result.get("runs", [result])


def run_cases_and_write(doc: str, run_case, out_name: str, variants: Sequence[str]) -> str:
    """The command line of an update benchmark: every case of CASES through `run_case(name, overrides, variants,
    rounds, calls)`, rows to a results JSON (its path is returned, for the caller to write its page from; with
    `--from-json`, measured nothing). `variants[0]` is the baseline, measured in every run: a ratio to it compares
    across runs, a time does not. With `--add`, this run joins the runs already in `--out`, which keep their own
    machine and commit."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=8, help="learn calls (K=8 updates each) per timed round")
    ap.add_argument(
        "--only", nargs="+", choices=variants[1:], metavar="VARIANT", help=f"measure these and {variants[0]!r} only"
    )
    ap.add_argument("--add", action="store_true", help="add this run to the runs already in --out")
    ap.add_argument("--note", default="", help="how this run was measured, for its line on the page")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / out_name))
    ap.add_argument("--from-json", action="store_true", help="measure nothing: rewrite the page from --out")
    args = ap.parse_args()
    if args.from_json:
        return args.out
    chosen = [variants[0], *args.only] if args.only else list(variants)
    # The 1-minute load average before measuring: above about 0, other work shared the machine.
    load_before = os.getloadavg()[0]
    rows = [
        row for name, overrides in CASES.items() for row in run_case(name, overrides, chosen, args.rounds, args.calls)
    ]
    run = dict(
        run_info(),
        date=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        rounds=args.rounds,
        calls=args.calls,
        only=args.only,
        added=args.add,
        note=args.note,
        load_before=load_before,
        rows=rows,
    )  # run_info() names the machine: CPU model, family/model, flags
    earlier = runs_of(json.loads(Path(args.out).read_text())) if args.add else []
    with open(args.out, "w") as f:
        json.dump({"runs": [*earlier, run]}, f, indent=1)
    print(f"wrote {args.out}")
    return args.out
