"""Whole-buffer copies in the compiled loop's chunk: how many `copy` instructions XLA's optimized program for one
chunk makes of the replay's frames array, [capacity / num_envs, num_envs, H, W] uint8, each inside the scan over
env steps. The `lax.cond` around `replay.add` in `stepping.chunk_step` makes two (one per branch); it prints their
size.

    python benchmarks/buffer_copies.py                          # fast, 10k transitions
    python benchmarks/buffer_copies.py --replay-capacity 100000
    python benchmarks/buffer_copies.py --against ../other-checkout --rounds 2   # and ms per agent step, both trees

With --against, it also times `fast` training from this checkout and another one, leg by leg alternately as
benchmarks/preset_ab.py does, and writes benchmarks/results/buffer-copies-<capacity>.json. Whether the copies
cost time was measured so (that JSON): commit a45b679, whose chunk had none (a masked add, `replay.add(...,
where=)`, and a `fori_loop` over the active steps instead of `lax.cond(active)`), against a4b68d4, whose chunk
had two, at 100k transitions on a Zen 5 (its ms_per_agent_step and legs). Without the copies training was not
faster there, so that change was taken back and the chunk keeps its conds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.preset_ab import alternating, leg  # noqa: E402
from jax_ddqn.config import Config, preset  # noqa: E402
from jax_ddqn.loop import set_up  # noqa: E402
from jax_ddqn.run_dir import run_info  # noqa: E402
from jax_ddqn.run_lock import holding_run_dirs  # noqa: E402
from jax_ddqn.stepping import plan_steps  # noqa: E402


def chunk_program(c: Config) -> str:
    """The optimized HLO text of the compiled loop's jitted chunk for `c` (a fresh run in a temporary directory)."""
    with tempfile.TemporaryDirectory() as run_dir, holding_run_dirs():
        runs, steps = set_up(dataclasses.replace(c, run_dir=run_dir), False)
        try:
            plan, _ = plan_steps(c, 0, 0, steps.chunk, steps.rows_in_buffer, True, 0)
            (run,) = runs  # one run's chunk takes its replay apart from its state
            buffer, rest = run.state.replay, run.state._replace(replay=None)
            return steps.run_chunk.lower(steps.handle, buffer, rest, plan).compile().as_text()
        finally:
            steps.close()
            for run in runs:
                run.log.close()


def frame_copies(c: Config) -> list[str]:
    """The chunk's `copy` instructions whose result is the whole frames array."""
    shape = f"u8[{c.replay_capacity // c.num_envs},{c.num_envs},{c.screen_size},{c.screen_size}]"
    return [
        line.strip() for line in chunk_program(c).splitlines() if re.search(rf"= {re.escape(shape)}\S* copy\(", line)
    ]


def timed(capacity: int, against: Path, steps: int, rounds: int) -> dict:
    """ms per agent step of `fast` at `capacity` from this checkout and from `against`, legs alternating."""
    flags = ("--replay-capacity", str(capacity))
    legs, ms = alternating({str(tree): partial(leg, "fast", steps, flags, tree) for tree in (ROOT, against)}, rounds)
    return dict(ms_per_agent_step=ms, this_over_against=ms[str(ROOT)] / ms[str(against)], legs=legs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--replay-capacity", type=int, default=None)
    parser.add_argument("--against", type=Path, help="another checkout to time beside this one")
    parser.add_argument("--steps", type=int, default=5_000, help="learning agent steps per timed leg")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    overrides = {} if args.replay_capacity is None else {"replay_capacity": args.replay_capacity}
    c = preset(args.preset, progress=False, **overrides)
    copies = frame_copies(c)
    size = c.replay_capacity * c.screen_size**2 / 1e6
    print(f"{args.preset}, {c.replay_capacity:,} transitions: {len(copies)} copies of the frames ({size:.1f} MB each)")
    for line in copies:
        print("  " + line[:140])
    if args.against is None:
        return
    result = dict(
        command=" ".join(["python", "benchmarks/buffer_copies.py", *sys.argv[1:]]),
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        replay_capacity=c.replay_capacity,
        frame_copies=len(copies),
        against_commit=subprocess.run(
            ["git", "-C", str(args.against), "rev-parse", "HEAD"], capture_output=True, text=True
        ).stdout.strip(),
        **timed(c.replay_capacity, args.against.resolve(), args.steps, args.rounds),
        **run_info(),
    )  # run_info names the commit and machine
    out = ROOT / f"benchmarks/results/buffer-copies-{c.replay_capacity}.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"this tree / {args.against} per agent step: {result['this_over_against']:.3f}  (wrote {out})")


if __name__ == "__main__":
    main()
