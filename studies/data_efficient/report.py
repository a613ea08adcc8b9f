"""The data-efficient recipe's page: each screen against the fast preset's seed 0."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from jax_ddqn.plot import plot_runs
from studies import pages, rundata
from studies.plans import LAB, runs, settings

STUDY = "data_efficient"
HERE = LAB / STUDY


FAST_SEEDS = ["fast-s0", "fast-s1", "fast-s2"]  # the extensions study's fast preset, the recipe to beat
STABLE_FLOOR = 15  # the "stable once learned": no evaluation below this after a seed's first >= 18


def recipes(names: list[str]) -> dict[str, list[str]]:
    """The planned runs grouped by recipe: a run's name less its `-s<seed>` suffix."""
    grouped: dict[str, list[str]] = {}
    for name in names:
        grouped.setdefault(re.sub(r"-s\d+$", "", name), []).append(name)
    return grouped


def low_text(low: dict | None) -> str | None:
    """An evaluation record of rundata.lowest_after_first as its mean and step, marked if below the floor; None for
    None."""
    if low is None:
        return None
    mark = "" if low["mean"] >= STABLE_FLOOR else f" (< {STABLE_FLOOR})"
    return f"{low['mean']:.1f} at {low['env_step'] / 1000:.0f}k{mark}"


def seed_cell(ref: str, kind: str = "eval") -> str:
    """One seed's first evaluation (of `kind`) >= 18 (agent steps) and how far it ran."""
    state, reached = rundata.progress(ref)
    first = rundata.first_steps_to(ref, 18, kind)
    at = f"{first / 1000:.0f}k" if np.isfinite(first) else f"not by {reached / 1000:.0f}k"
    low = low_text(rundata.lowest_after_first(ref, 18, kind))
    return f"{ref}: {at}{'' if state == 'done' else f' ({state})'}{'' if low is None else f', then lowest {low}'}"


def seeds_table(groups: dict[str, list[str]]) -> str:
    """The recipes run on more than one seed: each seed's first >= 18, the lowest evaluation after it, the median.
    A recipe whose every seed's second evaluation plays its averaged net under the first's protocol
    (`rundata.averaged_at_main_protocol`) gets a second row for that net: the recipe with the average played."""
    lines = [
        "| recipe | seeds: first eval >= 18, then the lowest evaluation after it | median first >= 18 (minutes) |",
        "| --- | --- | --- |",
    ]
    for recipe, refs in groups.items():
        for kind, row in nets(recipe, refs).items():
            cells = "; ".join(seed_cell(r, kind) for r in refs)
            lines.append(f"| {row} | {cells} | {rundata.seed_median(refs, 18, kind)} |")
    return "\n".join(lines)


def nets(recipe: str, refs: list[str]) -> dict[str, str]:
    """The evaluation kinds that score the recipe, each with its name: eval alone, or eval (the online net) and
    eval2 (the average) where every seed's eval2 plays the average on eval's games."""
    if all(rundata.averaged_at_main_protocol(r) for r in refs):
        return {"eval": f"{recipe}: online net (eval)", "eval2": f"{recipe}: averaged net (eval2)"}
    return {"eval": recipe}


def target_text(groups: dict[str, list[str]], within: int = 100_000, seeds: int = 3) -> str:
    """The target, a median over `seeds` seeds of the first evaluation >= 18 within `within` agent steps, against
    every recipe with that many seeds (each of its nets): met by which, else the soonest such median, or pending."""
    medians, pending = [], 0
    for recipe, refs in groups.items():
        if len(refs) < seeds:
            continue
        for kind, row in nets(recipe, refs).items():
            figures = rundata.seed_median_figures(refs, 18, kind)
            pending += figures is None
            if figures is not None and np.isfinite(figures[0]):
                medians.append((figures[0], row))
    if not medians:
        soonest = f"no recipe of {seeds} seeds has a median yet"
    else:
        steps, row = min(medians)
        if steps <= within:
            return f"met by {row} (median {steps / 1000:.0f}k)"
        soonest = f"the soonest median of {seeds} seeds is {steps / 1000:.0f}k ({row})"
    return f"not met so far: {soonest}" + (f"; {pending} recipe(s) with seeds still running" if pending else "")


def seeded_recipes() -> dict[str, list[str]]:
    """`fast` and every started recipe of more than one seed, each with its seeds' runs."""
    started = [n for n in runs(STUDY) if rundata.progress(n)[0] != "not started"]
    return {"fast": FAST_SEEDS, **{r: refs for r, refs in recipes(started).items() if len(refs) > 1}}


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
            pages.output(HERE / "screens.png"),
            hlines=tuple(plan["bars"]),
            title="Pong from the fast preset: data-efficiency screens (seed in each name)",
        )
        picture, written = "![curves](screens.png)", [pages.output(HERE / "screens.png")]
    done = all(rundata.progress(n)[0] == "done" for n in planned)
    first, name = min((rundata.first_steps_to(n, 18, kind), n) for n in planned for kind in nets(n, [n]))
    soonest = f"{first / 1000:.0f}k ({name})" if np.isfinite(first) else "none"
    headline = (
        f"**{'Screens done' if done else 'In progress (status below)'}: the soonest first evaluation >= 18 of any "
        f"one run (either net) is at {soonest}; the target, a first evaluation >= 18 within 100k agent steps as a "
        f"median of 3 seeds, is {target_text(seeded_recipes())}.**"
    )
    page = pages.write(
        STUDY,
        headline=headline,
        rows="\n".join(rows),
        seeds=seeds_table(seeded_recipes()),
        picture=picture,
        findings=pages.bullets(pages.sections(STUDY, "findings.md"), started, "- none yet"),
        notes=pages.bullets(pages.sections(STUDY, "notes.md"), started, "- none yet"),
    )
    return [page, *written]
