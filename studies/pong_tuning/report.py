"""The Pong tuning history's page: every recipe tried for the `default` preset (today's `ddqn`), in the order
tried, from the runs' summaries (runs/NAME/summary.json); its seeds against the targets; the minute-30 shortfall."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from jax_ddqn.config import Config
from studies import pages, rundata
from studies.plans import ROOT, runs, settings

STUDY = "pong_tuning"
DEFAULTS = {f.name: f.default for f in dataclasses.fields(Config)}


def pairs(flags: list[str]) -> dict[str, str]:
    """`--flag value` pairs as flag -> value (every flag these runs use takes one value)."""
    return dict(zip(flags[::2], flags[1::2]))


def is_default(flag: str, value: str) -> bool:
    """Whether `--flag value` is today's `ddqn` preset's own value (the Config field defaults)."""
    field = flag.removeprefix("--").replace("-", "_")
    default = DEFAULTS.get(field, dataclasses.MISSING)
    if default is dataclasses.MISSING or default is None:
        return False
    try:
        return type(default)(value) == default
    except ValueError:
        return False


def day_of(plan: dict, name: str) -> dict:
    return next(day for day in plan["days"] if name in day["runs"])


def command_today(plan: dict, name: str) -> str:
    """train.py's command for the run on today's code: its day's default rebuilt, its own flags after."""
    run = runs(STUDY)[name]
    own = pairs(list(run.flags))
    if "--preset" in own:  # its own preset, not the default of its day
        flags = own
    else:  # the day's default is today's `ddqn` with the day's flags
        flags = {**pairs(day_of(plan, name)["today"]), **own}
        flags = {"--preset": "ddqn", **{f: v for f, v in flags.items() if f == "--seed" or not is_default(f, v)}}
    args = " ".join(f"{f} {v}" for f, v in flags.items())
    return f"python train.py {args} --total-steps {run.total_steps} --run-dir runs/{name}"


def files_cell(name: str) -> str:
    links = [f"[curve](runs/{name}/curve.png)"]
    if (runs(STUDY)[name].archive / "diagnose.json").exists():
        links.append(f"[diagnosis](runs/{name}/diagnose.json)")
    return ", ".join(links)


def row(name: str) -> str:
    run, evals = runs(STUDY)[name], rundata.evaluations(name)
    reached = rundata.progress(name)[1]
    return (
        f"| {name} | {run.label} | `{' '.join(run.flags)}` | {reached:,} | {run.ended} | "
        f"{rundata.best_eval_text(evals)} | {rundata.first_at_text(evals, 18)} | {rundata.first_at_text(evals, 20)} | "
        f"{rundata.machine_and_commit(name)} | {files_cell(name)} |"
    )


def days_table(plan: dict) -> str:
    lines = ["| runs | commits | the `default` preset of the day | flags that rebuild it on today's `ddqn` |"]
    lines.append("| --- | --- | --- | --- |")
    for day in plan["days"]:
        today = f"`{' '.join(day['today'])}`" if day["today"] else "none"
        lines.append(f"| {', '.join(day['runs'])} | {day['commits']} | {day['default']} | {today} |")
    return "\n".join(lines)


def seeds_table(refs: list[str]) -> str:
    lines = ["| run | first eval >= 18: agent steps (minutes) | first eval >= 20 | best eval (at) | last eval at |"]
    lines.append("| --- | --- | --- | --- | --- |")
    for name in refs:
        evals = rundata.evaluations(name)
        lines.append(
            f"| {name} | {rundata.first_at_text(evals, 18)} | {rundata.first_at_text(evals, 20)} | "
            f"{rundata.best_eval_text(evals)} | {evals[-1]['env_step'] / 1000:.0f}k |"
        )
    lines.append(f"| median of {len(refs)} | {rundata.seed_median(refs, 18)} | {rundata.seed_median(refs, 20)} | | |")
    return "\n".join(lines)


def at_minute(refs: list[str], minutes: float) -> str:
    """Per seed: the evaluations either side of the target minute and how far the first >= 18 came after it."""
    lines = [
        f"| run | last eval before minute {minutes:.0f}: mean at agent steps (minute) | first eval after it | "
        f"first eval >= 18: agent steps (minute) | minutes past {minutes:.0f} to the first >= 18 | "
        "agent steps from the last eval before it to the first >= 18 |"
    ]
    lines.append("| --- | --- | --- | --- | --- | --- |")
    for name in refs:
        evals = rundata.evaluations(name)
        before = [e for e in evals if e["wall_s"] / 60 < minutes][-1]
        after = next(e for e in evals if e["wall_s"] / 60 >= minutes)
        hit = rundata.first_at(evals, 18)

        def cell(e):
            return f"{e['mean']:.1f} at {e['env_step'] / 1000:.0f}k ({e['wall_s'] / 60:.1f})"

        short = f"{hit['wall_s'] / 60 - minutes:.1f}" if hit else "-"
        gap = f"{(hit['env_step'] - before['env_step']) / 1000:.0f}k" if hit else "-"
        lines.append(
            f"| {name} | {cell(before)} | {cell(after)} | {cell(hit) if hit else 'not reached'} | {short} | {gap} |"
        )
    return "\n".join(lines)


def never_left(names: list[str], below: float) -> str:
    """The runs whose best evaluation stayed below `below`, by name."""
    stuck = [n for n in names if max(e["mean"] for e in rundata.evaluations(n)) < below]
    return f"{len(stuck)} runs never evaluated as high as {below:g}: {', '.join(stuck)}"


def diagnoses(names: list[str]) -> str:
    lines = [
        "| run | checkpoint (agent steps) | episode (eps 0.05): score, length | corr(max Q, return-to-go) | "
        "mean max Q | mean return-to-go | mean action gap |"
    ]
    lines.append("| --- | --- | --- | --- | --- | --- | --- |")
    for name in names:
        path = runs(STUDY)[name].archive / "diagnose.json"
        if path.exists():
            d = json.loads(path.read_text())
            step = int(d["checkpoint"].rsplit("_", 1)[-1])
            lines.append(
                f"| {name} | {step:,} | {d['score']:g}, {d['length']} | {d['corr_max_q_vs_return']:.2f} | "
                f"{d['mean_max_q']:.2f} | {d['mean_return_to_go']:.2f} | {d['mean_action_gap']:.4f} |"
            )
    return "\n".join(lines)


def loop_ab(path: str) -> str:
    ab = json.loads((ROOT / path).read_text())
    lines = [
        "| leg | loop | learning agent steps/s (median of its log records, the first dropped) |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {i} | {leg['loop']} | {leg['steps_per_s']:.1f} |" for i, leg in enumerate(ab["legs"], 1)]
    med = ab["median_steps_per_s"]
    return "\n".join(lines) + (
        f"\n\ncompiled / host: **{ab['compiled_over_host']:.2f}x** (medians {med['compiled']:.1f} against "
        f"{med['host']:.1f}), each leg resumed at {ab['legs'][0]['resumed_at'] / 1000:.0f}k and learning for "
        f"{ab['legs'][0]['learning_steps'] / 1000:.0f}k agent steps ([{Path(path).name}](../../{path}), "
        f"`git_commit` {ab['git_commit'][:7]})."
    )


def evaluation_tables(names: list[str]) -> str:
    out = []
    for name in names:
        rows = [
            f"| {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.1f} | {e['mean']:.1f} +- {e['std']:.1f} |"
            for e in rundata.evaluations(name)
        ]
        head = "| agent steps | training minutes | eval mean +- std |\n| --- | --- | --- |"
        out.append(f"<details><summary>{name}</summary>\n\n{head}\n" + "\n".join(rows) + "\n\n</details>")
    return "\n\n".join(out)


def versions(names: list[str]) -> str:
    seen = {json.dumps(rundata.saved_config(n)["versions"]) for n in names}
    return "; ".join(", ".join(f"{k} {v}" for k, v in json.loads(s).items()) for s in sorted(seen))


def build() -> list[Path]:
    plan, planned = settings(STUDY), runs(STUDY)
    names = list(planned)
    notes, findings = pages.sections(STUDY, "notes.md"), pages.sections(STUDY, "findings.md")
    nature = [n for n in names if n in plan["days"][0]["runs"] and n != "tuneG"] + ["seed"]
    page = pages.write(
        STUDY,
        summary=findings.get("summary", ""),
        days=days_table(plan),
        rows="\n".join(row(n) for n in names),
        never_left=never_left([n for n in names if n in nature], -19),
        versions=versions(names),
        commands="\n".join(command_today(plan, n) for n in names),
        ddqn_seeds=seeds_table(plan["ddqn_seeds"]),
        lr1e4_seeds=seeds_table(plan["lr1e4_seeds"]),
        slim_seeds=seeds_table(plan["slim_seeds"]),
        minute=str(plan["target_minutes"]),
        default_at_minute=at_minute(plan["ddqn_seeds"], plan["target_minutes"]),
        lr1e4_at_minute=at_minute(plan["lr1e4_seeds"], plan["target_minutes"]),
        diagnoses=diagnoses(names),
        loop_ab=loop_ab(plan["loop_ab"]),
        findings=pages.bullets(findings, names, "- none"),
        notes=pages.bullets(notes, names, "- none"),
        evaluations=evaluation_tables(names),
    )
    return [page]
