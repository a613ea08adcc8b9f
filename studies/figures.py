"""Figures in a study's markdown (notes, findings, page templates) are read from the runs, not typed: a
placeholder `[[what RUN ARG...]]` is replaced by the figure when the page is built, so prose cannot drift from
the data. Steps are written as agent steps: 75k, 1M or 75000.

    [[eval fast-s0 75k]]          evaluation mean at that step: 2.8
    [[evalpm fast-s0 150k]]       mean +- std: 19.4 +- 0.9
    [[evalmin fast-s2 225k]]      the evaluation's worst game (evalmax: its best): -21
    [[games fast-s0 250k]]        the evaluation's games, lowest first, repeats counted: -21 x7, -15, 20 x2
    [[lengths warm2k-s0 100k]]    its games with their lengths in agent steps, lowest score first: -21 (757), ...
    [[protocol data_efficient/probes/warm2k-s0-100k.json 0.05 0]]  mean +- std of one protocol (eval eps, sticky
                                  probability) in a committed `python -m jax_ddqn.evaluate CKPT --protocols
                                  --json-out FILE` result, FILE from studies/: -11.1 +- 12.4
    [[protocolgames data_efficient/probes/warm2k-s0-100k.json 0.05 0]]  that protocol's games, as `games`
    [[protocols pretrained/pong/eval-protocols.json]]  every protocol of such a result as a table, a row each
    [[snapshots data_efficient/probes/mdqn-s0-100k-snapshots.json]]  a committed `studies/snapshots.py` result:
                                  each snapshot's mean and games won, in step order: 100k -8.9 (3 of 10 won), ...
    [[falls stable/probes/eps15-s0-300k-falls.json]]  a committed `studies/falls.py` result as a table, a row
                                  per game, lowest return first: length, the paddle's share of steps at each edge of
                                  its range, its mean row, the up and down actions' shares, mean max Q, the realised
                                  return-to-go, action gap
    [[fallssplit stable/probes/eps15-s0-300k-falls.json]]  its lost games (-15 or lower) against its won ones, a
                                  row per measure (edge share, the commoner direction's share, action gap, max Q):
                                  each side's range and whether every lost game lies beyond every won one
    [[fallsreplay stable/probes/eps15-s0-300k-falls.json]]  the probed checkpoint's replay by where the paddle
                                  stood (top, middle, bottom, any row): transitions, points lost, points won
    [[eval2 sticky-s0 200k]]      the second protocol's mean (eval2pm: +- std; eval2min, eval2max: its games;
                                  games2: its returns, as games)
    [[first fast-s0 18]]          agent steps to the first evaluation >= 18: 150k, or "not reached"
    [[firstmin fast-s0 18]]       its minutes, evaluations included: 43
    [[lowestafter fast-s0 18]]    the lowest evaluation after the first >= 18: "-12.2 at 250k", "none after it" or
                                  "no first >= 18"
    [[best noisy-s0]]             the best evaluation and where: 16.3 at 225k
    [[rank warm2k-s2 100k]]       where that evaluation stands among every one at that step on its study's page (the
                                  main protocol: each run's eval, and its eval2 where that plays the averaged net on
                                  eval's games): "the highest of the 28 evaluations at 100k on the data_efficient
                                  page (the next: ...)" or "the 9th highest of ... (the highest: ...)"; rank2 for
                                  the eval2's
    [[wonall pong 100k warm2k-rr2-s0]]  the lab's other runs of that game whose evaluation (either protocol) won
                                  every game before that step, each at its first: "a-s0 at 50k, b-s1 at 75k", or "none"
    [[minutes fast-s0-25-1 150k]] training minutes at that step: 45.1
    [[ms noisy-s0 160k]]          median ms per agent step over learning windows after that step: 15.1, what
                                  `lab.py returns noisy-s0 --after 160000` prints
    [[ms ddqn-s2 151k 201k]]      the same over windows from 151k up to and including 201k (one leg of a run): 9.7
    [[returns noisy-s0 25k 200k 300k]]  training-return means per 25k from 200k to 300k, lowest to highest:
                                  13.9 to 16.9 (the upper bound is left out; leave it off for the run's end)
    [[return noisy-s0 25k 200k]]  one such mean
    [[sameuntil decay-s3 fast-s3]] how long two runs' training episodes stay the same: "the same N training
                                  episodes, to agent step S, then apart" (or "..., all that RUN played")
    [[episodes lean-s0 162.5k 212.5k]]  the lowest and highest training episode score from the first step to
                                  the second (left out): 7 to 21

A shipped agent's (a folder pretrained/NAME that studies/ship_agent.py wrote; a FILE of it is named from the
repository root, as pretrained/pong/eval-protocols.json above):

    [[agent pretrained/pong]]     its eval.json, the fresh evaluation it shipped with: 19.6 +- 0.9 (min 18, max 21)
    [[agentbest pretrained/pong]] the periodic evaluation of the checkpoint it ships, from its curve: 20.2 at 502k

A study's bar, from its plan.toml (a table of `bar`, `eps`, `sticky_action_prob` and optionally `within`), so a
page that names another study's bar states it as that study's page does:

    [[bar sticky target]]         >= 16 within 500k agent steps at eps 0.01, sticky p = 0.25

Not from a run: `cost` reads benchmarks/results/extensions-cost.json, the data of docs/extensions-cost.md.

    [[cost prioritized a3c42]]    an extension's median ms per update over plain Double DQN's in the same run, the
                                  page's "x plain" column: 1.03. VARIANT and CASE are the first words of a variant's
                                  and a case's name there, `_` for a space (noisy, n-step, layer_norm; a3c42,
                                  nature); each must name one. The run is the one whose rows hold that variant in
                                  that case; where several do, the placeholder stops, naming them, until a third
                                  argument picks one by its number on the page: [[cost plain a3c42 2]]
"""

from __future__ import annotations

import json
import re
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jax_ddqn.run_log import read_metrics
from studies import rundata
from studies.plans import ROOT, PlanError, every_run, settings

PLACEHOLDER = re.compile(r"\[\[([^\[\]]+)\]\]")
EXTENSIONS_COST = ROOT / "benchmarks" / "results" / "extensions-cost.json"  # benchmarks/extensions_cost.py writes it
AGENTS = "pretrained"  # the folder of the shipped agents, each one studies/ship_agent.py wrote


class FigureError(ValueError):
    """A placeholder names no figure the run has."""


def steps(text: str) -> int:
    """75k -> 75000, 1M -> 1000000, 75000 -> 75000."""
    scale = {"k": 1_000, "M": 1_000_000}.get(text[-1], 1)
    return int(float(text[:-1] if scale > 1 else text) * scale)


def _step_text(s: float) -> str:
    return f"{s / 1000:.0f}k"


def _eval_at(run: str, at: str, kind: str = "eval") -> dict:
    step = steps(at)
    hit = next((e for e in rundata.evaluations(run, kind) if e["env_step"] == step), None)
    if hit is None:
        have = ", ".join(_step_text(e["env_step"]) for e in rundata.evaluations(run, kind))
        raise FigureError(f"{run} has no {kind} at {at} ({step} agent steps); it has: {have}")
    return hit


def _pm(e: dict) -> str:
    return f"{e['mean']:.1f} +- {e['std']:.1f}"


def _games_text(scores: list[float]) -> str:
    """Lowest first, repeats counted: -21 x7, -15, 20 x2."""
    return ", ".join(f"{s:g}" + (f" x{n}" if n > 1 else "") for s, n in sorted(Counter(scores).items()))


def _games(run: str, at: str, kind: str = "eval") -> str:
    scores = _eval_at(run, at, kind).get("returns")
    if not scores:
        raise FigureError(f"{run}'s evaluation at {at} records no games")
    return _games_text(scores)


def _lengths(run: str, at: str) -> str:
    e = _eval_at(run, at)
    if not e.get("returns") or len(e.get("lengths", ())) != len(e["returns"]):
        raise FigureError(f"{run}'s evaluation at {at} records no games with their lengths")
    return ", ".join(f"{s:g} ({n})" for s, n in sorted(zip(e["returns"], e["lengths"])))


def _one_protocol(path: str, eps: str, sticky: str) -> dict:
    held = _committed(path, "--protocols")["protocols"]
    hit = [p for p in held if p["eps"] == float(eps) and p["sticky_action_prob"] == float(sticky)]
    if len(hit) != 1:
        have = ", ".join(f"eps {p['eps']:g} sticky {p['sticky_action_prob']:g}" for p in held)
        raise FigureError(f"{path} has no protocol eps {eps} sticky {sticky}; it has: {have}")
    return hit[0]


def _committed(path: str, made_by: str) -> dict:
    where = ROOT / path if path.startswith(f"{AGENTS}/") else ROOT / "studies" / path
    if not where.exists():
        raise FigureError(f"no {where.relative_to(ROOT)}: commit the {made_by} result there")
    return json.loads(where.read_text())


def protocols_table(path: str) -> str:
    """Every protocol of a committed `--protocols` result, a table row each."""
    held = _committed(path, "--protocols")["protocols"]
    lines = ["| eps | sticky actions | episodes | mean +- std | min | max |", "| --- | --- | --- | --- | --- | --- |"]
    lines += [
        f"| {p['eps']} | p = {p['sticky_action_prob']} | {p['episodes']} | {_pm(p)} | {p['min']:g} | {p['max']:g} |"
        for p in held
    ]
    return "\n".join(lines)


def _agent_dir(path: str) -> Path:
    where = ROOT / path
    if where.parent != ROOT / AGENTS or not (where / "eval.json").is_file():
        raise FigureError(f"{path} is not a shipped agent (a folder {AGENTS}/NAME with an eval.json)")
    return where


def _agent(path: str) -> str:
    e = json.loads((_agent_dir(path) / "eval.json").read_text())
    return f"{_pm(e)} (min {e['min']:g}, max {e['max']:g})"


def _agent_best(path: str) -> str:
    where = _agent_dir(path)
    step = json.loads((where / "eval.json").read_text())["shipped_from"]["env_steps"]
    evals = [e for e in read_metrics(where) if e["kind"] == "eval" and e["env_step"] == step]
    if len(evals) != 1:
        raise FigureError(f"{path}/metrics.jsonl has no one evaluation at its checkpoint's {step} agent steps")
    return f"{evals[0]['mean']:.1f} at {_step_text(step)}"


def _snapshots(path: str) -> str:
    held = _committed(path, "studies/snapshots.py")["snapshots"]
    return ", ".join(
        f"{_step_text(e['env_step'])} {e['mean']:.1f} ({sum(r > 0 for r in e['returns'])} of {len(e['returns'])} won)"
        for e in held
    )


# Pong's paddle moves up on RIGHT and down on LEFT (FIRE alongside or not).
UP, DOWN = ("RIGHT", "RIGHTFIRE"), ("LEFT", "LEFTFIRE")
LOST_AT = -15  # a game this low or lower is "lost" in the falls figures: at most 6 points won


def _edge(game: dict) -> float:
    return game["paddle_at_top"] + game["paddle_at_bottom"]


def _share(game: dict, names: tuple[str, ...]) -> float:
    return sum(game["actions"].get(n, 0) for n in names) / max(sum(game["actions"].values()), 1)


def _falls(path: str) -> str:
    held = _committed(path, "studies/falls.py")
    lines = [
        "| return | length | paddle at the top | at the bottom | mean row | up | down | mean max Q | realised "
        "return-to-go | action gap |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for g in sorted(held["games"], key=lambda g: g["returned"]):
        lines.append(
            f"| {g['returned']:g} | {g['length']} | {g['paddle_at_top']:.0%} | {g['paddle_at_bottom']:.0%} | "
            f"{g['paddle_mean_row']:.1f} | {_share(g, UP):.0%} | {_share(g, DOWN):.0%} | {g['mean_max_q']:.2f} | "
            f"{g['mean_return_to_go']:.2f} | {g['mean_action_gap']:.3f} |"
        )
    return "\n".join(lines)


def _span(values: list[float], form: str) -> str:
    """Sorted values as their range, `form` each end (one end where both read alike)."""
    low, high = form.format(values[0]), form.format(values[-1])
    return low if low == high else f"{low} to {high}"


def _falls_split(path: str) -> str:
    """The lost games against the won ones, measure by measure, each range and whether they overlap."""
    games = _committed(path, "studies/falls.py")["games"]
    lost = [g for g in games if g["returned"] <= LOST_AT]
    won = [g for g in games if g["returned"] > 0]
    if not lost or not won:
        raise FigureError(f"{path} has {len(lost)} game(s) at {LOST_AT} or lower and {len(won)} won: it needs both")
    measures = [
        ("steps with the paddle at an edge of its range", _edge, "{:.0%}"),
        ("steps pressing its commoner way (up or down)", lambda g: max(_share(g, UP), _share(g, DOWN)), "{:.0%}"),
        ("mean action gap", lambda g: g["mean_action_gap"], "{:.3f}"),
        ("mean max Q", lambda g: g["mean_max_q"], "{:.2f}"),
        ("mean realised return-to-go", lambda g: g["mean_return_to_go"], "{:.2f}"),
    ]
    lines = [
        f"| per game | the {len(lost)} lost ({LOST_AT:g} or lower) | the {len(won)} won | apart? |",
        "| --- | --- | --- | --- |",
    ]
    for label, measure, form in measures:
        a, b = sorted(map(measure, lost)), sorted(map(measure, won))
        apart = (
            "every lost game above every won one"
            if a[0] > b[-1]
            else ("every lost game below every won one" if a[-1] < b[0] else "they overlap")
        )
        lines.append(f"| {label} | {_span(a, form)} | {_span(b, form)} | {apart} |")
    return "\n".join(lines)


def _falls_replay(path: str) -> str:
    """The probed checkpoint's replay by where the paddle stood: transitions, points lost and won."""
    held = _committed(path, "studies/falls.py").get("replay")
    if not held:
        raise FigureError(f"{path} counted no replay: its checkpoint was saved without one")
    lines = ["| paddle | transitions | points lost | points won |", "| --- | --- | --- | --- |"]
    for region in ("top", "middle", "bottom", "all"):
        r = held[region]
        lines.append(
            f"| {'any row' if region == 'all' else region} | {r['transitions']:,} | {r['lost']} | {r['won']} |"
        )
    return "\n".join(lines)


def _first(run: str, bar: str) -> str:
    hit = rundata.first_at(rundata.evaluations(run), float(bar))
    return "not reached" if hit is None else _step_text(hit["env_step"])


def _lowest_after(run: str, bar: str) -> str:
    if rundata.first_at(rundata.evaluations(run), float(bar)) is None:
        return f"no first >= {bar}"
    hit = rundata.lowest_after_first(run, float(bar))
    return "none after it" if hit is None else f"{hit['mean']:.1f} at {_step_text(hit['env_step'])}"


def _first_minutes(run: str, bar: str) -> str:
    hit = rundata.first_at(rundata.evaluations(run), float(bar))
    if hit is None:
        raise FigureError(f"{run} has no evaluation >= {bar}, so no minutes to it")
    return f"{hit['wall_s'] / 60:.0f}"


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def _main_protocol_at(study: str, step: int) -> list[tuple[float, str, str]]:
    """(mean, run, kind) of every evaluation at `step` of the study's runs under the main protocol: each run's
    eval, and its eval2 where that plays the averaged net on eval's games (rundata.averaged_at_main_protocol)."""
    kinds = lambda name: ("eval", "eval2") if rundata.averaged_at_main_protocol(name) else ("eval",)  # noqa: E731
    return [
        (e["mean"], name, kind)
        for name, run in every_run().items()
        if run.study == study
        for kind in kinds(name)
        for e in rundata.evaluations(name, kind)
        if e["env_step"] == step
    ]


def _rank(run: str, at: str, kind: str = "eval") -> str:
    """Where the run's evaluation at `at` stands among `_main_protocol_at` its study's page, best first."""
    mine = _eval_at(run, at, kind)["mean"]
    if kind == "eval2" and not rundata.averaged_at_main_protocol(run):
        raise FigureError(f"{run}'s eval2 is not the averaged net on eval's games, so it ranks with no other")
    pool = sorted(_main_protocol_at(rundata.find(run).study, steps(at)), key=lambda e: (-e[0], e[1], e[2]))
    others = [(mean, name, k) for mean, name, k in pool if (name, k) != (run, kind)]
    ahead = sum(mean > mine for mean, _, _ in others)
    tied = any(mean == mine for mean, _, _ in others)

    def who(entry: tuple[float, str, str]) -> str:
        mean, name, k = entry
        net = "'s averaged net" if k == "eval2" else "'s"
        return f"{name}{net} {mean:.1f}"

    place = ("the joint " if tied else "the ") + ("highest" if ahead == 0 else f"{_ordinal(ahead + 1)} highest")
    beside = f"the next: {who(others[0])}" if ahead == 0 and others else f"the highest: {who(pool[0])}"
    where = f"of the {len(pool)} evaluations at {_step_text(steps(at))} on the {rundata.find(run).study} page"
    return f"{place} {where}" + (f" ({beside})" if others else "")


def _won_all(game: str, before: str, besides: str | None = None) -> str:
    """The lab's runs of `game` (other than `besides`) with an evaluation of either protocol before `before`
    that won every game (its worst game's score above 0), each at its first such evaluation, soonest first."""
    hits = []
    for name in every_run():
        if name == besides or rundata.progress(name)[0] == "not started":
            continue
        # The tuning history's summaries predate config.json's game: every one of them is Pong.
        if rundata.saved_config(name).get("config", {}).get("game", "pong") != game:
            continue
        won = [
            e["env_step"]
            for kind in ("eval", "eval2")
            for e in rundata.evaluations(name, kind)
            if e["env_step"] < steps(before) and e.get("min", -1) > 0
        ]
        if won:
            hits.append((min(won), name))
    return ", ".join(f"{name} at {_step_text(s)}" for s, name in sorted(hits)) or "none"


def _bar(study: str, name: str) -> str:
    held = settings(study).get(name)
    if not isinstance(held, dict) or not {"bar", "eps", "sticky_action_prob"} <= set(held):
        raise FigureError(f"{study}/plan.toml has no bar {name!r} (a table of bar, eps, sticky_action_prob)")
    within = f" within {_step_text(held['within'])} agent steps" if "within" in held else ""
    return f">= {held['bar']:g}{within} at eps {held['eps']:g}, sticky p = {held['sticky_action_prob']:g}"


def _buckets(run: str, every: str, start: str, end: str | None) -> list[float]:
    lo, hi = steps(start), np.inf if end is None else steps(end)
    means = [m for s, m, _ in rundata.training_returns(run, steps(every)) if lo <= s < hi]
    if not means:
        raise FigureError(f"{run} has no training episodes per {every} from {start} to {end or 'its end'}")
    return means


def _returns(run: str, every: str, start: str, end: str | None = None) -> str:
    means = _buckets(run, every, start, end)
    return f"{min(means):.1f} to {max(means):.1f}"


def _return(run: str, every: str, start: str) -> str:
    return f"{_buckets(run, every, start, str(steps(start) + steps(every)))[0]:.1f}"


def _episodes(run: str, start: str, end: str) -> str:
    lo, hi = steps(start), steps(end)
    scores = [r["score"] for r in rundata.records(run) if r["kind"] == "episode" and lo <= r["env_step"] < hi]
    if not scores:
        raise FigureError(f"{run} has no training episodes from {start} to {end}")
    return f"{min(scores):g} to {max(scores):g}"


def _same_until(run: str, other: str) -> str:
    """How long two runs' training episodes (agent step, score, length) stay the same, in order: where two runs
    share their learning to some update on one ISA class, the episodes they played before it."""
    played = {}
    for name in (run, other):
        played[name] = [
            (r["env_step"], r["score"], r["length"]) for r in rundata.records(name) if r["kind"] == "episode"
        ]
        if not played[name]:
            raise FigureError(f"{name} has no training episodes")
    a, b = played[run], played[other]
    shorter = run if len(a) <= len(b) else other
    same = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), len(played[shorter]))
    if same == 0:
        return "apart from the first episode"
    upto = f"the same {same} training episodes, to agent step {a[same - 1][0]:,}"
    return f"{upto}, all that {shorter} played" if same == len(played[shorter]) else f"{upto}, then apart"


def _ms(run: str, after: str | None = None, upto: str | None = None) -> str:
    if upto is None:
        ms = rundata.learning_ms_per_step(run, None if after is None else steps(after))
    else:  # rundata.learning_ms_per_step's windows, cut off at `upto`
        lo, hi = steps(after), steps(upto)
        sps = [
            r["steps_per_s"]
            for r in rundata.records(run)
            if r["kind"] == "train" and r["updates"] > 0 and lo < r["env_step"] <= hi
        ]
        ms = 1000 / float(np.median(sps)) if sps else None
    if ms is None:
        raise FigureError(f"{run} has no learning windows after {after}{f' up to {upto}' if upto else ''}")
    return f"{ms:.1f}"


def _one_named(what: str, words: str, names: list[str], where: str = "") -> str:
    """The one name of `names` whose first words are `words` (`_` for a space); `what` and `where` for errors."""
    start, names = words.replace("_", " "), list(dict.fromkeys(names))
    hits = [start] if start in names else [n for n in names if n.startswith(start + " ")]
    if len(hits) != 1:
        found = "no" if not hits else "more than one"
        raise FigureError(f"{EXTENSIONS_COST.name} has {found} {what} {words!r}{where}; it has: {', '.join(names)}")
    return hits[0]


def _cost(variant: str, case: str, run: str | None = None) -> str:
    result = json.loads(EXTENSIONS_COST.read_text())
    runs = result.get("runs", [result])  # benchmarks/update_cases.py's runs_of: an older file is one run
    rows = [(i, r) for i, one in enumerate(runs, 1) for r in one["rows"]]  # i: the run's number on the page
    case = _one_named("case", case, [r["case"] for _, r in rows])
    in_case = [(i, r) for i, r in rows if r["case"] == case]
    name = _one_named("variant", variant, [r["variant"] for _, r in in_case], f" in case {case!r}")
    held = [(i, r) for i, r in in_case if r["variant"] == name]
    if run is not None:
        held = [(i, r) for i, r in held if str(i) == run]
        if not held:
            raise FigureError(f"run {run} of {EXTENSIONS_COST.name} has no {name!r} in case {case!r}")
    elif len(held) > 1:
        raise FigureError(
            f"{name!r} in case {case!r} is in runs {', '.join(str(i) for i, _ in held)} of "
            f"{EXTENSIONS_COST.name}: name one with a third argument, its number on the page"
        )
    return f"{held[0][1]['over_plain']:.2f}"  # as the page's "x plain" column writes it


FIGURES: dict[str, Callable[..., str]] = {
    "eval": lambda run, at: f"{_eval_at(run, at)['mean']:.1f}",
    "evalpm": lambda run, at: _pm(_eval_at(run, at)),
    "evalmin": lambda run, at: f"{_eval_at(run, at)['min']:g}",
    "evalmax": lambda run, at: f"{_eval_at(run, at)['max']:g}",
    "games": _games,
    "lengths": _lengths,
    "protocol": lambda path, eps, sticky: _pm(_one_protocol(path, eps, sticky)),
    "protocolgames": lambda path, eps, sticky: _games_text(_one_protocol(path, eps, sticky)["returns"]),
    "protocols": protocols_table,
    "snapshots": _snapshots,
    "falls": _falls,
    "fallssplit": _falls_split,
    "fallsreplay": _falls_replay,
    "agent": _agent,
    "agentbest": _agent_best,
    "eval2": lambda run, at: f"{_eval_at(run, at, 'eval2')['mean']:.1f}",
    "eval2pm": lambda run, at: _pm(_eval_at(run, at, "eval2")),
    "eval2min": lambda run, at: f"{_eval_at(run, at, 'eval2')['min']:g}",
    "eval2max": lambda run, at: f"{_eval_at(run, at, 'eval2')['max']:g}",
    "games2": lambda run, at: _games(run, at, "eval2"),
    "first": _first,
    "lowestafter": _lowest_after,
    "firstmin": _first_minutes,
    "best": lambda run: rundata.best_eval_text(rundata.evaluations(run)),
    "rank": _rank,
    "rank2": lambda run, at: _rank(run, at, "eval2"),
    "wonall": _won_all,
    "bar": _bar,
    "minutes": lambda run, at: f"{rundata.minutes_to(run, steps(at)):.1f}",
    "ms": _ms,
    "returns": _returns,
    "return": _return,
    "episodes": _episodes,
    "sameuntil": _same_until,
    "cost": _cost,
}


def render(text: str, where: str) -> str:
    """`text` with every placeholder replaced by its figure; `where` names the file in errors."""

    def figure(match: re.Match) -> str:
        what, *args = match.group(1).split()
        if what not in FIGURES:
            raise FigureError(f"{where}: unknown figure [[{match.group(1)}]]; known: {', '.join(FIGURES)}")
        try:
            return FIGURES[what](*args)
        except (TypeError, FigureError, PlanError) as err:
            raise FigureError(f"{where}: [[{match.group(1)}]]: {err}") from err

    return PLACEHOLDER.sub(figure, text)
