"""The extensions page: each extension alone and the preset candidates against the `ddqn` preset, and the
`fast` preset's targets, from whatever has run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jax_ddqn.config import present_name
from jax_ddqn.machine import describe
from studies import pages, rundata
from studies.plans import LAB, ROOT, RunPlan, runs, settings

STUDY = "extensions"
HERE = LAB / STUDY


def rows(planned: dict[str, RunPlan]) -> list[str]:
    """A row for each started run."""
    return [
        pages.milestone_row(run.label, " ".join(run.flags), name)
        for name, run in planned.items()
        if rundata.progress(name)[0] != "not started"
    ]


def preset_costs(plan: dict) -> str:
    """One bullet per machine measured: the two presets' ms per agent step side by side, round by round."""
    lines = []
    for path in plan["preset_ab"]:
        ab = json.loads((ROOT / path).read_text())
        ms_of = {(g["round"], present_name(g["preset"])): 1000 / g["steps_per_s"] for g in ab["legs"]}
        per_round = sorted(ms_of[r, "fast"] / ms_of[r, "ddqn"] for r in {g["round"] for g in ab["legs"]})
        ms = {present_name(name): v for name, v in ab["ms_per_agent_step"].items()}
        lines.append(
            f"- `{ab['command']}`, {ab['date']}, commit {ab['git_commit'][:7]}, {describe(ab['machine'])}: `ddqn` "
            f"{ms['ddqn']:.2f} ms, `fast` {ms['fast']:.2f} ms ({ab['ratio']:.2f}x; {per_round[0]:.2f}-"
            f"{per_round[-1]:.2f}x round by round), over {ab['legs'][0]['learning_steps'] // 1000}k learning steps "
            f"([{Path(path).name}](../../{path}))"
        )
    return "\n".join(lines)


def evaluations_match(name: str, first: str) -> str:
    """Whether the rerun's evaluations equal the first run's, to the last bit, where both have one."""

    def evals(run):
        return [(r["env_step"], r["mean"], r.get("q_taken_mean")) for r in rundata.evaluations(run)]

    own, theirs = evals(name), evals(first)
    differs = next((i for i, (a, b) in enumerate(zip(own, theirs)) if a != b), None)
    if differs is None:
        return f"yes, all {len(own)}" if own else "-"
    step, mine, other = own[differs][0], own[differs][1], theirs[differs][1]
    return f"no: at {step / 1000:.0f}k {mine:.1f} against {other:.1f}, so it is another sample of the preset"


def same_cpu(plan: dict, planned: dict[str, RunPlan]) -> tuple[dict[str, str], str]:
    """The page's fields on the wall-clock target measured on one CPU model, and the headline's clause."""
    reruns = {name: run for name, run in planned.items() if run.rerun_of}
    table = []
    for name, run in reruns.items():
        state, reached = rundata.progress(name)
        machine = rundata.machine(name) if state != "not started" else "-"
        table.append(
            f"| {run.rerun_of.removeprefix('fast-s')} | "
            f"{rundata.first_at_text(rundata.evaluations(run.rerun_of), 18)} | "
            f"{state} ({reached:,} steps) | {rundata.first_at_text(rundata.evaluations(name), 18)} | "
            f"{evaluations_match(name, run.rerun_of)} | {machine} |"
        )
    bounds = {name: rundata.minutes_to(name, steps) for name, steps in plan["ddqn_on_same_cpu"].items()}
    lower = sorted(bounds.values())[len(bounds) // 2]
    all_seeds = rundata.seed_median_figures(list(reruns), 18)
    median_seed = rundata.first_at(rundata.evaluations(plan["median_rerun"]), 18)
    fast = rundata.seed_median(list(reruns), 18)
    if all_seeds is not None and np.isfinite(all_seeds[1]):
        minutes, which = all_seeds[1], "median"
    elif median_seed is not None:
        minutes, which = median_seed["wall_s"] / 60, "median seed's"
        others = ", ".join(r.rerun_of.removeprefix("fast-s") for n, r in reruns.items() if n != plan["median_rerun"])
        seed = reruns[plan["median_rerun"]].rerun_of.removeprefix("fast-s")
        fast = (
            f"not measured (seeds {others} not rerun to their first evaluation >= 18); seed {seed}, the median "
            f"seed of the three in agent steps, took {minutes:.1f} min to its own there"
        )
    else:
        minutes, which = None, "median"
    if minutes is None:
        verdict, headline = "Not known yet.", "half `ddqn`'s minutes not yet measured on one CPU model"
    else:
        within = minutes <= lower / 2
        verdict = f"`fast`'s {which} minutes are {minutes / lower:.2f} of `ddqn`'s lower bound: " + (
            "within the target of half, measured on one CPU model."
            if within
            else "over the target of half as far as this bound can tell (`ddqn`'s true minutes to 18 are longer)."
        )
        headline = (
            f"half `ddqn`'s minutes {'met' if within else 'not shown'} on one CPU model: the {which} "
            f"{minutes:.0f} min against `ddqn`'s more than {lower:.0f} there"
        )
    spent = ", ".join(f"{n} {bounds[n]:.1f} min to {s / 1000:.0f}k" for n, s in plan["ddqn_on_same_cpu"].items())
    fields = dict(
        same_cpu=plan["same_cpu"],
        first_on=rundata.machines([r.rerun_of for r in reruns.values()]),
        same_cpu_rows="\n".join(table),
        same_cpu_fast=fast,
        spent=spent,
        lower=lower,
        half=lower / 2,
        same_cpu_verdict=verdict,
    )
    return fields, headline


def draw(names: list[str], picture: str, title: str, baseline: str, ddqn_now: str) -> None:
    from jax_ddqn.plot import plot_runs

    evals = [e for e in rundata.evaluations(baseline) if e["env_step"] <= 300_000]
    reference = [(f"ddqn ({baseline})", [e["env_step"] for e in evals], [e["mean"] for e in evals])]
    plot_runs(
        [rundata.files(rundata.find(n)) for n in [ddqn_now, *names]],
        pages.output(HERE / picture),
        hlines=(18, 20),
        references=reference,
        title=f"Pong from the ddqn preset: {title} (seed in each name)",
    )


def build() -> list[Path]:
    plan, planned = settings(STUDY), runs(STUDY)
    started = [n for n in planned if rundata.progress(n)[0] != "not started"]
    singles = {n: r for n, r in planned.items() if r.role == "extension"}
    candidates = {n: r for n, r in planned.items() if r.role == "candidate"}
    base, now = plan["tuning_baseline"], plan["ddqn_now"]
    draw([n for n in singles if n in started], "extensions.png", "each extension alone", base, now)
    draw([n for n in candidates if n in started], "candidates.png", "the preset candidates", base, now)
    fast, ddqn, tuning = plan["fast_seeds"], plan["ddqn_seeds"], plan["tuning_seeds"]
    fast_18, fast_20 = rundata.seed_median(fast, 18), rundata.seed_median(fast, 20)
    fast_on, ddqn_on = rundata.machines(fast), rundata.machines(ddqn)
    same_machine = (
        "the same CPU model, so the minutes compare."
        if fast_on == ddqn_on
        else "different CPU models, so their minutes do not compare; the median seed ran again on `ddqn`'s "
        "CPU model (below)."
    )
    six = sorted(rundata.first_steps_to(n, 18) for n in [*ddqn, *tuning])
    same_cpu_fields, same_cpu_headline = same_cpu(plan, planned)
    if all(rundata.progress(n)[0] == "done" for n in [*singles, *candidates]):
        headline = (
            f"**Done: each extension alone on seed 0 and every preset candidate, to 300k agent steps. One seed per "
            f"extension is a lead, not a verdict. The preset is `fast` in `config.py` (n-step 3, epsilon over 50k), "
            f"3 seeds; against the targets, medians of 3 seeds: a first evaluation >= 18 at {fast_18} (target "
            f"150k), >= 20 {fast_20} (target 300k), and {same_cpu_headline}.**"
        )
    else:
        headline = "**In progress: not every planned run has finished (status below). Not yet a result.**"
    findings = pages.sections(STUDY, "findings.md")
    tuned = pages.milestone_row(f"none (`ddqn`, run {base})", "--preset ddqn --seed 0", base)
    page = pages.write(
        STUDY,
        headline=headline,
        rows="\n".join(
            [
                tuned,
                pages.milestone_row(f"none (`ddqn`, run {now})", "--preset ddqn --target double --seed 0", now),
                *rows(singles),
            ]
        ),
        baseline=base,
        ddqn_now=now,
        findings=pages.bullets(findings, started, "- no run has finished yet"),
        candidate_rows="\n".join(rows(candidates)),
        fast_18=fast_18,
        fast_20=fast_20,
        ddqn_names=", ".join(ddqn),
        ddqn_18=rundata.seed_median(ddqn, 18),
        fast_on=fast_on,
        ddqn_on=ddqn_on,
        same_machine=same_machine,
        tuning_names=", ".join(tuning),
        ddqn_reached=", ".join(f"{s / 1000:.0f}k" for s in six if np.isfinite(s)),
        ddqn_missed=str(sum(not np.isfinite(s) for s in six)),
        ddqn_lower=f"{six[len(six) // 2 - 1] / 1000:.0f}",
        preset_costs=preset_costs(plan),
        notes=pages.bullets(pages.sections(STUDY, "notes.md"), started, "- none"),
        **same_cpu_fields,
    )
    return [page, pages.output(HERE / "extensions.png"), pages.output(HERE / "candidates.png")]
