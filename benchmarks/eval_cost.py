"""What one periodic evaluation costs: wall-clock seconds of `jax_ddqn.evaluate.evaluate` for E episodes played in
E parallel lanes, for a strong agent (long games) and the same net untrained (short ones), on this machine.

    python benchmarks/eval_cost.py [--agent pretrained/pong --episodes 10 20 40 --rounds 2]
        [--out benchmarks/results/eval-cost.json --page docs/eval-cost.md] [--from-json]

The lab's evaluations (issue 57) should have a small standard error and cost under about 15% of a run: this says
what more episodes cost; studies/noise.py says what they would buy (the share of a metric's spread across seeds
that the games' own sampling explains). Each E is timed after a first, untimed evaluation compiled the net, on
the evaluation seeds of the lab's shared rule, in turn per round.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import jax
from record import record

from jax_ddqn import checkpoint
from jax_ddqn.config import SHARED_EVAL_SEED
from jax_ddqn.evaluate import evaluate, load_agent
from jax_ddqn.learner import make_learner
from jax_ddqn.machine import describe

ROOT = Path(__file__).resolve().parents[1]


def timed(c, params, episodes: int, seed: int) -> dict:
    start = time.perf_counter()
    result = evaluate(c, params, episodes=episodes, eps=0.01, seed=seed, value_estimates=True)
    return dict(seconds=time.perf_counter() - start, mean=result["mean"], mean_length=result["mean_length"])


PAGE = """# What one evaluation costs

`{command}` at commit `{commit}`, {date}, on {machine}; the 1-minute load average before it: {load:.1f}. Each
evaluation plays E episodes at eps 0.01 in E parallel lanes, value estimates on (as training's evaluations do),
median over {rounds} round(s) of wall-clock seconds; the agent `{agent}`, and the same network untrained.

| episodes E | {agent}: seconds (mean game length, agent steps) | untrained: seconds (mean game length) |
| --- | --- | --- |
{rows}
"""


def page(result: dict) -> str:
    rows = []
    for e in result["args"]["episodes"]:
        cells = []
        for net in ("agent", "untrained"):
            legs = [leg for leg in result["legs"] if leg["episodes"] == e and leg["net"] == net]
            cells.append(
                f"{statistics.median(leg['seconds'] for leg in legs):.1f} "
                f"({statistics.median(leg['mean_length'] for leg in legs):.0f})"
            )
        rows.append(f"| {e} | {' | '.join(cells)} |")
    a = result["args"]
    return PAGE.format(
        command=f"python benchmarks/eval_cost.py {a['argv']}".strip(),
        commit=(result.get("git_commit") or "?")[:7],
        date=result["date"],
        machine=describe(result["machine"]),
        load=result["load_before"],
        rounds=a["rounds"],
        agent=a["agent"],
        rows="\n".join(rows),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", default="pretrained/pong")
    ap.add_argument("--episodes", type=int, nargs="+", default=[10, 20, 40])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/eval-cost.json")
    ap.add_argument("--page", type=Path, default=ROOT / "docs/eval-cost.md")
    ap.add_argument("--from-json", action="store_true", help="measure nothing: rewrite --page from --out")
    args = ap.parse_args()
    if not args.from_json:
        load = os.getloadavg()[0]
        c, params, ckpt = load_agent(ROOT / args.agent)
        n_actions = checkpoint.read_meta(ckpt)["n_actions"]
        nets = dict(agent=params, untrained=make_learner(c, n_actions).init(jax.random.PRNGKey(0)).params)
        for params_ in nets.values():
            evaluate(c, params_, episodes=2, eps=0.01, seed=0, value_estimates=True)  # compile, untimed
        legs = []
        for r in range(args.rounds):
            for e in args.episodes:
                for net, params_ in nets.items():
                    leg = dict(timed(c, params_, e, SHARED_EVAL_SEED + 25_000 * (r + 1)), episodes=e, net=net)
                    print(f"E={e:<3} {net:<9} {leg['seconds']:6.1f} s, mean {leg['mean']:.1f}", flush=True)
                    legs.append(leg)
        result = record(args, legs=legs, load_before=load)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    args.page.write_text(page(json.loads(args.out.read_text())))
    print(f"wrote {args.page}")


if __name__ == "__main__":
    main()
