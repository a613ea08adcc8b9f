"""The Pong study (#20): which runs it needs, which are done, how to continue the rest, and its pages.

    python benchmarks/study.py status              # every planned run: steps reached, and the command to go on
    nohup python benchmarks/study.py run NAME &    # start NAME, or resume it from its latest checkpoint
    python benchmarks/study.py report              # docs/results/overestimation.md (+ .png, -data.json)

Each run lives in runs/study/NAME and is an ordinary run directory (config.json with commit and machine,
metrics.jsonl, checkpoints with the replay buffer), so `python train.py --resume runs/study/NAME` continues it
across sessions. Training evaluations record, besides the score, the mean predicted Q(s_t, a_t) of the played
actions and the realised discounted return G_t of the same steps (jax_ddqn.evaluate, value_estimates), which is
what the overestimation page reads.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from jax_ddqn.machine import describe

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs/study"
RESULTS = ROOT / "docs/results"
STEPS = 300_000
COMMON = ["--total-steps", str(STEPS), "--eval-every", "25000", "--no-progress"]

# name -> the flags that make it differ from the default preset (seed included).
PLANNED: dict[str, list[str]] = {
    **{f"dqn-s{s}": ["--target", "max", "--seed", str(s)] for s in range(3)},
    **{f"ddqn-s{s}": ["--target", "double", "--seed", str(s)] for s in range(3)},
}
ALGORITHMS = {"dqn": "DQN (max target)", "ddqn": "Double DQN"}


def command(name: str) -> list[str]:
    """The train.py command that starts `name`, or resumes it when it has a checkpoint."""
    run_dir = RUNS / name
    if (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir()):
        return [sys.executable, "train.py", "--resume", str(run_dir.relative_to(ROOT)), "--no-progress"]
    return [sys.executable, "train.py", *PLANNED[name], *COMMON, "--run-dir", str(run_dir.relative_to(ROOT))]


def records(name: str) -> list[dict]:
    path = RUNS / name / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def progress(name: str) -> tuple[str, int]:
    """(done | partial | not started, agent steps reached)."""
    rs = records(name)
    if not rs:
        return "not started", 0
    if any(r["kind"] == "end" and r["env_step"] >= STEPS for r in rs):
        return "done", STEPS
    return "partial", max(r["env_step"] for r in rs)


def status(where: dict[str, tuple[str, int]]) -> str:
    """The table `status` prints, from each planned run's `progress`."""
    lines = [f"{'run':<10} {'state':<12} {'agent steps':>11}  command to continue"]
    for name, (state, steps) in where.items():
        cmd = "" if state == "done" else " ".join(["python", *command(name)[1:]])
        lines.append(f"{name:<10} {state:<12} {steps:>11,}  {cmd}")
    return "\n".join(lines)


def eval_table(name: str) -> dict[str, np.ndarray]:
    evals = [r for r in records(name) if r["kind"] == "eval" and "q_taken_mean" in r]
    return {key: np.array([e[key] for e in evals], float)
            for key in ("env_step", "mean", "q_taken_mean", "return_mean", "overestimation", "wall_s")}


def run_machine(name: str) -> str:
    info = json.loads((RUNS / name / "config.json").read_text())
    return f"{describe(info.get('machine', {}))}, commit {(info.get('git_commit') or '?')[:7]}"


def report() -> None:
    """Overestimation page from whatever evaluations the DQN and Double DQN runs have so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    where = {name: progress(name) for name in PLANNED}
    data = {name: eval_table(name) for name, (state, _) in where.items() if state != "not started"}
    data = {name: d for name, d in data.items() if len(d["env_step"])}
    fig, (ax_q, ax_score) = plt.subplots(1, 2, figsize=(11, 4))
    rows = []
    for (algo, label), color in zip(ALGORITHMS.items(), ("tab:red", "tab:blue")):
        seeds = {n: d for n, d in data.items() if n.startswith(f"{algo}-s")}
        if not seeds:
            continue
        steps = sorted(set.intersection(*(set(d["env_step"].tolist()) for d in seeds.values())))
        at = {key: np.array([[d[key][d["env_step"].tolist().index(s)] for s in steps] for d in seeds.values()])
              for key in ("mean", "q_taken_mean", "return_mean", "overestimation")}
        for key, style, what in (("q_taken_mean", "-", "predicted Q(s, a)"), ("return_mean", "--", "realised G")):
            ax_q.plot(steps, at[key].mean(0), style, color=color, label=f"{label}: {what}")
            ax_q.fill_between(steps, at[key].min(0), at[key].max(0), color=color, alpha=0.15, lw=0)
        ax_score.plot(steps, at["mean"].mean(0), "-o", ms=3, color=color, label=f"{label} ({len(seeds)} seeds)")
        ax_score.fill_between(steps, at["mean"].min(0), at["mean"].max(0), color=color, alpha=0.15, lw=0)
        for i, s in enumerate(steps):
            rows.append((label, int(s), len(seeds), at["q_taken_mean"][:, i].mean(), at["return_mean"][:, i].mean(),
                         at["overestimation"][:, i].mean(), at["overestimation"][:, i].min(),
                         at["overestimation"][:, i].max(), at["mean"][:, i].mean()))
    ax_q.set(xlabel="agent steps", ylabel="value (clipped rewards, gamma 0.99)",
             title="predicted Q vs realised return, greedy evaluation episodes")
    ax_score.set(xlabel="agent steps", ylabel="evaluation mean score", title="score (band: min-max over seeds)")
    for ax in (ax_q, ax_score):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "overestimation.png", dpi=90)
    plt.close(fig)

    (RESULTS / "overestimation-data.json").write_text(json.dumps(
        {name: {k: v.tolist() for k, v in d.items()} | {"machine": run_machine(name), "state": where[name][0]}
         for name, d in data.items()}, indent=1) + "\n")
    table = ["| algorithm | agent steps | seeds | mean predicted Q(s,a) | mean realised G | gap (mean) | gap (min-max over seeds) | eval score (mean) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    table += [f"| {a} | {s:,} | {n} | {q:.3f} | {g:.3f} | {gap:+.3f} | {lo:+.3f} .. {hi:+.3f} | {score:.1f} |"
              for a, s, n, q, g, gap, lo, hi, score in rows]
    runs = [f"| {name} | {where[name][0]} ({where[name][1]:,} steps) | {run_machine(name)} | "
            f"`python train.py {' '.join(PLANNED[name] + COMMON)} --run-dir runs/study/{name}` |" for name in data]
    done = sum(state == "done" for state, _ in where.values())
    state = ("" if done == len(PLANNED) else f"**In progress: {done} of {len(PLANNED)} planned runs done. The table "
             "holds what the evaluations so far say; it is not yet a result.**\n\n")
    page = OVERESTIMATION_PAGE.format(state=state, table="\n".join(table), runs="\n".join(runs), status=status(where))
    (RESULTS / "overestimation.md").write_text(page)
    print(f"wrote {RESULTS / 'overestimation.md'}, overestimation.png, overestimation-data.json")


OVERESTIMATION_PAGE = """# Does Double DQN overestimate less than DQN on Pong?

{state}Plain DQN (`--target max`) against Double DQN (`--target double`), otherwise the `default` preset, on Pong to
300k agent steps. At every evaluation (every 25k agent steps; 10 episodes, eps 0.01, no sticky actions, up to 30
no-op starts, full games, no life-loss terminals) the run records the mean over every step of the greedy episodes
of the predicted Q(s_t, a_t) for the action played, and the realised discounted return G_t of the same steps
(clipped rewards, gamma 0.99, no bootstrap past the episode's end); the gap is predicted minus realised
(van Hasselt et al. 2016, figure 1). Generated by `python benchmarks/study.py report` from the runs below.

![predicted vs realised](overestimation.png)

{table}

## Runs

| run | state | machine, commit | command |
| --- | --- | --- | --- |
{runs}

The runs ran side by side on one 2-core VM with other work, so their wall-clock is not a speed figure.

## Status of the planned runs

```
{status}
```
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    sub.add_parser("status")
    run = sub.add_parser("run")
    run.add_argument("name", choices=sorted(PLANNED))
    sub.add_parser("report")
    args = parser.parse_args()
    if args.what == "status":
        print(status({name: progress(name) for name in PLANNED}))
    elif args.what == "run":
        RUNS.mkdir(parents=True, exist_ok=True)
        raise SystemExit(subprocess.call(command(args.name), cwd=ROOT))
    else:
        report()


if __name__ == "__main__":
    main()
