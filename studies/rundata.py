"""What a planned run's files say: its records, evaluations, state, machine and speed, and the table cells built
from them. A run is read from its live directory while that exists, else from its committed copy; a run of the
tuning history, older than metrics.jsonl in the archive, from its summary.json."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np

from jax_ddqn.machine import describe
from studies.plans import RunPlan, find

KEPT_FILES = ("config.json", "metrics.jsonl")  # what `archive` commits of a run
SUMMARY = "summary.json"  # the tuning history's record of a run (benchmarks/pong_solve.py wrote it)


# Whether a run is read from its live directory while that exists (a page shows a run as it trains), or from its
# committed copy only (`lab.py report --committed`, and the page test: what a clean clone regenerates).
READ_LIVE = True


def files(run: RunPlan) -> Path:
    """The run's own directory while it exists (and READ_LIVE), else its committed copy."""
    return run.live if READ_LIVE and (run.live / "metrics.jsonl").exists() else run.archive


@cache
def _records(path: Path, stamp: float) -> tuple[dict, ...]:
    return tuple(json.loads(line) for line in path.read_text().splitlines())


def records(ref: str) -> list[dict]:
    """The run's metrics.jsonl records; for a summary-only run, its evaluations as eval records."""
    run = find(ref)
    path = files(run) / "metrics.jsonl"
    if path.exists():
        return list(_records(path, path.stat().st_mtime))
    summary = files(run) / SUMMARY
    if summary.exists():
        return [{"kind": "eval", **e} for e in json.loads(summary.read_text())["evals"]]
    return []


def evaluations(ref: str, kind: str = "eval") -> list[dict]:
    """The run's evaluations under its main protocol ("eval") or its second one ("eval2")."""
    return [r for r in records(ref) if r["kind"] == kind]


def saved_config(ref: str) -> dict:
    """The run's config.json (its config, commit and machine), or its summary's."""
    folder = files(find(ref))
    path = folder / "config.json"
    return json.loads((path if path.exists() else folder / SUMMARY).read_text())


def progress(ref: str) -> tuple[str, int]:
    """(done | partial | stopped | not started, agent steps reached); stopped = ended short, and planned so."""
    run, rs = find(ref), records(ref)
    if not rs:
        return "not started", 0
    if any(r["kind"] == "end" and r["env_step"] >= run.total_steps for r in rs):
        return "done", run.total_steps
    reached = max(r["env_step"] for r in rs)
    summary = files(run) / SUMMARY
    if summary.exists() and not (files(run) / "metrics.jsonl").exists():
        reached = json.loads(summary.read_text()).get("last_env_step", reached)
    return ("stopped" if run.ended else "partial"), reached


def machine(ref: str) -> str:
    """The CPU the run's last leg ran on (its config.json)."""
    info = saved_config(ref)
    return describe(info.get("machine", {}), info.get("cpus"))


def machine_and_commit(ref: str) -> str:
    """The machine and commit of the run's last leg, after any earlier legs on another CPU."""
    info, run = saved_config(ref), find(ref)
    last = f"{machine(ref)}, commit {(info.get('git_commit') or '?')[:7]}"
    return f"{run.earlier_legs}; then {last}" if run.earlier_legs else last


def machines(refs: list[str]) -> str:
    """The CPU model(s) the started runs of `refs` ran on, for a line that says whether their minutes compare."""
    seen = sorted({machine(ref) for ref in refs if progress(ref)[0] != "not started"})
    return " and ".join(seen) or "no machine yet"


def protocol_text(ref: str, kind: str = "eval") -> str:
    """The protocol of the run's evaluations of `kind` (eps, sticky actions, the net played), as a table cell:
    "eps 0.05, sticky p = 0.25" (", averaged net" where it played the average); "-" if it has none."""

    def text(eps: float, sticky: float, net: str) -> str:
        played = ", averaged net" if net == "averaged" else ""
        return f"eps {eps:g}, {f'sticky p = {sticky:g}' if sticky else 'no sticky actions'}{played}"

    seen = {(e["eps"], e["sticky_action_prob"], e.get("policy", "online")) for e in evaluations(ref, kind)}
    return "; ".join(text(*protocol) for protocol in sorted(seen)) or "-"  # one a run, unless a resume changed it


def _games(e: dict) -> tuple:
    """What fixes an evaluation's games: its step, eps, sticky actions and seed."""
    return e["env_step"], e["eps"], e["sticky_action_prob"], e["seed"]


def averaged_at_main_protocol(ref: str) -> bool:
    """Whether each of the run's second evaluations plays the averaged net (config second_eval_policy) on the games
    of the first one at its step (the same eps, sticky actions and seed) while the first plays the online net: one
    learner's two nets on the same games, so that eval2 is the recipe "this run's, with the average played"."""
    return other_net_on_same_games(ref) and all(e.get("policy") == "averaged" for e in evaluations(ref, "eval2"))


def other_net_on_same_games(ref: str) -> bool:
    """Whether each of the run's second evaluations played the games of its first one at that step with the other
    net (online against averaged): one training, its two nets judged on the same games."""
    played = {_games(e): e.get("policy", "online") for e in evaluations(ref)}
    second = [(_games(e), e.get("policy", "online")) for e in evaluations(ref, "eval2")]
    return bool(second) and all(games in played and played[games] != net for games, net in second)


def first_at(evals: list[dict], bar: float) -> dict | None:
    return next((e for e in evals if e["mean"] >= bar), None)


def lowest_after_first(ref: str, bar: float, kind: str = "eval") -> dict | None:
    """The lowest evaluation record (of `kind`) after the run's first >= bar; None if none came after."""
    evals = evaluations(ref, kind)
    hit = first_at(evals, bar)
    later = [e for e in evals if hit is not None and e["env_step"] > hit["env_step"]]
    return min(later, key=lambda e: e["mean"]) if later else None


def first_steps_to(ref: str, bar: float, kind: str = "eval") -> float:
    """Agent steps to the run's first evaluation (of `kind`, as `evaluations`) >= bar; inf if it never got there."""
    hit = first_at(evaluations(ref, kind), bar)
    return np.inf if hit is None else hit["env_step"]


def learning_ms_per_step(ref: str, after: int | None = None) -> float | None:
    """Median ms per agent step over the run's logging windows that updated (evaluations excluded), from agent
    step `after` on; by default from 5k steps past the warm-up, once learning runs at full pace."""
    if after is None:
        after = saved_config(ref)["config"]["warmup_env_steps"] + 5_000
    sps = [
        r["steps_per_s"] for r in records(ref) if r["kind"] == "train" and r["updates"] > 0 and r["env_step"] > after
    ]
    return 1000 / float(np.median(sps)) if sps else None


def training_returns(ref: str, every: int) -> list[tuple[int, float, int]]:
    """(bucket start, mean training return, episodes) for each `every` agent steps that ended an episode."""
    scores: dict[int, list[float]] = {}
    for r in records(ref):
        if r["kind"] == "episode":
            scores.setdefault(r["env_step"] // every * every, []).append(r["score"])
    return [(start, float(np.mean(s)), len(s)) for start, s in sorted(scores.items())]


def minutes_to(ref: str, steps: int) -> float:
    """The run's training wall-clock (evaluations included) at its last record at or before agent step `steps`."""
    return max(r["wall_s"] for r in records(ref) if "wall_s" in r and r["env_step"] <= steps) / 60


def returns_text(ref: str, every: int, after: int) -> str:
    """What `lab.py returns` prints: the training-return averages and the learning speed after `after`."""
    lines = [f"{ref}: training returns (episode scores, as trained) per {every:,} agent steps"]
    lines += [f"  {start:>9,}  {mean:6.1f}  ({n} episodes)" for start, mean, n in training_returns(ref, every)]
    ms = learning_ms_per_step(ref, after)
    speed = "-" if ms is None else f"{ms:.1f}"
    lines.append(f"  ms per agent step (median over learning windows after {after:,}): {speed}")
    return "\n".join(lines)


# Table cells.


def first_at_text(evals: list[dict], bar: float) -> str:
    """The first evaluation >= bar as agent steps (minutes), or that none got there."""
    e = first_at(evals, bar)
    return "not reached" if e is None else f"{e['env_step'] / 1000:.0f}k ({e['wall_s'] / 60:.0f} min)"


def best_eval_text(evals: list[dict]) -> str:
    """The best evaluation mean and where it came."""
    best = max(evals, key=lambda e: e["mean"], default=None)
    return "-" if best is None else f"{best['mean']:.1f} at {best['env_step'] / 1000:.0f}k"


def ms_text(ms: float | None) -> str:
    return "-" if ms is None else f"{ms:.1f}"


def seed_median_figures(refs: list[str], bar: float, kind: str = "eval") -> tuple[float, float] | None:
    """(agent steps, minutes) of the median over seeds of the first evaluation (of `kind`) >= bar, each a median of
    the seeds' own figures; inf where the median seed never got there, None while a seed still running could move
    it. A seed that never got there counts as later than any that did; one still running that has not got there
    yet can only get there later than where it is now."""

    def median(firsts):
        return tuple(sorted(f[i] for f in firsts)[len(firsts) // 2] for i in (0, 1))

    known, soonest = [], []
    for ref in refs:
        rs, (state, steps_now) = records(ref), progress(ref)
        hit = first_at(evaluations(ref, kind), bar)
        if hit is not None:
            known.append((hit["env_step"], hit["wall_s"] / 60))
        elif state in ("done", "stopped"):  # it will not get there
            known.append((np.inf, np.inf))
        else:
            soonest.append((steps_now, max((r.get("wall_s", 0) for r in rs), default=0) / 60))
    latest = median(known + [(np.inf, np.inf)] * len(soonest))
    return None if soonest and median(known + soonest) != latest else latest


def seed_median(refs: list[str], bar: float, kind: str = "eval", minutes: bool = True) -> str:
    """`seed_median_figures` as a cell, or why there is none; without `minutes` where the seeds ran on machines or
    under loads whose minutes do not compare."""
    figures = seed_median_figures(refs, bar, kind)
    if figures is None:
        running = sum(progress(r)[0] == "partial" and first_at(evaluations(r, kind), bar) is None for r in refs)
        return f"pending ({running} seed(s) still running)"
    steps, minutes_to = figures
    if not np.isfinite(steps):
        missed = [
            r for r in refs if progress(r)[0] in ("done", "stopped") and first_at(evaluations(r, kind), bar) is None
        ]
        ends = sorted({progress(r)[1] // 1000 for r in missed})
        by = f"{ends[0]}k" if len(ends) == 1 else f"the end ({ends[0]}k-{ends[-1]}k)"
        return f"not reached by {by} on {len(missed)} of {len(refs)} seeds"
    return f"{steps / 1000:.0f}k, {minutes_to:.0f} min" if minutes else f"{steps / 1000:.0f}k"
