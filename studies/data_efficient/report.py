"""The data-efficient recipe's page: each screen against the fast preset's seed 0."""

from __future__ import annotations

from pathlib import Path

import numpy as np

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
    first, name = min((rundata.first_steps_to(n, 18), n) for n in planned)
    soonest = f"{first / 1000:.0f}k ({name})" if np.isfinite(first) else "none"
    met = "met" if first <= 100_000 else "not met"
    headline = (
        f"**{'Screens done' if done else 'In progress (status below)'}, one seed each to 150k agent steps: the "
        f"soonest first evaluation >= 18 of a screen is at {soonest}; the target of 100k is {met} so far.**"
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
