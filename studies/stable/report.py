"""The stability page (#59): each candidate's seeds against `fast`'s, the issue's targets as a table computed from
the runs (the results index shows the same table), the paired comparisons the plan fixes, every evaluation and the
curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jax_ddqn.plot import plot_runs
from studies import compare, pages, rundata
from studies.compare import RULE
from studies.data_efficient.report import STABLE_FLOOR, low_text
from studies.metrics import BAR
from studies.plans import LAB, find, runs, settings

STUDY = "stable"
HERE = LAB / STUDY
SEEDS_NEEDED = 5  # the stability target's seeds, each run to the plan's total_steps


def candidates() -> list[str]:
    """The plan's candidate arms, each ARM of its runs ARM-s<seed>, in the plan's order."""
    arms = (r.name.rpartition("-s")[0] for r in runs(STUDY).values() if r.role == "candidate")
    return list(dict.fromkeys(arms))


def arm_refs(arm: str) -> list[str]:
    """The started runs of STUDY/ARM in seed order."""
    return [name for _, name in sorted(compare.arm_runs(arm).items())]


def fell(ref: str) -> bool:
    """Whether an evaluation after the run's first >= 18 is below the floor: a fall, whatever comes later."""
    low = rundata.lowest_after_first(ref, BAR)
    return low is not None and low["mean"] < STABLE_FLOOR


def seed_text(ref: str, kind: str = "eval") -> str:
    """One seed's first >= 18 in its evaluations of `kind`, the lowest of them after it and how far it ran."""
    state, reached = rundata.progress(ref)
    first = rundata.first_steps_to(ref, BAR, kind)
    ran = f"{reached / 1000:.0f}k" + ("" if state == "done" else f", {state}")
    if not np.isfinite(first):
        return f"{ref.rpartition('-')[2]}: no 18 ({ran})"
    low = low_text(rundata.lowest_after_first(ref, BAR, kind)) or "none yet"
    return f"{ref.rpartition('-')[2]}: 18 at {first / 1000:.0f}k, lowest after {low} ({ran})"


def stability(refs: list[str], total: int) -> tuple[str, bool | None]:
    """The stability target over `refs`: met once SEEDS_NEEDED seeds ran to `total` without a fall after 18,
    missed as soon as one seed falls (or a seed ran to `total` without an 18), pending otherwise."""
    text = "; ".join(map(seed_text, refs)) or "no seed started"
    ran = [r for r in refs if rundata.progress(r)[1] >= total]
    if any(fell(r) for r in refs) or any(not np.isfinite(rundata.first_steps_to(r, BAR)) for r in ran):
        return text, False
    return text, True if len(ran) >= SEEDS_NEEDED else None


def every_20(refs: list[str], total: int) -> tuple[str, bool | None]:
    """Every seed >= 20 by `total`: missed once a seed ran to `total` without one."""
    ran = [r for r in refs if rundata.progress(r)[1] >= total]
    at_20 = [r for r in refs if rundata.first_steps_to(r, 20) <= total]
    text = f"{len(at_20)} of {len(refs)} seeds so far; {len(ran)} ran to {total / 1000:.0f}k"
    if any(r not in at_20 for r in ran):
        return text, False
    return text, True if len(ran) >= SEEDS_NEEDED and len(at_20) == len(refs) else None


def median_18(refs: list[str]) -> tuple[str, bool | None]:
    """The median seed's first >= 18 in agent steps (its minutes left out: the arms ran on other machines and
    loads), against 100k, once SEEDS_NEEDED seeds are in."""
    if not refs:
        return "no seed started", None
    figures, text = rundata.seed_median_figures(refs, BAR), rundata.seed_median(refs, BAR, minutes=False)
    if figures is None or len(refs) < SEEDS_NEEDED:
        return text, None
    return text, bool(figures[0] <= 100_000)


def judged(a: str, b: str, metric: str, budget: int) -> str:
    """The plan's comparison as a row of compare.TABLE_HEAD: on the seeds both arms ran to the budget, or, with
    fewer than the rule's first look, the pairs so far."""
    runs_a, runs_b = compare.arm_runs(a), compare.arm_runs(b)
    both = [(s, runs_a[s], runs_b[s]) for s in sorted(runs_a) if s in runs_b]
    seeds = [s for s, *pair in both if min(rundata.progress(r)[1] for r in pair) >= budget]
    if len(seeds) >= RULE.min_pairs:
        return compare.table_row(compare.paired(a, b, metric, budget, seeds))
    shown = f"{len(seeds)} ({', '.join(map(str, seeds))})" if seeds else "0"
    return (
        f"| `{a}` | `{b}` | {metric}, {budget // 1000}k | {shown} | - | - | not judged: the rule looks from "
        f"{RULE.min_pairs} pairs at {budget // 1000}k |"
    )


def ms_per_step(refs: list[str]) -> str:
    """Each run's median ms per agent step while learning, with its CPU's family/model."""
    cpu = {r: rundata.saved_config(r)["machine"]["cpu_family_model"] for r in refs}
    cells = [f"{r} {rundata.ms_text(rundata.learning_ms_per_step(r))} ({cpu[r]})" for r in refs]
    return "; ".join(cells) or "-"


def targets_table(lab: str) -> str:
    """The issue's targets, a row per target and arm (`fast`, then each candidate with a seed started), each with
    what its seeds measured and whether that meets it: yes, no, or - while seeds are still running; `lab` is the
    lab folder's path from the page the table goes on."""
    plan = settings(STUDY)
    total = plan["total_steps"]
    arms = {plan["baseline"]: arm_refs(plan["baseline"])}
    arms |= {f"{STUDY}/{c}": arm_refs(f"{STUDY}/{c}") for c in candidates()}
    started = {arm: refs for arm, refs in arms.items() if refs}
    targets = {
        f"stable: on each of {SEEDS_NEEDED} seeds to {total / 1000:.0f}k, no evaluation below {STABLE_FLOOR} after "
        "the first >= 18": lambda refs: stability(refs, total),
        "faster: the median seed's first evaluation >= 18 within 100k": median_18,
        f"every seed >= 20 by {total / 1000:.0f}k": lambda refs: every_20(refs, total),
    }
    verdict = {True: "yes", False: "**no**", None: "-"}
    lines = ["| target | arm | its seeds | met |", "| --- | --- | --- | --- |"]
    for target, measure in targets.items():
        lines += [
            f"| {target} | `{arm}` | {text} | {verdict[met]} |"
            for arm, (text, met) in zip(started, map(measure, started.values()))
        ]
    lines.append(
        "| minutes: no slower per agent step than `fast`, or sooner to 18 in minutes | every arm | measured side by "
        "side on one machine only (`python benchmarks/extensions_cost.py`); the runs' own ms per agent step ran "
        "under different loads (the page's evaluations section) | - |"
    )
    unstarted = [f"`{STUDY}/{c}`" for c in candidates() if f"{STUDY}/{c}" not in started]
    if unstarted:
        lines.append(f"| every target | {', '.join(unstarted)} | no seed started | - |")
    lines.append(
        f"| robust: trained with sticky actions, >= 16 within 500k at eps 0.01 with them | - | trained once a "
        f"candidate wins here ([sticky study]({lab}sticky/README.md)) | - |"
    )
    return "\n".join(lines)


def comparisons_table() -> str:
    plan = settings(STUDY)
    rows = [
        judged(f"{STUDY}/{candidate}", plan["baseline"], c["metric"], c["budget"])
        for candidate in candidates()
        for c in plan["comparisons"]
    ]
    return "\n".join([compare.TABLE_HEAD, *rows])


def two_nets_table(refs: list[str]) -> str:
    """The runs of `refs` whose second evaluation (eval2) played their other net on the first one's games: a row
    each, the two nets' first >= 18 and lowest evaluation after it, one training judged twice."""
    lines = ["| run | eval | its seed | eval2 | its seed |", "| --- | --- | --- | --- | --- |"]
    lines += [
        f"| {r} | {rundata.protocol_text(r)} | {seed_text(r)} | {rundata.protocol_text(r, 'eval2')} | "
        f"{seed_text(r, 'eval2')} |"
        for r in refs
        if rundata.other_net_on_same_games(r)
    ]
    return "\n".join(lines) if len(lines) > 2 else "no run yet"


def evaluations_table(refs: list[str]) -> str:
    """Every evaluation mean of `refs`, a row per agent step, a column per run."""
    at = {r: {e["env_step"]: e["mean"] for e in rundata.evaluations(r)} for r in refs}
    steps = sorted({s for means in at.values() for s in means})
    lines = [f"| agent steps | {' | '.join(refs)} |", f"| --- |{' --- |' * len(refs)}"]
    for s in steps:
        cells = (f"{at[r][s]:.1f}" if s in at[r] else "" for r in refs)
        lines.append(f"| {s / 1000:.0f}k | {' | '.join(cells)} |")
    return "\n".join(lines)


def build() -> list[Path]:
    plan = settings(STUDY)
    refs = [r for candidate in candidates() for r in arm_refs(f"{STUDY}/{candidate}")]
    fast = arm_refs(plan["baseline"])
    figure = pages.output(HERE / "stable.png")
    plot_runs(
        [rundata.files(find(r)) for r in refs + fast],
        figure,
        hlines=(STABLE_FLOOR, BAR),
        title="Pong: each seed's evaluations (10 episodes, eps 0.01) and training scores",
    )
    findings, notes = pages.sections(STUDY, "findings.md"), pages.sections(STUDY, "notes.md")
    page = pages.write(
        STUDY,
        targets=targets_table("../"),
        comparisons=comparisons_table(),
        two_nets=two_nets_table(refs),
        evaluations=evaluations_table(refs + fast),
        ms=ms_per_step(refs + fast),
        findings=pages.bullets(findings, candidates(), "none yet"),
        falls=findings.get("falls", "no probe yet"),
        notes=pages.bullets(notes, refs, "none yet"),
    )
    return [page, figure]
