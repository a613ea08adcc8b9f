"""The Breakout page: each run with its command and evaluations, their curves, and the target against them all."""

from __future__ import annotations

from pathlib import Path

from jax_ddqn.plot import plot_runs
from studies import pages, rundata
from studies.plans import LAB, runs, settings

STUDY = "breakout"
HERE = LAB / STUDY


def headline(started: list[str], bar: float) -> str:
    """The target against every started run: the soonest evaluation at the bar, else the best of any run."""
    if not started:
        return "**No run started yet.**"
    reached = sorted(
        (e["env_step"], name) for name in started if (e := rundata.first_at(rundata.evaluations(name), bar))
    )
    if reached:
        steps, name = reached[0]
        return f"**The target, an evaluation mean >= {bar:g}, was first reached at {steps // 1000}k ({name}).**"
    best = max(started, key=lambda name: max((e["mean"] for e in rundata.evaluations(name)), default=float("-inf")))
    done = sum(rundata.progress(name)[0] == "done" for name in started)
    return (
        f"**The target, an evaluation mean >= {bar:g}, is not reached so far ({done} of {len(started)} runs done): "
        f"the best evaluation is {rundata.best_eval_text(rundata.evaluations(best))} ({best}).**"
    )


def row(name: str, plan, bar: float) -> str:
    state, reached = rundata.progress(name)
    evals = rundata.evaluations(name)
    cells = [
        name,
        f"`{' '.join(plan.flags)}`",
        f"{state} ({reached:,} agent steps)",
        rundata.first_at_text(evals, bar),
        rundata.best_eval_text(evals),
        rundata.ms_text(rundata.learning_ms_per_step(name)),
        rundata.machine_and_commit(name),
    ]
    return f"| {' | '.join(cells)} |"


def section(name: str, plan, findings: dict[str, str], notes: dict[str, str]) -> str:
    """A run's command, its evaluations, what they say and how it ran."""
    state, _ = rundata.progress(name)
    command = " ".join(["python train.py", *plan.train_flags(), "--run-dir", str(plan.live.relative_to(LAB.parent))])
    evals = [
        f"| {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.0f} | {e['mean']:.1f} +- {e['std']:.1f} | "
        f"{e['min']:g} | {e['max']:g} |"
        for e in rundata.evaluations(name)
    ]
    return "\n".join(
        [
            f"## {name}",
            "",
            f"```bash\n{command}\n```",
            "",
            "| agent steps | minutes | eval mean +- std | min | max |",
            "| --- | --- | --- | --- | --- |",
            *evals,
            "",
            f"What it says{'' if state == 'done' else ' so far'}: {findings.get(name, 'none yet')}",
            "",
            f"How it ran: {notes.get(name, 'none')}",
        ]
    )


def build() -> list[Path]:
    bar, planned = settings(STUDY)["bar"], runs(STUDY)
    started = [n for n in planned if rundata.progress(n)[0] != "not started"]
    plot_runs(
        [rundata.files(planned[n]) for n in started],
        pages.output(HERE / "breakout-curve.png"),
        hlines=(bar,),
        title="Breakout: each run's evaluation (10 episodes, eps 0.01) and training scores",
    )
    findings, notes = pages.sections(STUDY, "findings.md"), pages.sections(STUDY, "notes.md")
    page = pages.write(
        STUDY,
        headline=headline(started, bar),
        limits=findings.get("limits", "not yet read"),
        rows="\n".join(row(n, planned[n], bar) for n in started),
        runs="\n\n".join(section(n, planned[n], findings, notes) for n in started),
    )
    return [page, pages.output(HERE / "breakout-curve.png")]
