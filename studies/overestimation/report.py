"""The overestimation page: predicted Q against realised return at every evaluation, DQN beside Double DQN."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from studies import pages, rundata
from studies.plans import LAB, runs, settings

STUDY = "overestimation"
HERE = LAB / STUDY
KEYS = ("env_step", "mean", "q_taken_mean", "return_mean", "overestimation", "wall_s")


def eval_table(name: str) -> dict[str, np.ndarray]:
    """The run's evaluations that recorded value estimates, one array per figure."""
    evals = [e for e in rundata.evaluations(name) if "q_taken_mean" in e]
    return {key: np.array([e[key] for e in evals], float) for key in KEYS}


def across_seeds(tables: list[dict[str, np.ndarray]], keys) -> tuple[list[int], dict[str, list[np.ndarray]]]:
    """Every evaluation step any seed has, and per key the values at each step of the seeds that reached it (the
    table's seeds column): a seed still running never hides the finished seeds' later steps."""
    steps = sorted(set().union(*(t["env_step"].tolist() for t in tables)))
    at = {
        key: [
            np.array([t[key][t["env_step"].tolist().index(s)] for t in tables if s in t["env_step"].tolist()])
            for s in steps
        ]
        for key in keys
    }
    return steps, at


def per_run_gap_rows(data: dict[str, dict[str, np.ndarray]], gap_from: int) -> list[str]:
    """A row per run: its mean predicted Q and mean gap over its evaluations from `gap_from` on, where a single
    number per seed lets seeds be compared whole, then its score milestones."""
    rows = [
        "| run | evaluations averaged | mean predicted Q(s,a) | mean gap | first eval >= 18 | last eval (at) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, d in data.items():
        kept = d["env_step"] >= gap_from
        if not kept.any():
            continue
        hit = rundata.first_steps_to(name, 18)
        first = f"{hit // 1000:.0f}k" if np.isfinite(hit) else "not reached"
        span = f"{gap_from // 1000}k-{int(d['env_step'][kept].max()) // 1000}k"
        rows.append(
            f"| {name} | {int(kept.sum())} ({span}) | {d['q_taken_mean'][kept].mean():.3f} | "
            f"{d['overestimation'][kept].mean():+.3f} | {first} | "
            f"{d['mean'][-1]:.1f} ({int(d['env_step'][-1]) // 1000}k) |"
        )
    return rows


def per_algorithm(data: dict[str, dict[str, np.ndarray]], algorithms: dict[str, str]) -> dict[str, tuple]:
    """label -> (steps, mean, low, high): each figure's mean and min-max over the seeds at every step."""
    out = {}
    for algo, label in algorithms.items():
        seeds = [d for n, d in data.items() if n.startswith(f"{algo}-s")]
        if seeds:
            steps, at = across_seeds(seeds, KEYS[1:5])
            mean, low, high = (
                {k: np.array([reduce(v) for v in at[k]]) for k in at} for reduce in (np.mean, np.min, np.max)
            )
            out[label] = (steps, mean, low, high, [len(v) for v in at["mean"]])
    return out


def draw(curves: dict[str, tuple], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_q, ax_score) = plt.subplots(1, 2, figsize=(11, 4))
    for (label, (steps, mean, low, high, seeds)), color in zip(curves.items(), ("tab:red", "tab:blue")):
        for key, style, what in (("q_taken_mean", "-", "predicted Q(s, a)"), ("return_mean", "--", "realised G")):
            ax_q.plot(steps, mean[key], style, color=color, label=f"{label}: {what}")
            ax_q.fill_between(steps, low[key], high[key], color=color, alpha=0.15, lw=0)
        shown = (
            f"{max(seeds)} seed{'s' if max(seeds) > 1 else ''}"
            if min(seeds) == max(seeds)
            else f"{min(seeds)}-{max(seeds)} seeds"
        )
        ax_score.plot(steps, mean["mean"], "-o", ms=3, color=color, label=f"{label} ({shown})")
        ax_score.fill_between(steps, low["mean"], high["mean"], color=color, alpha=0.15, lw=0)
    ax_q.set(
        xlabel="agent steps",
        ylabel="value (clipped rewards, gamma 0.99)",
        title="predicted Q vs realised return, greedy evaluation episodes",
    )
    ax_score.set(xlabel="agent steps", ylabel="evaluation mean score", title="score (band: min-max over seeds)")
    for ax in (ax_q, ax_score):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def build() -> list[Path]:
    plan, planned = settings(STUDY), runs(STUDY)
    where = {name: rundata.progress(name) for name in planned}
    data = {name: eval_table(name) for name, (state, _) in where.items() if state != "not started"}
    data = {name: d for name, d in data.items() if len(d["env_step"])}
    curves = per_algorithm(data, plan["algorithms"])
    draw(curves, pages.output(HERE / "overestimation.png"))
    summary = {
        name: {k: v.tolist() for k, v in d.items()}
        | {"machine": rundata.machine_and_commit(name), "state": where[name][0]}
        for name, d in data.items()
    }
    pages.output(HERE / "overestimation-data.json").write_text(json.dumps(summary, indent=1) + "\n")
    table = [
        "| algorithm | agent steps | seeds | mean predicted Q(s,a) | mean realised G | gap (mean) "
        "| gap (min-max over seeds) | eval score (mean) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, (steps, mean, low, high, seeds) in curves.items():
        for i, s in enumerate(steps):
            table.append(
                f"| {label} | {int(s):,} | {seeds[i]} | {mean['q_taken_mean'][i]:.3f} | {mean['return_mean'][i]:.3f} | "
                f"{mean['overestimation'][i]:+.3f} | "
                f"{low['overestimation'][i]:+.3f} .. {high['overestimation'][i]:+.3f} | "
                f"{mean['mean'][i]:.1f} |"
            )
    run_rows = [
        f"| {name} | {where[name][0]} ({where[name][1]:,} steps) | {rundata.machine_and_commit(name)} | "
        f"`python train.py {' '.join(planned[name].train_flags())} "
        f"--run-dir {planned[name].live.relative_to(LAB.parent)}` |"
        for name in data
    ]
    done = sum(state == "done" for state, _ in where.values())
    state = (
        ""
        if done == len(where)
        else f"**In progress: {done} of {len(where)} planned runs done. The table holds what the evaluations so far "
        "say; it is not yet a result.**\n\n"
    )
    findings = pages.sections(STUDY, "findings.md")
    page = pages.write(
        STUDY,
        state=state,
        table="\n".join(table),
        per_run="\n".join(per_run_gap_rows(data, plan["gap_from"])),
        gap_from=str(plan["gap_from"] // 1000),
        runs="\n".join(run_rows),
        so_far=" so far" if state else "",
        findings=findings.get("overestimation", "nothing yet"),
        notes=pages.bullets(pages.sections(STUDY, "notes.md"), data, "- none yet"),
    )
    return [page, pages.output(HERE / "overestimation.png"), pages.output(HERE / "overestimation-data.json")]
