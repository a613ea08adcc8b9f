"""The data-efficient recipe's page: each screen against the fast preset's seed 0."""

from __future__ import annotations

from pathlib import Path

from jax_ddqn.plot import plot_runs
from studies import pages, rundata
from studies.plans import LAB, runs, settings

STUDY = "data_efficient"
HERE = LAB / STUDY


def build() -> list[Path]:
    plan, planned = settings(STUDY), runs(STUDY)
    started = [n for n in planned if rundata.progress(n)[0] != "not started"]
    baseline = plan["baseline"]
    rows = [pages.milestone_row(f"`fast` ({baseline})", "--preset fast --seed 0", baseline)]
    rows += [pages.milestone_row(planned[n].label, " ".join(planned[n].flags), n) for n in started]
    written = []
    picture = "(no screen has started yet)"
    if started:
        plot_runs(
            [rundata.files(rundata.find(n)) for n in [baseline, *started]],
            HERE / "screens.png",
            hlines=tuple(plan["bars"]),
            title="Pong from the fast preset: data-efficiency screens (seed in each name)",
        )
        picture, written = "![curves](screens.png)", [HERE / "screens.png"]
    done = all(rundata.progress(n)[0] == "done" for n in planned)
    headline = (
        "**Screens done; see the findings.**" if done else "**In progress: not every screen has run (status below).**"
    )
    page = pages.write(
        STUDY,
        headline=headline,
        rows="\n".join(rows),
        picture=picture,
        findings=pages.bullets(pages.sections(STUDY, "findings.md"), started, "- none yet"),
        notes=pages.bullets(pages.sections(STUDY, "notes.md"), started, "- none yet"),
    )
    return [page, *written]
