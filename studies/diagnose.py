"""Has a checkpoint learned values, actions, both or neither? One near-greedy episode, read against its own returns.

    python studies/diagnose.py RUN_OR_CHECKPOINT [--eps 0.05] [--seed 123]

Prints, as JSON: the episode's score and length; the correlation between max_a Q(s, a) and the realised
discounted return-to-go G_t (near 1 when the value function is right, whatever the policy); and the mean
action gap (best minus second-best Q) with the mean spread of Q across actions (near 0 while the net still
thinks every action is as good as any other). A Pong agent stuck at -21 with a high correlation and a tiny
gap has learned to predict its losses but not yet which action prevents them.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from jax_ddqn.evaluate import discounted_returns, load_agent, q_trace


def diagnose(path: str, eps: float, seed: int) -> dict:
    c, params, ckpt = load_agent(path)
    trace = q_trace(c, params, eps=eps, seed=seed)
    qs = trace["q"]
    g = discounted_returns(trace["rewards"], trace["dones"], c.gamma, trace["tail_value"])
    ranked = np.sort(qs, axis=1)
    return dict(
        checkpoint=str(ckpt),
        score=float(trace["rewards"].sum()),
        length=len(g),
        eps=eps,
        corr_max_q_vs_return=float(np.corrcoef(qs.max(1), g)[0, 1]),
        mean_max_q=float(qs.max(1).mean()),
        mean_return_to_go=float(g.mean()),
        mean_action_gap=float((ranked[:, -1] - ranked[:, -2]).mean()),
        mean_q_spread_across_actions=float(qs.std(1).mean()),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path")
    ap.add_argument("--eps", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=123)
    args = ap.parse_args()
    print(json.dumps(diagnose(args.path, args.eps, args.seed), indent=1))


if __name__ == "__main__":
    main()
