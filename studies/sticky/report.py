"""The sticky-actions page: each run under both its protocols, beside the same seed trained without them, and the
page's bars (plan.toml's target and moonshot) against every evaluation under their protocols."""

from __future__ import annotations

import json
from pathlib import Path

from jax_ddqn.plot import plot_runs
from studies import pages, rundata
from studies.plans import LAB, ROOT, RunPlan, runs, settings

STUDY = "sticky"
HERE = LAB / STUDY
KINDS = ("eval", "eval2")


def probes(planned: dict[str, RunPlan]) -> list[tuple[dict, str]]:
    """(evaluation, who) for every protocol of each committed probe (probes/*.json: `python -m jax_ddqn.evaluate
    CKPT --protocols --json-out ...` of a run's checkpoint), its agent steps read from the probe, `who` naming the
    run whose directory (committed or live) holds the checkpoint, the net and the episodes."""
    found = []
    for path in sorted((HERE / "probes").glob("*.json")):
        probe = json.loads(path.read_text())
        ckpt = (ROOT / probe["checkpoint"]).resolve()
        owner = [n for n, plan in planned.items() if plan.archive in ckpt.parents or plan.live in ckpt.parents]
        if len(owner) != 1:
            raise ValueError(f"{path}: its checkpoint {probe['checkpoint']} must lie in one planned run's directory")
        if "env_steps" not in probe:
            raise ValueError(f"{path} names no env_steps (evaluate.py older than its provenance): probe it again")
        found += [
            (dict(p, env_step=probe["env_steps"]), f"{owner[0]}'s {probe['policy']} net, {p['episodes']} episodes")
            for p in probe["protocols"]
        ]
    return found


def under(names: list[str], protocol: dict, probed: list[tuple[dict, str]]) -> list[tuple[dict, str]]:
    """(evaluation, who) for every evaluation of `names`, either kind, and every probe under `protocol`'s eps and
    sticky actions."""
    evaluations = [(e, name) for name in names for kind in KINDS for e in rundata.evaluations(name, kind)]
    return [
        (e, who)
        for e, who in evaluations + probed
        if (e["eps"], e["sticky_action_prob"]) == (protocol["eps"], protocol["sticky_action_prob"])
    ]


def bar_text(names: list[str], protocol: dict, probed: list[tuple[dict, str]]) -> str:
    """Where the runs and probes stand against one bar: the soonest evaluation at or above it, else the best."""
    where = f"eps {protocol['eps']:g}, sticky p = {protocol['sticky_action_prob']:g}"
    hits = under(names, protocol, probed)
    if not hits:
        return f"no run is evaluated at {where} yet"
    reached = sorted((e["env_step"], name) for e, name in hits if e["mean"] >= protocol["bar"])
    if reached:
        steps, name = reached[0]
        late = "" if steps <= protocol.get("within", steps) else f", later than {protocol['within'] // 1000}k"
        return f"first reached at {steps // 1000}k agent steps ({name}, {where}){late}"
    best, name = max(hits, key=lambda hit: hit[0]["mean"])
    return f"not reached; the best at {where} is {best['mean']:.1f} ({name} at {best['env_step'] // 1000}k)"


def row(name: str, plan) -> str:
    state, reached = rundata.progress(name)
    cells = [name, f"`{' '.join(plan.flags)}`", f"{state} ({reached:,} steps)"]
    for kind in KINDS:
        cells += [rundata.protocol_text(name, kind), rundata.first_at_text(rundata.evaluations(name, kind), 18)]
    plain = rundata.evaluations(plan.compare_with)
    cells += [
        f"{rundata.first_at_text(plain, 18)} ({plan.compare_with})",
        rundata.ms_text(rundata.learning_ms_per_step(name)),
        rundata.machine_and_commit(name),
    ]
    return f"| {' | '.join(cells)} |"


def eval_rows(name: str) -> list[str]:
    second = {e["env_step"]: f"{e['mean']:.1f} +- {e['std']:.1f}" for e in rundata.evaluations(name, "eval2")}
    return [
        f"| {name} | {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.0f} | {e['mean']:.1f} +- {e['std']:.1f} | "
        f"{second.get(e['env_step'], '-')} |"
        for e in rundata.evaluations(name)
    ]


def build() -> list[Path]:
    plan, planned = settings(STUDY), runs(STUDY)
    started = [n for n in planned if rundata.progress(n)[0] != "not started"]
    target, moonshot, probed = plan["target"], plan["moonshot"], probes(planned)
    headline = (
        f"**Target, >= {target['bar']} within {target['within'] // 1000}k agent steps: "
        f"{bar_text(started, target, probed)}. Moonshot, >= {moonshot['bar']}: {bar_text(started, moonshot, probed)}.**"
    )
    plot_runs(
        [rundata.files(planned[n]) for n in started],
        pages.output(HERE / "sticky.png"),
        hlines=(18,),
        title="Pong trained with sticky actions (p = 0.25): each run's two evaluations (protocols on the page)",
    )
    findings = pages.sections(STUDY, "findings.md")
    page = pages.write(
        STUDY,
        headline=headline,
        limits=findings.get("limits", "not yet read"),
        rows="\n".join(row(n, planned[n]) for n in started),
        evals="\n".join(line for n in started for line in eval_rows(n)),
        findings=pages.bullets(findings, started, "- none yet"),
        notes=pages.bullets(pages.sections(STUDY, "notes.md"), started, "- none"),
    )
    return [page, pages.output(HERE / "sticky.png")]
