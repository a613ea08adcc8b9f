"""Two runs each pinned to one core against one run on both cores: the agent steps per second the machine does.

    python benchmarks/pinned_pairs.py [--preset fast --warmup 10000 --steps 8000 --rounds 2]
        [--out benchmarks/results/pinned-pairs.json --page docs/pinned-pairs.md] [--from-json]

The lab's question (issue 57): is a pair of runs, the two arms of a paired comparison, better run side by side,
each on one core (`taskset -c 0` and `taskset -c 1`), or one after the other on both cores? Each leg trains the
preset from scratch with the lab's settings (its own warm-up, then `--steps` learning agent steps; no evaluation,
no checkpoints); legs alternate (both cores, pinned pair, and again per round) so drift in the machine's speed hits
both. A leg's figure is agent steps/s past compilation: one run, the median of its learning log windows; a pinned
pair, the steps both made while both were learning, over that time (seeds.py's `overlap_sps`). The 1-minute load
average before each leg says whether anything else shared the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
from pathlib import Path

from record import record
from seeds import flags, learning_sps, overlap_sps, run_together

from jax_ddqn.machine import describe

ROOT = Path(__file__).resolve().parents[1]
MODES = ("both cores", "pinned pair")


def leg(args, mode: str) -> dict:
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        run_dirs = [Path(tmp) / f"s{s}" for s in range(1 if mode == "both cores" else 2)]
        commands = [flags(args, s, 1, d) for s, d in enumerate(run_dirs)]
        if mode == "pinned pair":
            commands = [["taskset", "-c", str(core), *cmd] for core, cmd in enumerate(commands)]
        seen = run_together(commands, run_dirs, Path(tmp), mode)
        medians = [learning_sps(d, args.warmup) for d in run_dirs]
    if mode == "both cores":
        sps, overlap_s = medians[0], None
    else:
        sps, overlap_s = overlap_sps(seen, args.warmup)
        if sps is None:
            raise RuntimeError("the pinned runs' learning windows did not overlap; raise --steps")
    print(f"{mode:<12} {sps:7.1f} agent steps/s ({1000 / sps:.2f} ms per agent step of the machine)", flush=True)
    return dict(mode=mode, steps_per_s=sps, per_run=medians, overlap_s=overlap_s, load_before=load_before)


PAGE = """# Two runs pinned to one core each, against one run on both cores

`{command}` at commit `{commit}`, {date}, on {machine}. Preset `{preset}`, from scratch: {warmup:,} warm-up agent
steps, then {steps:,} learning agent steps (an update per agent step), no evaluation, no checkpoints; the legs
alternate, {rounds} round(s). Figure: agent steps/s of the whole machine past compilation (one run: the median of its
learning windows; a pinned pair: the steps both made while both were learning, over that time).

| round | one run, both cores | two runs, pinned (`taskset -c 0` / `-c 1`) | pair / one | load before (one, pair) |
| --- | --- | --- | --- | --- |
{rows}

{verdict}
"""


def page(result: dict) -> str:
    legs = result["legs"]
    one = [leg for leg in legs if leg["mode"] == "both cores"]
    pair = [leg for leg in legs if leg["mode"] == "pinned pair"]
    rows = [
        f"| {i} | {a['steps_per_s']:.1f} | {b['steps_per_s']:.1f} ({' + '.join(f'{x:.1f}' for x in b['per_run'])} "
        f"each, own medians) | {b['steps_per_s'] / a['steps_per_s']:.2f} | {a['load_before']:.1f}, "
        f"{b['load_before']:.1f} |"
        for i, (a, b) in enumerate(zip(one, pair), 1)
    ]
    ratio = statistics.median(b["steps_per_s"] / a["steps_per_s"] for a, b in zip(one, pair))
    verdict = (
        f"Median over rounds: a pinned pair did {ratio:.2f}x the agent steps of one run on both cores, so the lab "
        + (
            "can run the two arms of a pair side by side, pinned, and do more runs per hour."
            if ratio > 1.05
            else "gains nothing from pinning pairs on this machine: one run at a time on both cores does as much."
        )
    )
    a = result["args"]
    return PAGE.format(
        command=f"python benchmarks/pinned_pairs.py {a['argv']}".strip(),
        commit=(result.get("git_commit") or "?")[:7],
        date=result["date"],
        machine=describe(result["machine"]),
        rows="\n".join(rows),
        verdict=verdict,
        **{k: a[k] for k in ("preset", "warmup", "steps", "rounds")},
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--warmup", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=8_000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/pinned-pairs.json")
    ap.add_argument("--page", type=Path, default=ROOT / "docs/pinned-pairs.md")
    ap.add_argument("--from-json", action="store_true", help="measure nothing: rewrite --page from --out")
    args = ap.parse_args()
    if not args.from_json:
        legs = [leg(args, mode) for _ in range(args.rounds) for mode in MODES]
        args.out.write_text(json.dumps(record(args, legs=legs), indent=1) + "\n")
    args.page.write_text(page(json.loads(args.out.read_text())))
    print(f"wrote {args.page}")


if __name__ == "__main__":
    main()
