"""The Breakout page: the second game's run, its evaluations and its curve."""

from __future__ import annotations

from pathlib import Path

from jax_ddqn.plot import plot_runs
from studies import pages, rundata
from studies.plans import LAB, runs, settings

STUDY = "breakout"
HERE = LAB / STUDY


def build() -> list[Path]:
    bar, ((name, run),) = settings(STUDY)["bar"], runs(STUDY).items()
    state, reached = rundata.progress(name)
    evals = rundata.evaluations(name)
    rows = [
        f"| {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.0f} | {e['mean']:.1f} +- {e['std']:.1f} | "
        f"{e['min']:g} | {e['max']:g} |"
        for e in evals
    ]
    plot_runs(
        [rundata.files(run)],
        HERE / "breakout-curve.png",
        hlines=(bar,),
        title="Breakout, fast preset with replay 100k, seed 0: evaluation (10 episodes, eps 0.01) and training scores",
    )
    if state != "done":
        headline = f"**In progress: the run has not reached {run.total_steps:,} agent steps (status below).**"
    else:
        reached_bar = "reached" if rundata.first_at(evals, bar) else "not reached"
        headline = (
            f"**Done: {run.total_steps:,} agent steps. The target, an evaluation mean >= {bar}, was {reached_bar}: "
            f"best {rundata.best_eval_text(evals)}.**"
        )
    findings, notes = pages.sections(STUDY, "findings.md"), pages.sections(STUDY, "notes.md")
    page = pages.write(
        STUDY,
        headline=headline,
        summary=(
            f"| {name} | {state} ({reached:,} agent steps) | {rundata.first_at_text(evals, bar)} | "
            f"{rundata.best_eval_text(evals)} | {rundata.machine_and_commit(name)} |"
        ),
        command=" ".join(["python train.py", *run.train_flags(), "--run-dir", str(run.live.relative_to(LAB.parent))]),
        evals="\n".join(rows),
        findings=findings.get(name, "none yet"),
        so_far="" if state == "done" else " so far",
        notes=notes.get(name, "none"),
    )
    return [page, HERE / "breakout-curve.png"]
