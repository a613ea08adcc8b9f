"""The results index: the headline figures, computed from the committed runs, written once into
studies/results.json and studies/results.md, and the README's table between its markers."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from jax_ddqn.config import DEFAULT_PRESET, preset
from studies import figures, pages, plans, rundata
from studies.data_efficient import report as data_efficient
from studies.plans import LAB, ROOT, settings
from studies.stable import report as stable

PROTOCOL = "evaluation returns, 10 episodes, eps 0.01, no sticky actions, up to 30 no-op starts, full games"
README_BLOCK = re.compile(r"(<!-- results:begin[^\n]*-->\n)(.*?)(<!-- results:end -->)", re.S)
PACE_BLOCK = re.compile(r"(<!-- pace:begin[^\n]*-->\n)(.*?)(<!-- pace:end -->)", re.S)
PRETRAINED = ROOT / "pretrained/pong"


def steps_text(entry: dict) -> str:
    """Agent steps and the emulator frames they are (frame skip 4)."""
    steps = entry["agent_steps"]
    return f"{entry.get('agent_steps_note', '')} {steps / 1000:.0f}k ({steps * 4 / 1e6:.1f}M)".strip()


def speed(names: list[str]) -> dict:
    """The runs' median ms per agent step while learning, each with the CPU model it ran on (config.json), or
    nothing where no CPU was recorded: VMs of one model differ, so the figures describe runs, not presets."""
    found = [(n, rundata.learning_ms_per_step(n), rundata.saved_config(n).get("machine", {})) for n in names]
    found = [(n, ms, m) for n, ms, m in found if ms is not None and m.get("cpu_family_model")]
    return dict(
        speed_runs=[n for n, _, _ in found],
        ms_per_agent_step=[round(ms, 1) for _, ms, _ in found],
        cpus=[f"{m['cpu_model']}, family/model {m['cpu_family_model']}" for _, _, m in found],
    )


def speed_text(entry: dict) -> str:
    """The table's speed cell: "17.4 (fast-s0-25-1, AMD EPYC, family/model 25/1)", or that none was recorded."""
    runs = zip(entry["ms_per_agent_step"], entry["speed_runs"], entry["cpus"])
    return "; ".join(f"{ms:.1f} ({name}, {cpu})" for ms, name, cpu in runs) or "not recorded"


def eval_at(name: str, step: float) -> dict:
    return next(e for e in rundata.evaluations(name) if e["env_step"] == step)


def fast_row() -> dict:
    plan = settings("extensions")
    seeds = plan["fast_seeds"]
    steps, minutes = rundata.seed_median_figures(seeds, 18)
    median_seed = next(n for n in seeds if rundata.first_steps_to(n, 18) == steps)
    score = eval_at(median_seed, steps)
    return dict(
        game="Pong",
        preset="fast",
        result=(
            f"first eval >= 18 of the median seed by agent steps ({median_seed}, of {len(seeds)}): "
            f"{score['mean']:.1f} +- {score['std']:.1f}"
        ),
        agent_steps=steps,
        **speed([plan["median_rerun"]]),  # the median seed again, on the CPU model that ran ddqn's seeds
        page="studies/extensions/README.md",
        runs=seeds,
    )


def ddqn_row() -> dict:
    plan = settings("extensions")
    seeds = [*plan["ddqn_seeds"], *plan["tuning_seeds"]]
    firsts = sorted(rundata.first_steps_to(n, 18) for n in seeds)
    reached = [f for f in firsts if np.isfinite(f)]
    lower = firsts[len(firsts) // 2 - 1]
    return dict(
        game="Pong",
        preset="ddqn",
        result=f"first eval >= 18 on {len(reached)} of {len(seeds)} seeds by 300k",
        agent_steps=lower,
        agent_steps_note="median at least",
        **speed([n for n, s in plan["ddqn_on_same_cpu"].items() if s == 300_000]),
        page="studies/extensions/README.md",
        runs=seeds,
    )


def pretrained_row() -> dict:
    result = json.loads((PRETRAINED / "eval.json").read_text())
    step = int(result["checkpoint"].rsplit("_", 1)[1])
    return dict(
        game="Pong",
        preset="shipped agent",
        result=f"{result['mean']:.1f} +- {result['std']:.1f} on fresh seeds",
        agent_steps=step,
        **speed([]),  # tuneJ's summary records no CPU model
        page="pretrained/pong/README.md",
        runs=["tuneJ"],
    )


def breakout_row() -> dict:
    name = "breakout-s0"
    evals = rundata.evaluations(name)
    best = max(evals, key=lambda e: e["mean"])
    total = rundata.progress(name)[1]
    return dict(
        game="Breakout",
        preset="fast, replay 100k",
        result=f"best eval in {total / 1e6:.0f}M steps: {best['mean']:.1f} +- {best['std']:.1f}, one seed",
        agent_steps=best["env_step"],
        **speed([name]),
        page="studies/breakout/README.md",
        runs=[name],
    )


def rows() -> list[dict]:
    return [fast_row(), ddqn_row(), pretrained_row(), breakout_row()]


def table(entries: list[dict], page: Path) -> str:
    """The headline table, its links (reference-style, so rows stay short) relative to `page`, the file it goes
    into."""
    lines = [
        f"Protocol of every row: {PROTOCOL}.",
        "",
        "| game | preset | result | agent steps (frames) | ms per agent step while learning (run, CPU) |",
        "| --- | --- | --- | --- | --- |",
    ]
    links = {}
    for e in entries:
        ref = Path(e["page"]).parent.name
        links[ref] = os.path.relpath(ROOT / e["page"], page.parent)
        lines.append(f"| {e['game']} | [{e['preset']}][{ref}] | {e['result']} | {steps_text(e)} | {speed_text(e)} |")
    return "\n".join([*lines, "", *(f"[{ref}]: {link}" for ref, link in links.items())])


def draw(path: Path) -> None:
    """The front page's picture: evaluation means of the fast and ddqn presets' seeds against agent steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plan = settings("extensions")
    groups = (
        ("fast", plan["fast_seeds"], "tab:blue"),
        ("ddqn", [*plan["ddqn_seeds"], *plan["tuning_seeds"]], "tab:gray"),
    )
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for label, names, color in groups:
        for i, name in enumerate(names):
            evals = [e for e in rundata.evaluations(name) if e["env_step"] <= 300_000]
            steps, means = [e["env_step"] for e in evals], [e["mean"] for e in evals]
            ax.plot(
                steps,
                means,
                "-o",
                ms=2.5,
                lw=1.2,
                color=color,
                alpha=0.8,
                label=f"{label}, {len(names)} seeds" if i == 0 else None,
            )
    for bar in (18, 20):
        ax.axhline(bar, color="black", lw=0.6, ls=":")
    ax.set(xlabel="agent steps", ylabel="evaluation mean (10 episodes, eps 0.01)", ylim=(-21.5, 21.5))
    ax.set_title("Pong: each seed's evaluations, 2-core CPU", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fast_plan() -> dict:
    """The extensions plan, which names `fast`'s runs: what the lines about `python train.py` read, so they stop
    when train.py runs another preset instead of describing the wrong one."""
    if DEFAULT_PRESET != "fast":
        raise ValueError(f"the results index reads fast's runs, but train.py runs {DEFAULT_PRESET!r}: point it there")
    return settings("extensions")


def default_pace() -> str:
    """How long `python train.py` takes, as measured: its preset's median seed rerun on one machine, its ms per
    agent step while learning and its minutes (evaluations included), and the whole run at that pace."""
    plan = fast_plan()
    rerun = plan["median_rerun"]
    steps, total = rundata.progress(rerun)[1], preset(DEFAULT_PRESET).total_env_steps
    minutes = rundata.minutes_to(rerun, steps)
    return (
        f"`python train.py` runs the `{DEFAULT_PRESET}` preset for {total // 1000}k agent steps. Its median seed, "
        f"rerun as {rerun} on an {rundata.machine(rerun)}, learned at {rundata.learning_ms_per_step(rerun):.1f} ms "
        f"per agent step and ran its first {steps // 1000}k agent steps in {minutes:.0f} minutes, evaluations "
        f"included: at that pace the {total // 1000}k take about {minutes * total / steps / 60:.1f} hours there."
    )


def first_18_line() -> str:
    """What a first evaluation >= 18 looks like in train.py's log (loop.log_eval's line): the median seed's."""
    plan = fast_plan()
    steps = rundata.seed_median_figures(plan["fast_seeds"], 18)[0]
    name = next(n for n in plan["fast_seeds"] if rundata.first_steps_to(n, 18) == steps)
    e = eval_at(name, steps)
    line = (
        f"[eval @ {e['env_step']}, {e.get('policy', 'online')} net, eps {e['eps']}, sticky {e['sticky_action_prob']}] "
        f"{e['mean']:.2f} +- {e['std']:.2f} (min {e['min']:.0f}, max {e['max']:.0f})"
    )
    return f"{name}'s first evaluation >= 18, as `python train.py` prints it:\n\n```text\n{line}\n```"


def every_20_by_500k(seeds: list[str]) -> tuple[str, str, bool | None]:
    """The target "every seed >= 20 by 500k" as a row: measured once every seed ran to 500k, else not yet."""
    reached = [rundata.progress(n)[1] for n in seeds]
    target = "every seed >= 20 by 500k"
    if min(reached) < 500_000:
        return target, f"not measured: the seeds ran to {', '.join(f'{s / 1000:.0f}k' for s in reached)}", None
    at_20 = [n for n in seeds if rundata.first_steps_to(n, 20) <= 500_000]
    return target, f"{len(at_20)} of {len(seeds)} seeds", len(at_20) == len(seeds)


def default_targets() -> str:
    """`python train.py`'s preset against the data-efficient targets (studies/data_efficient/page.md): each
    target, what the preset's three seeds measured, and whether that meets it."""
    plan = fast_plan()
    seeds, rerun = plan["fast_seeds"], plan["median_rerun"]
    firsts = [rundata.first_steps_to(n, 18) for n in seeds]
    median_18 = sorted(firsts)[len(firsts) // 2]
    by_300k = {n: [e for e in rundata.evaluations(n) if e["env_step"] <= 300_000] for n in seeds}
    at_20 = [n for n in seeds if rundata.first_steps_to(n, 20) <= 300_000]
    best = ", ".join(f"{max(e['mean'] for e in by_300k[n]):.1f}" for n in seeds)
    lows = {n: rundata.lowest_after_first(n, 18) for n in seeds}
    held = [n for n, low in lows.items() if low is not None and low["mean"] >= data_efficient.STABLE_FLOOR]
    hit = rundata.first_at(rundata.evaluations(rerun), 18)
    minutes = hit["wall_s"] / 60 if hit else float("inf")
    rows = [
        (
            "a first evaluation >= 18 within 100k agent steps (median of 3 seeds)",
            f"{median_18 / 1000:.0f}k ({', '.join(f'{f / 1000:.0f}k' for f in firsts)})",
            median_18 <= 100_000,
        ),
        (
            ">= 20 within 300k (median of 3 seeds)",
            f"{len(at_20)} of 3 seeds by 300k (best evaluations {best})",
            len(at_20) >= 2,
        ),
        every_20_by_500k(seeds),
        (
            f"no evaluation below {data_efficient.STABLE_FLOOR} after a seed's first >= 18",
            f"{len(held)} of 3 seeds; lowest after it: "
            + "; ".join(f"{n} {data_efficient.low_text(low) or 'none after'}" for n, low in lows.items()),
            len(held) == len(seeds),
        ),
        (
            "18 within 20 minutes on the machine measured, evaluations included",
            f"{minutes:.0f} min, the median seed again on {rundata.machine(rerun)} ({rerun})",
            minutes <= 20,
        ),
    ]
    lines = ["| target | `fast`, seeds " + ", ".join(seeds) + " | met |", "| --- | --- | --- |"]
    verdict = {True: "yes", False: "**no**", None: "-"}
    lines += [f"| {target} | {figure} | {verdict[met]} |" for target, figure, met in rows]
    return "\n".join(lines)


def soonest_screened() -> str:
    """What the soonest three-seed recipe of the data-efficient study costs beside `fast`: updates per agent step,
    and how far its seeds ran."""
    medians = []
    for recipe, refs in data_efficient.seeded_recipes().items():
        if len(refs) >= 3 and (figures := rundata.seed_median_figures(refs, 18)) and np.isfinite(figures[0]):
            medians.append((figures[0], recipe, refs))
    steps, recipe, refs = min(medians)
    if recipe == "fast":
        return "No recipe screened on three seeds reached 18 sooner than `fast`."
    updates = rundata.saved_config(refs[0])["config"]["updates_per_env_step"]
    ran = ", ".join(f"{rundata.progress(r)[1] / 1000:.0f}k" for r in refs)
    return (
        f"The soonest such recipe by its online net, {recipe}, makes {updates} gradient "
        f"update{'s' * (updates > 1)} per agent step (`fast`: 1), and its seeds ran to {ran}."
    )


def build() -> list[Path]:
    entries = rows()
    pages.output(LAB / "results.json").write_text(json.dumps({"protocol": PROTOCOL, "rows": entries}, indent=1) + "\n")
    page = LAB / "results.md"
    protocols = figures.protocols_table(f"{PRETRAINED.relative_to(ROOT)}/eval-protocols.json")
    fields = dict(
        headline=table(entries, page),
        protocols=protocols,
        pace=default_pace(),
        targets=default_targets(),
        screened=data_efficient.target_text(data_efficient.seeded_recipes()),
        soonest=soonest_screened(),
        stable_targets=stable.targets_table(""),
    )
    for study in plans.studies():
        fields[f"{study}_status"] = (
            ", ".join(
                f"{n} {rundata.progress(n)[0]}"
                for n in settings(study)["runs"]
                if rundata.progress(n)[0] not in ("done", "stopped")
            )
            or "none"
        )
    template = (LAB / "results-page.md").read_text()
    pages.output(page).write_text(
        pages.GENERATED.format(sources="studies/results-page.md, studies/index.py and the runs")
        + template.format(**fields)
    )
    readme = ROOT / "README.md"
    text = readme.read_text()
    for block, what in ((README_BLOCK, "results"), (PACE_BLOCK, "pace")):
        if not block.search(text):
            raise ValueError(f"README.md has no {what}:begin / {what}:end markers")
    text = README_BLOCK.sub(lambda m: m.group(1) + table(entries, ROOT / "README.md") + "\n" + m.group(3), text)
    text = PACE_BLOCK.sub(lambda m: f"{m.group(1)}{default_pace()} {first_18_line()}\n{m.group(3)}", text)
    pages.output(readme).write_text(text)
    draw(pages.output(LAB / "pong.png"))
    return [pages.output(p) for p in (LAB / "results.json", page, readme, LAB / "pong.png")]
