"""What one run says about its recipe, as one number up to a fixed budget of agent steps: the area under its
evaluation curve and under its training returns, the mean of its last evaluations, its agent steps to a first
evaluation >= 18 and how far it fell after it. The lab compares recipes by these (studies/compare.py) and measures
their spread across seeds (studies/noise.py).

A metric reads a run's records up to the budget only, so runs of different lengths compare at a common budget, and
it fails with a MetricError naming what the records lack (an evaluation missing from the schedule, a run short of
the budget, no first >= 18 to fall from) instead of a number from a schedule that is not the one named.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from studies import rundata
from studies.plans import find

BAR = 18.0  # the Pong score a "first evaluation >= 18" names
LAST = 3  # evaluations averaged by `last_evals`
WINDOW = 25_000  # agent steps per training-return window of `train_auc`
# The lowest score each game gives: a relative effect ("25% better") is measured above it, as Pong's returns run
# from -21 to 21 and a ratio of two negative means says nothing.
FLOORS = {"pong": -21.0, "breakout": 0.0}


class MetricError(ValueError):
    """A run's records cannot give the metric asked for."""


@dataclasses.dataclass(frozen=True)
class Metric:
    name: str
    says: str  # what it is, for a table
    higher_is_better: bool
    from_evals: bool  # needs the periodic evaluations (which cost wall-clock); else training returns only
    relative_to_floor: bool  # a relative effect is measured above the game's floor (scores), else from 0 (steps)
    of: Callable[[str, int], float]  # (run, budget in agent steps) -> value
    censored: Callable[[float, int], bool] = lambda value, budget: False  # a stand-in for "not by the budget"


def reached(run: str, budget: int) -> None:
    steps = rundata.progress(run)[1]
    if steps < budget:
        raise MetricError(f"{run} reached {steps:,} agent steps, short of the budget {budget:,}")


def schedule(run: str, budget: int) -> list[dict]:
    """The run's evaluations at every `eval_every` up to the budget, each one there (else MetricError)."""
    reached(run, budget)
    every = find(run).eval_every
    at = {e["env_step"]: e for e in rundata.evaluations(run)}
    missing = [s for s in range(every, budget + 1, every) if s not in at]
    if missing:
        raise MetricError(f"{run} has no evaluation at {missing[0]:,} agent steps (its schedule: every {every:,})")
    return [at[s] for s in range(every, budget + 1, every)]


def eval_auc(run: str, budget: int) -> float:
    """The mean of the run's evaluation means over its schedule up to the budget: the area under its evaluation
    curve over the budget."""
    return float(np.mean([e["mean"] for e in schedule(run, budget)]))


def train_auc(run: str, budget: int) -> float:
    """The mean over WINDOW-step windows up to the budget of the training episodes' mean score in each (an
    episode counts in the window it ended in): the area under the training-return curve, free of evaluations."""
    reached(run, budget)
    scores: dict[int, list[float]] = {}
    for r in rundata.records(run):
        if r["kind"] == "episode" and r["env_step"] <= budget:
            scores.setdefault(min(r["env_step"] // WINDOW, budget // WINDOW - 1), []).append(r["score"])
    empty = [k * WINDOW for k in range(budget // WINDOW) if k not in scores]
    if empty:
        raise MetricError(f"{run} ended no training episode in the window from {empty[0]:,} agent steps")
    return float(np.mean([np.mean(s) for s in scores.values()]))


def last_evals(run: str, budget: int) -> float:
    """The mean of the run's last LAST evaluations up to the budget."""
    return float(np.mean([e["mean"] for e in schedule(run, budget)[-LAST:]]))


def steps_to_bar(run: str, budget: int) -> float:
    """Agent steps to the run's first evaluation >= BAR; a run that gets there by the budget scores its step, one
    that does not scores the budget plus one evaluation period (censored: it would get there no sooner)."""
    evals = schedule(run, budget)
    hit = rundata.first_at(evals, BAR)
    return float(hit["env_step"] if hit else budget + find(run).eval_every)


def collapse(run: str, budget: int) -> float:
    """The lowest evaluation after the run's first >= BAR, up to the budget (the first itself where none
    follows it)."""
    evals = schedule(run, budget)
    hit = rundata.first_at(evals, BAR)
    if hit is None:
        raise MetricError(f"{run} has no evaluation >= {BAR:g} by {budget:,} agent steps to fall from")
    return float(min(e["mean"] for e in evals if e["env_step"] >= hit["env_step"]))


METRICS = {
    m.name: m
    for m in (
        Metric("eval_auc", "mean evaluation over the schedule", True, True, True, eval_auc),
        Metric("train_auc", f"mean training return per {WINDOW // 1000}k window", True, False, True, train_auc),
        Metric("last_evals", f"mean of the last {LAST} evaluations", True, True, True, last_evals),
        Metric(
            "steps_to_18",
            f"agent steps to a first evaluation >= {BAR:g}",
            False,
            True,
            False,
            steps_to_bar,
            censored=lambda value, budget: value > budget,
        ),
        Metric("collapse", f"lowest evaluation after a first >= {BAR:g}", True, True, True, collapse),
    )
}


def metric(name: str) -> Metric:
    if name not in METRICS:
        raise MetricError(f"no metric {name!r}; metrics: {', '.join(METRICS)}")
    return METRICS[name]


def game(run: str) -> str:
    return rundata.saved_config(run)["config"]["game"].lower()


def floor(run: str) -> float:
    name = game(run)
    if name not in FLOORS:
        raise MetricError(f"{run} plays {name}, which has no floor score here; games with one: {', '.join(FLOORS)}")
    return FLOORS[name]


def level(m: Metric, value: float, run: str) -> float:
    """How far `value` is from where a relative effect starts: above the game's floor for scores, from 0 for
    steps."""
    return value - floor(run) if m.relative_to_floor else value


def text(m: Metric, value: float, signed: bool = False) -> str:
    """A metric's value for a table: agent steps in thousands, scores to 3 significant figures."""
    sign = "+" if signed else ""
    return f"{value / 1000:{sign}.0f}k" if not m.relative_to_floor else f"{value:{sign}.3g}"
