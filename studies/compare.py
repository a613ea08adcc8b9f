"""Two recipes compared on paired seeds, under a rule fixed before the runs.

    python studies/lab.py compare STUDY/ARM STUDY/ARM [--metric eval_auc] [--budget 300k] [--seeds 0 1 2]

An arm is a recipe's runs in one study, named ARM-s<seed> (fast-s0, fast-s1, ...; a rerun such as fast-s0-25-1
is not one of them). The two arms must share their seed list: seed k of one is paired with seed k of the other,
so a pair shares its training seed and, from the lab's shared evaluation seeds on, the games its evaluations play.

For a metric (studies/metrics.py) at a budget both arms' runs reached, it prints each pair's difference (A - B,
signed so that positive favours A), their mean with a 95% bootstrap interval over pairs and each arm's IQM with a
stratified bootstrap interval over seeds (rliable), the probability that A's run beats B's (rliable's, over every
run of A against every run of B), and the verdict of RULE.

RULE, fixed in advance: pairs are looked at in seed order from `min_pairs` to `max_pairs`; at each look the mean
difference gets a t interval at level 1 - `look_alpha`; the first look whose interval excludes 0 decides (A better,
or B better), and at `max_pairs` without one the verdict is "no difference found". Before that, the verdict is "not
resolved with N pairs: add a pair". `look_alpha` is lower than 0.05 because the rule looks up to eight times: with
it, identical arms are called different in about 5% of sequences (Pocock's idea, its constant found by simulation;
tests/ check the rate, and that 0.05 a look would call about 17%). The verdict does not use the bootstrap interval:
with 3-5 pairs a percentile bootstrap of the mean covers far less than its nominal 95% (with 3 pairs it excludes
0 whenever the three differences share a sign, a quarter of the time for identical arms), so it is shown, not
decided by.
"""

from __future__ import annotations

import dataclasses
import re
import warnings

import numpy as np
from scipy import stats

from studies import metrics, rundata
from studies.metrics import Metric, MetricError
from studies.plans import every_run, studies

# What `compare` measures unless told: the metric and budget the noise table (studies/noise.py) gives the most
# power per agent step of the ones measured.
PRIMARY_METRIC = "train_auc"
BUDGET = 300_000  # agent steps
BOOTSTRAP_REPS = 5_000
BOOTSTRAP_SEED = 0  # the pages' intervals regenerate to the same digits


@dataclasses.dataclass(frozen=True)
class Rule:
    min_pairs: int = 3
    max_pairs: int = 10
    look_alpha: float = 0.0115  # per look; about 0.05 over the up-to-8 looks (tests: the simulated rate)


RULE = Rule()


@dataclasses.dataclass(frozen=True)
class Verdict:
    decided: str  # "A", "B", "none" (no difference found at max_pairs) or "" (not resolved yet)
    pairs: int  # the pairs looked at when it decided, or every pair there is
    interval: tuple[float, float]  # that look's t interval of the mean difference

    def text(self, a: str, b: str, m: Metric, rule: Rule = RULE) -> str:
        lo, hi = (metrics.text(m, x, signed=True) for x in self.interval)
        look = f"{self.pairs} pairs, {1 - rule.look_alpha:.2%} t interval {lo} to {hi}"
        if self.decided in ("A", "B"):
            return f"{a if self.decided == 'A' else b} better ({look})"
        if self.decided == "none":
            return f"no difference found in {rule.max_pairs} pairs ({look})"
        return f"not resolved with {self.pairs} pairs ({look}): add a pair"


def t_interval(diffs: np.ndarray, alpha: float) -> tuple[float, float]:
    n = len(diffs)
    half = stats.t.ppf(1 - alpha / 2, n - 1) * diffs.std(ddof=1) / np.sqrt(n)
    return float(diffs.mean() - half), float(diffs.mean() + half)


def decide(diffs, rule: Rule = RULE) -> Verdict:
    """The rule's verdict on the pairs' differences (A - B, in seed order)."""
    diffs = np.asarray(diffs, float)
    if len(diffs) < rule.min_pairs:
        raise MetricError(f"{len(diffs)} pair(s): the rule needs at least {rule.min_pairs}")
    interval = (np.nan, np.nan)
    for n in range(rule.min_pairs, min(len(diffs), rule.max_pairs) + 1):
        interval = t_interval(diffs[:n], rule.look_alpha)
        if interval[0] > 0 or interval[1] < 0:
            return Verdict("A" if interval[0] > 0 else "B", n, interval)
    n = min(len(diffs), rule.max_pairs)
    return Verdict("none" if n == rule.max_pairs else "", n, interval)


def decided_rates(effect: float, sd: float, rule: Rule = RULE, sequences: int = 20_000, seed: int = 0) -> dict:
    """The rule run on `sequences` synthetic sequences of `max_pairs` normal differences (mean `effect`, sd `sd`):
    the share that end A better, B better, or undecided at max_pairs, and the mean pairs used."""
    rng = np.random.default_rng(seed)
    diffs = rng.normal(effect, sd, (sequences, rule.max_pairs))
    decided = np.zeros(sequences, int)  # 0 undecided, 1 A, -1 B
    used = np.full(sequences, rule.max_pairs)
    for n in range(rule.min_pairs, rule.max_pairs + 1):
        d = diffs[:, :n]
        half = stats.t.ppf(1 - rule.look_alpha / 2, n - 1) * d.std(1, ddof=1) / np.sqrt(n)
        now = np.where(d.mean(1) - half > 0, 1, np.where(d.mean(1) + half < 0, -1, 0))
        fresh = (decided == 0) & (now != 0)
        decided[fresh], used[fresh] = now[fresh], n
    return dict(a=float(np.mean(decided == 1)), b=float(np.mean(decided == -1)), pairs=float(used.mean()))


# Arms: a recipe's runs in a study.


def arm_runs(ref: str) -> dict[int, str]:
    """seed -> run name of the arm STUDY/ARM (its runs ARM-s<k>, the seed read from each run's config.json)."""
    study, _, arm = ref.rpartition("/")
    if study not in studies():
        raise MetricError(f"no study {study!r} in {ref!r} (STUDY/ARM); studies: {', '.join(studies())}")
    planned = [r for r in every_run().values() if r.study == study]
    named = [r.name for r in planned if re.fullmatch(rf"{re.escape(arm)}-s\d+", r.name)]
    if not named:
        arms = sorted({m.group(1) for r in planned if (m := re.fullmatch(r"(.+)-s\d+", r.name))})
        raise MetricError(f"no runs {arm}-s<seed> in {study}; its arms: {', '.join(arms)}")
    seeds = {}
    for name in (n for n in named if rundata.progress(n)[0] != "not started"):
        seed = int(name.rpartition("-s")[2])
        ran = rundata.saved_config(name).get("config", {}).get("seed", seed)  # a summary-only run records none
        if ran != seed:
            raise MetricError(f"{name} ran seed {ran}, not the {seed} its name says")
        seeds[seed] = name
    return seeds


@dataclasses.dataclass(frozen=True)
class Comparison:
    a: str
    b: str
    metric: Metric
    budget: int
    seeds: tuple[int, ...]
    values_a: np.ndarray  # [pairs], in seed order
    values_b: np.ndarray
    runs: tuple[tuple[str, str], ...]  # (A's run, B's run) of each pair, in seed order

    @property
    def diffs(self) -> np.ndarray:
        """A - B, signed so that positive favours A (B - A for a metric where lower is better)."""
        d = self.values_a - self.values_b
        return d if self.metric.higher_is_better else -d


def paired(a: str, b: str, metric_name: str, budget: int, seeds: list[int] | None = None) -> Comparison:
    """The two arms' values of the metric at the budget, paired by seed; MetricError for anything that does not
    pair (an unknown arm, seed lists that differ, a run short of the budget, a metric its records cannot give)."""
    m = metrics.metric(metric_name)
    runs_a, runs_b = arm_runs(a), arm_runs(b)
    if seeds is None:
        if sorted(runs_a) != sorted(runs_b):
            raise MetricError(
                f"the arms' seed lists differ: {a} has {_seeds(runs_a)}, {b} has {_seeds(runs_b)}; "
                f"compare on common seeds with --seeds"
            )
        seeds = sorted(runs_a)
    for arm, runs in ((a, runs_a), (b, runs_b)):
        absent = [s for s in seeds if s not in runs]
        if absent:
            raise MetricError(f"{arm} has no run of seed {absent[0]} (its seeds: {_seeds(runs)})")
    games = {metrics.game(r) for r in [*map(runs_a.get, seeds), *map(runs_b.get, seeds)]}
    if len(games) > 1:
        raise MetricError(f"the arms play different games: {', '.join(sorted(games))}")
    values = [np.array([m.of(runs[s], budget) for s in seeds]) for runs in (runs_a, runs_b)]
    pairs = tuple((runs_a[s], runs_b[s]) for s in seeds)
    return Comparison(a, b, m, budget, tuple(seeds), *values, pairs)


def _seeds(runs: dict[int, str]) -> str:
    return ", ".join(map(str, sorted(runs))) or "none started"


def bootstrap_mean(diffs: np.ndarray) -> tuple[float, float]:
    """The 95% percentile bootstrap interval of the mean paired difference, resampling pairs (rliable)."""
    return _interval(diffs[:, None], lambda x: np.array([np.mean(x)]))


def iqm_interval(values: np.ndarray) -> tuple[float, tuple[float, float]]:
    """An arm's IQM over seeds with its 95% stratified bootstrap interval (rliable; one game, so one stratum)."""
    from rliable import metrics as rly_metrics

    scores = values[:, None]
    return float(rly_metrics.aggregate_iqm(scores)), _interval(
        scores, lambda x: np.array([rly_metrics.aggregate_iqm(x)])
    )


def improvement(a: np.ndarray, b: np.ndarray) -> tuple[float, tuple[float, float]]:
    """rliable's probability of improvement P(a run of A beats a run of B), with its 95% bootstrap interval."""
    from rliable import library as rly
    from rliable import metrics as rly_metrics

    def p(x, y):
        return np.array([rly_metrics.probability_of_improvement(x, y)])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # arch's RandomState deprecation, inside rliable
        point, interval = rly.get_interval_estimates(
            {"ab": [a[:, None], b[:, None]]},
            p,
            reps=BOOTSTRAP_REPS,
            random_state=np.random.RandomState(BOOTSTRAP_SEED),
        )
    return float(point["ab"][0]), (float(interval["ab"][0, 0]), float(interval["ab"][1, 0]))


def _interval(scores: np.ndarray, func) -> tuple[float, float]:
    from rliable import library as rly

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # arch's RandomState deprecation, inside rliable
        _, interval = rly.get_interval_estimates(
            {"x": scores}, func, reps=BOOTSTRAP_REPS, random_state=np.random.RandomState(BOOTSTRAP_SEED)
        )
    return float(interval["x"][0, 0]), float(interval["x"][1, 0])


TABLE_HEAD = (
    "| A | B | metric, budget | pairs (seeds) | mean difference in A's favour, 95% bootstrap interval | "
    "P(A > B), 95% interval | verdict (the rule) |\n| --- | --- | --- | --- | --- | --- | --- |"
)


def table_row(c: Comparison) -> str:
    """The comparison as a row under TABLE_HEAD: pairs, mean difference, P(A > B) and the rule's verdict."""
    lo, hi = bootstrap_mean(c.diffs)
    better = (c.values_a, c.values_b) if c.metric.higher_is_better else (-c.values_a, -c.values_b)
    p, (plo, phi) = improvement(*better)
    verdict = decide(c.diffs).text(f"`{c.a}`", f"`{c.b}`", c.metric)
    return (
        f"| `{c.a}` | `{c.b}` | {c.metric.name}, {c.budget // 1000}k | {len(c.seeds)} "
        f"({', '.join(map(str, c.seeds))}) | {metrics.text(c.metric, c.diffs.mean(), True)} "
        f"({metrics.text(c.metric, lo, True)} to {metrics.text(c.metric, hi, True)}) | "
        f"{p:.2f} ({plo:.2f} to {phi:.2f}) | {verdict} |"
    )


def report(c: Comparison, rule: Rule = RULE) -> str:
    """What `lab.py compare` prints."""
    better = "higher" if c.metric.higher_is_better else "lower"
    lines = [
        f"{c.a} (A) against {c.b} (B): {c.metric.name}, {c.metric.says} ({better} is better), to {c.budget:,} "
        f"agent steps; {len(c.seeds)} pairs",
        f"  {'seed':>4}  {'A':>10}  {'B':>10}  {'A - B':>10}  runs",
    ]
    sign = 1 if c.metric.higher_is_better else -1
    for s, x, y, d, (run_a, run_b) in zip(c.seeds, c.values_a, c.values_b, c.diffs, c.runs):
        cells = (metrics.text(c.metric, x), metrics.text(c.metric, y), metrics.text(c.metric, sign * d, True))
        lines.append(f"  {s:>4}  {cells[0]:>10}  {cells[1]:>10}  {cells[2]:>10}  {run_a}, {run_b}")
    lo, hi = bootstrap_mean(c.diffs)
    lines.append(
        f"  mean difference in A's favour {metrics.text(c.metric, c.diffs.mean(), True)}, 95% bootstrap interval "
        f"{metrics.text(c.metric, lo, True)} to {metrics.text(c.metric, hi, True)} "
        f"(over pairs, {BOOTSTRAP_REPS:,} resamples)"
    )
    for name, values in (("A", c.values_a), ("B", c.values_b)):
        iqm, (lo, hi) = iqm_interval(values)
        shown = (metrics.text(c.metric, x) for x in (iqm, lo, hi))
        lines.append("  IQM {} {}, 95% stratified bootstrap interval {} to {}".format(name, *shown))
    better_a, better_b = (c.values_a, c.values_b) if c.metric.higher_is_better else (-c.values_a, -c.values_b)
    p, (lo, hi) = improvement(better_a, better_b)
    lines.append(f"  probability of improvement P(A > B) {p:.2f}, 95% interval {lo:.2f} to {hi:.2f}")
    lines.append(f"  verdict: {decide(c.diffs, rule).text(c.a, c.b, c.metric, rule)}")
    return "\n".join(lines)
