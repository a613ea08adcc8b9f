"""The sticky-actions page: each run under both its protocols, beside the same seed trained without them."""

from __future__ import annotations

from pathlib import Path

from jax_ddqn.plot import plot_runs
from studies import pages, rundata
from studies.plans import LAB, runs

STUDY = "sticky"
HERE = LAB / STUDY


def build() -> list[Path]:
    planned = runs(STUDY)
    started = [n for n in planned if rundata.progress(n)[0] != "not started"]
    rows, evals, bests = [], [], []
    for name in started:
        state, reached = rundata.progress(name)
        main, easy = rundata.evaluations(name), rundata.evaluations(name, "eval2")
        plain = rundata.evaluations(planned[name].compare_with)
        bests.append(f"{name} {max(e['mean'] for e in main):.1f} by {reached // 1000}k")
        rows.append(
            f"| {name} | {state} ({reached:,} steps) | {rundata.first_at_text(main, 18)} | "
            f"{rundata.first_at_text(easy, 18)} | {rundata.first_at_text(plain, 18)} ({planned[name].compare_with}) | "
            f"{rundata.ms_text(rundata.learning_ms_per_step(name))} | {rundata.machine_and_commit(name)} |"
        )
        easy_at = {e["env_step"]: f"{e['mean']:.1f} +- {e['std']:.1f}" for e in easy}
        evals += [
            f"| {name} | {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.0f} | {e['mean']:.1f} +- {e['std']:.1f} | "
            f"{easy_at.get(e['env_step'], '-')} |"
            for e in main
        ]
    plot_runs(
        [rundata.files(planned[n]) for n in started],
        HERE / "sticky.png",
        hlines=(18,),
        title="Pong, fast preset trained with sticky actions (p = 0.25): evaluation at eps 0.05 with "
        "sticky actions, and at eps 0.01 without",
    )
    page = pages.write(
        STUDY,
        rows="\n".join(rows),
        bests=", ".join(bests),
        evals="\n".join(evals),
        findings=pages.bullets(pages.sections(STUDY, "findings.md"), started, "- none yet"),
        notes=pages.bullets(pages.sections(STUDY, "notes.md"), started, "- none"),
    )
    return [page, HERE / "sticky.png"]
