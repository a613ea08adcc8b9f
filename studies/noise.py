"""How much each metric (studies/metrics.py) varies across seeds of one recipe, what that costs a paired
comparison, and the verdicts of the comparisons the lab has run (studies/comparisons.toml): the lab page's
generated block, between its markers in studies/README.md.

The spread is the standard deviation across seeds of one recipe, the larger of two estimates: `fast`'s own
seeds, and the pooled one within every arm (a recipe in a study, its runs ARM-s<seed>) with at least two seeds at
the budget (recipes differ in their means, so seeds of one recipe are what say how much a run varies; an arm
still at the floor varies little, which is why the pooled figure alone could flatter a metric). An arm with a seed
that did not reach 18 by the budget is left out of steps_to_18's spread, its value a stand-in. The effect is 25%
of `fast`'s level (above the game's floor for scores, from 0 for steps). Pairs are taken as uncorrelated (sd of a
difference = sqrt(2) x the spread): the committed runs evaluated on their own seeds, and two recipes from one
training seed part after a few thousand steps, so nothing measured here says a pair shares more; shared evaluation
seeds can only lower it.
"""

from __future__ import annotations

import dataclasses
import json
import re
import tomllib
from functools import cache

import numpy as np
from scipy import stats

from jax_ddqn.machine import describe
from studies import compare, metrics, pages, rundata
from studies.metrics import Metric, MetricError
from studies.plans import LAB, ROOT, every_run, settings

BASE = "extensions/fast"  # the recipe a 25% effect is measured from
BUDGETS = (150_000, 300_000)  # agent steps
EFFECT = 0.25
POWER = 0.8
ALPHA = 0.05
BLOCK = re.compile(r"(<!-- noise:begin[^\n]*-->\n)(.*?)(<!-- noise:end -->)", re.S)
PAGE = LAB / "README.md"
COMPARISONS = LAB / "comparisons.toml"
EVAL_COST = ROOT / "benchmarks/results/eval-cost.json"  # benchmarks/eval_cost.py: seconds per evaluation


@dataclasses.dataclass(frozen=True)
class Spread:
    metric: Metric
    budget: int
    arms: dict[str, np.ndarray]  # arm -> its seeds' values
    base: np.ndarray  # BASE's seeds' values
    runs: tuple[str, ...]  # BASE's runs behind `base`

    @property
    def pooled_sd(self) -> float:
        """The pooled within-arm standard deviation."""
        ss = sum(((v - v.mean()) ** 2).sum() for v in self.arms.values())
        return float(np.sqrt(ss / sum(len(v) - 1 for v in self.arms.values())))

    @property
    def sd(self) -> float:
        """The spread a comparison is planned with: the larger of BASE's own and the pooled one."""
        return max(self.pooled_sd, float(self.base.std(ddof=1)))

    @property
    def seeds(self) -> int:
        return sum(len(v) for v in self.arms.values())

    @property
    def effect(self) -> float:
        """EFFECT of BASE's mean level."""
        run = next(iter(compare.arm_runs(BASE).values()))
        return EFFECT * metrics.level(self.metric, float(self.base.mean()), run)

    @property
    def cv(self) -> float:
        return self.sd * EFFECT / self.effect  # sd over BASE's level

    @property
    def pairs_needed(self) -> int:
        """Pairs for a paired t-test at ALPHA (two-sided, one look) to find the effect with probability POWER."""
        return pairs_for_power(self.effect, np.sqrt(2) * self.sd)


def pairs_for_power(effect: float, sd_diff: float, alpha: float = ALPHA, power: float = POWER) -> int:
    """The fewest pairs n with P(|t| > t_crit) >= power for differences of mean `effect` and sd `sd_diff`
    (noncentral t)."""
    for n in range(2, 10_000):
        crit = stats.t.ppf(1 - alpha / 2, n - 1)
        nc = effect / sd_diff * np.sqrt(n)
        if stats.nct.sf(crit, n - 1, nc) + stats.nct.cdf(-crit, n - 1, nc) >= power:
            return n
    raise MetricError(f"no pair count up to 10,000 gives power {power} for effect {effect:g}, sd {sd_diff:g}")


def arms() -> list[str]:
    """Every STUDY/ARM with runs ARM-s<seed>."""
    found = {f"{r.study}/{m.group(1)}" for r in every_run().values() if (m := re.fullmatch(r"(.+)-s\d+", r.name))}
    return sorted(found)


def spread(metric_name: str, budget: int) -> Spread:
    """The arms' spread of a metric at a budget, from the runs as rundata reads them now (live or committed)."""
    return _spread(metric_name, budget, rundata.READ_LIVE)


@cache
def _spread(metric_name: str, budget: int, read_live: bool) -> Spread:
    """Cached by whether it read live directories: a page built from the committed copies (the page test, in a
    checkout with runs training) must not reuse a spread read from them."""
    m, values, used = metrics.metric(metric_name), {}, {}
    for arm in arms():
        got = {}
        for run in compare.arm_runs(arm).values():
            try:
                got[run] = m.of(run, budget)
            except MetricError:  # short of the budget, or nothing to measure there: not a seed of this spread
                continue
        if len(got) >= 2 and not any(m.censored(v, budget) for v in got.values()):
            values[arm], used[arm] = np.array(list(got.values())), tuple(got)
    if BASE not in values:
        raise MetricError(f"{BASE} has fewer than two seeds with {metric_name} at {budget:,} agent steps")
    return Spread(m, budget, values, values[BASE], used[BASE])


def eval_share(arm: str = BASE) -> float:
    """The share of the arm's runs' wall-clock spent evaluating (each evaluation's wall_s less that of the train
    record logged just before it), over all its runs."""
    spent = total = 0.0
    for run in compare.arm_runs(arm).values():
        before = 0.0
        for r in rundata.records(run):
            if r["kind"] == "train":
                before = r["wall_s"]
            elif r["kind"] == "eval":
                spent += r["wall_s"] - before
        total += max(r.get("wall_s", 0.0) for r in rundata.records(run))
    return spent / total


def ms_per_agent_step() -> tuple[float, str]:
    """`fast`'s ms per agent step and the machine, as the results index gives them: its median seed's rerun
    alone on one machine (the extensions plan's median_rerun)."""
    run = settings("extensions")["median_rerun"]
    return rundata.learning_ms_per_step(run), f"{run} on {rundata.machine(run)}"


def sampling_variance(run: str, budget: int) -> float:
    """The variance eval_auc has from the evaluations' games alone: the mean over its K evaluations of each one's
    sample variance over its episodes / episodes, over K."""
    evals = metrics.schedule(run, budget)
    return float(sum(np.var(e["returns"], ddof=1) / len(e["returns"]) for e in evals) / len(evals) ** 2)


def games_share(budget: int) -> tuple[float, float]:
    """(share of eval_auc's spread across BASE's seeds that the games' sampling explains, the median standard
    error of one of BASE's evaluations up to the budget)."""
    s = spread("eval_auc", budget)
    sampling = np.mean([sampling_variance(run, budget) for run in s.runs])
    se = [
        np.std(e["returns"], ddof=1) / np.sqrt(len(e["returns"])) for r in s.runs for e in metrics.schedule(r, budget)
    ]
    return float(sampling / s.sd**2), float(np.median(se))


def eval_cost_text() -> str:
    """What benchmarks/eval_cost.py measured: the strong agent's seconds per evaluation at the fewest and most
    episodes it timed."""
    result = json.loads(EVAL_COST.read_text())
    legs = [leg for leg in result["legs"] if leg["net"] == "agent"]
    fewest, most = min(leg["episodes"] for leg in legs), max(leg["episodes"] for leg in legs)
    seconds = {e: np.median([leg["seconds"] for leg in legs if leg["episodes"] == e]) for e in (fewest, most)}
    return (
        f"{most} episodes took {seconds[most] / seconds[fewest]:.1f}x the wall-clock of {fewest} for "
        f"{result['args']['agent']} on {describe(result['machine'])}"
    )


def cost_hours(s: Spread, pairs: float, ms: float, share: float) -> float:
    """Hours of one machine for `pairs` pairs (two runs each) to the budget: learning at `ms` per agent step,
    plus the evaluations' share of the wall-clock where the metric reads evaluations."""
    learning = 2 * pairs * s.budget * ms / 1000 / 3600
    return learning / (1 - share) if s.metric.from_evals else learning


def rows() -> list[tuple[Spread, dict, float]]:
    """(spread, the rule's rates at the effect, hours to decide) for each metric and budget that BASE gives."""
    ms, _ = ms_per_agent_step()
    share = eval_share()
    out = []
    for budget in BUDGETS:
        for name in metrics.METRICS:
            try:
                s = spread(name, budget)
            except MetricError:
                continue
            rates = compare.decided_rates(s.effect, np.sqrt(2) * s.sd)
            out.append((s, rates, cost_hours(s, s.pairs_needed, ms, share)))
    return out


def primary(table: list[tuple[Spread, dict, float]] | None = None) -> Spread:
    """The metric and budget that decide a 25% effect in the fewest machine-hours (one-look pairs needed), of
    `table` (rows()) where the caller has it already."""
    return min(table or rows(), key=lambda row: row[2])[0]


def noise_table() -> str:
    ms, machine = ms_per_agent_step()
    lines = [
        "| metric | budget | `fast`: mean +- sd (seeds) | pooled sd: seeds (arms) | 25% effect | CV (sd / level) "
        f"| pairs for 80% power (paired t, one look) | hours for them, {ms:.1f} ms per agent step | the rule: "
        "finds it within 10 pairs (mean pairs used) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    table = rows()
    for s, rates, hours in table:
        mean, sd, pooled, effect = (
            metrics.text(s.metric, x) for x in (s.base.mean(), s.base.std(ddof=1), s.pooled_sd, s.effect)
        )
        lines.append(
            f"| {s.metric.name} | {s.budget // 1000}k | {mean} +- {sd} ({len(s.base)}) | {pooled}: {s.seeds} "
            f"({len(s.arms)}) | {effect} | {s.cv:.2f} | {s.pairs_needed} | "
            f"{hours:.0f} | {rates['a']:.0%} ({rates['pairs']:.1f}) |"
        )
    best = primary(table)
    null = compare.decided_rates(0.0, 1.0)
    share, se = games_share(BUDGETS[0])
    notes = [
        "CV and pairs use the larger of `fast`'s sd and the pooled one. The rule calls identical arms different in "
        f"{null['a'] + null['b']:.1%} of simulated sequences, whatever the metric (a t interval does not depend on "
        "the scale).",
        f"Fewest machine-hours to decide a 25% effect: **{best.metric.name} to {best.budget // 1000}k agent steps**, "
        + (
            "the metric and budget `compare` uses unless told (studies/compare.py)."
            if (best.metric.name, best.budget) == (compare.PRIMARY_METRIC, compare.BUDGET)
            else f"not what `compare` uses unless told ({compare.PRIMARY_METRIC} to {compare.BUDGET // 1000}k): "
            "change studies/compare.py."
        ),
        "train_auc reads the policy as it trained, exploration included: a recipe that anneals epsilon sooner "
        "scores higher there at the same greedy skill, so where two recipes explore differently eval_auc is the "
        "fairer one (`--metric eval_auc`).",
        f"Of the variance of eval_auc at {BUDGETS[0] // 1000}k that the table plans with, the evaluations' own "
        f"games explain {share:.0%}: one evaluation of `fast` (10 episodes) has a median standard error of "
        f"{se:.1f} points, but a run's eval_auc averages its evaluations, so more episodes "
        "per evaluation would narrow it little; the seeds' own spread is what costs pairs. And they cost about in "
        f"proportion: {eval_cost_text()} ([docs/eval-cost.md](../docs/eval-cost.md)).",
        f"Hours: two runs a pair at {ms:.1f} ms per agent step, `fast`'s learning pace ({machine}; the results "
        f"index's figure), plus, for a metric that reads evaluations, the {eval_share():.0%} of `fast`'s runs' "
        "wall-clock that went to evaluating (10 episodes every 25k).",
    ]
    return "\n".join(lines) + "\n\n" + "\n\n".join(notes)


@cache
def planned_comparisons() -> tuple[dict, ...]:
    return tuple(tomllib.loads(COMPARISONS.read_text())["compare"])


def verdict_table() -> str:
    rows = [
        compare.table_row(compare.paired(spec["a"], spec["b"], spec["metric"], spec["budget"], spec.get("seeds")))
        for spec in planned_comparisons()
    ]
    return "\n".join([compare.TABLE_HEAD, *rows])


def block() -> str:
    rule = compare.RULE
    return (
        "### Noise and power, from the committed seeds\n\n"
        + noise_table()
        + "\n\n### The comparisons, re-judged on paired seeds\n\n"
        + f"Each row: `python studies/lab.py compare A B --metric M --budget N`. The rule, fixed in advance: looks "
        f"at {rule.min_pairs} to {rule.max_pairs} pairs in seed order, a {1 - rule.look_alpha:.2%} t interval of "
        "the mean difference at each (identical arms called different in about 5% of simulated sequences, over "
        "all looks); the first that excludes 0 decides. The committed runs evaluated on their own seeds "
        "(eval_seeds per_run), so these pairs share their training seed only.\n\n" + verdict_table() + "\n"
    )


def build() -> list:
    text = PAGE.read_text()
    if not BLOCK.search(text):
        raise MetricError(f"{PAGE.relative_to(ROOT)} has no <!-- noise:begin --> ... <!-- noise:end --> block")
    out = pages.output(PAGE)
    out.write_text(BLOCK.sub(lambda m: m.group(1) + block() + m.group(3), text))
    return [out]
