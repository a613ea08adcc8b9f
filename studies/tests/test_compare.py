"""The lab's comparison (studies/compare.py) and metrics (studies/metrics.py): the rule's error rates on synthetic
arms against their stated values and an independent power formula, each metric against the committed records
read directly, and one clear line for every input that does not pair."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from studies import compare, metrics, noise, rundata
from studies.metrics import MetricError
from studies.plans import ROOT

SEQUENCES = 20_000  # synthetic sequences per rate: a binomial standard error of at most 0.35 points


def test_the_rules_interval_is_the_t_interval_of_the_mean_difference():
    diffs = np.array([1.0, 3.0, -0.5, 2.0])
    lo, hi = compare.t_interval(diffs, 0.05)
    ref = stats.t.interval(0.95, 3, loc=diffs.mean(), scale=stats.sem(diffs))
    np.testing.assert_allclose((lo, hi), ref)


def test_identical_arms_are_called_different_in_about_5_percent_of_sequences():
    """The stated rate over up to eight looks, on fresh synthetic draws; and the adjustment is what holds it: a
    95% interval at every look would call identical arms different about 17% of the time."""
    null = compare.decided_rates(0.0, 1.0, sequences=SEQUENCES, seed=11)
    assert 0.04 <= null["a"] + null["b"] <= 0.06
    assert abs(null["a"] - null["b"]) < 0.015  # neither arm favoured
    naive = compare.decided_rates(0.0, 1.0, compare.Rule(look_alpha=0.05), sequences=SEQUENCES, seed=11)
    assert naive["a"] + naive["b"] > 0.14


def test_the_simulated_power_of_one_look_is_the_noncentral_t_power():
    """With min_pairs = max_pairs = n the rule is one paired t-test at look_alpha: its simulated power must be
    the closed form's, so the sequential rates the page states are computed by a simulation that can be trusted."""
    n, effect, sd = 6, 0.8, 1.0
    rule = compare.Rule(min_pairs=n, max_pairs=n)
    simulated = compare.decided_rates(effect, sd, rule, sequences=SEQUENCES, seed=12)["a"]
    crit = stats.t.ppf(1 - rule.look_alpha / 2, n - 1)
    exact = stats.nct.sf(crit, n - 1, effect / sd * np.sqrt(n))
    assert abs(simulated - exact) < 0.015
    assert noise.pairs_for_power(effect, sd) == next(
        k
        for k in range(2, 50)
        if stats.nct.sf(stats.t.ppf(0.975, k - 1), k - 1, effect / sd * np.sqrt(k))
        + stats.nct.cdf(-stats.t.ppf(0.975, k - 1), k - 1, effect / sd * np.sqrt(k))
        >= 0.8
    )


def test_a_planted_25_percent_effect_is_found_at_the_power_the_page_states():
    """At the primary metric's measured spread, a 25% effect: fresh draws find it at the rate the lab page's
    table gives (its own seed), within the simulation's error."""
    s = noise.spread(compare.PRIMARY_METRIC, compare.BUDGET)
    stated = compare.decided_rates(s.effect, np.sqrt(2) * s.sd)["a"]
    fresh = compare.decided_rates(s.effect, np.sqrt(2) * s.sd, sequences=SEQUENCES, seed=13)["a"]
    assert abs(stated - fresh) < 0.02
    assert compare.decided_rates(-s.effect, np.sqrt(2) * s.sd, sequences=SEQUENCES, seed=13)["b"] == pytest.approx(
        fresh, abs=0.02
    )  # the same effect in B's favour is found as often


def test_the_rule_decides_at_the_first_look_that_excludes_zero():
    clear = [5.0, 5.1, 4.9, -30.0, -30.0]  # decided at 3 pairs; what came after does not undo it
    assert compare.decide(clear) == compare.Verdict("A", 3, compare.t_interval(np.array(clear[:3]), 0.0115))
    assert compare.decide([-x for x in clear]).decided == "B"
    open_ = compare.decide([1.0, -1.0, 0.5, -0.5])
    assert (open_.decided, open_.pairs) == ("", 4)
    said = open_.text("a", "b", metrics.METRICS["eval_auc"])
    assert "not resolved with 4 pairs" in said and "add a pair" in said
    ten = compare.decide([1.0, -1.0] * 6)
    assert (ten.decided, ten.pairs) == ("none", 10)
    with pytest.raises(MetricError, match="2 pair\\(s\\): the rule needs at least 3"):
        compare.decide([1.0, 2.0])


def committed_evals(run: str, study: str) -> dict[int, float]:
    path = ROOT / "studies" / study / "runs" / run / "metrics.jsonl"
    return {r["env_step"]: r["mean"] for r in map(json.loads, path.read_text().splitlines()) if r["kind"] == "eval"}


@pytest.fixture
def committed(monkeypatch):
    monkeypatch.setattr(rundata, "READ_LIVE", False)


def test_each_metric_is_what_the_committed_records_give(committed):
    evals = committed_evals("fast-s0", "extensions")
    schedule = [evals[s] for s in range(25_000, 150_001, 25_000)]
    assert metrics.eval_auc("fast-s0", 150_000) == pytest.approx(np.mean(schedule))
    assert metrics.last_evals("fast-s0", 150_000) == pytest.approx(np.mean(schedule[-3:]))
    first = min(s for s, m in evals.items() if m >= 18)
    assert metrics.steps_to_bar("fast-s0", 300_000) == first
    after = [m for s, m in evals.items() if first <= s <= 300_000]
    assert metrics.collapse("fast-s0", 300_000) == min(after)
    assert metrics.steps_to_bar("fast-s1", 150_000) == 175_000  # none by 150k: censored one period later
    path = ROOT / "studies/extensions/runs/fast-s0/metrics.jsonl"
    episodes = [r for r in map(json.loads, path.read_text().splitlines()) if r["kind"] == "episode"]
    windows = [[e["score"] for e in episodes if lo < e["env_step"] <= lo + 25_000] for lo in range(0, 150_000, 25_000)]
    # An episode ending exactly on a window's last step counts in the next window here, the earlier one there:
    # a handful of episodes, so the two agree to a small fraction of a point.
    assert metrics.train_auc("fast-s0", 150_000) == pytest.approx(np.mean([np.mean(w) for w in windows]), abs=0.2)


def test_a_paired_comparison_pairs_by_seed_and_signs_for_the_better(committed):
    c = compare.paired("data_efficient/warm2k-rr2", "extensions/fast", "steps_to_18", 150_000, [0, 1, 2])
    assert c.seeds == (0, 1, 2)
    fewer = np.array([metrics.steps_to_bar(f"fast-s{k}", 150_000) for k in range(3)]) - c.values_a
    np.testing.assert_array_equal(c.diffs, fewer)  # lower is better: positive = A took fewer steps
    text = compare.report(c)
    assert "verdict:" in text and "95% bootstrap interval" in text and "IQM A" in text


@pytest.mark.parametrize(
    "a, b, metric, budget, seeds, message",
    [
        ("nosuch/fast", "extensions/fast", "eval_auc", 150_000, None, "no study 'nosuch'"),
        ("extensions/nosuch", "extensions/fast", "eval_auc", 150_000, None, "no runs nosuch-s<seed> in extensions"),
        ("data_efficient/eps10k", "extensions/fast", "eval_auc", 150_000, None, "the arms' seed lists differ"),
        ("extensions/fast", "overestimation/ddqn", "eval_auc", 400_000, [0, 1, 2], "short of the budget 400,000"),
        ("extensions/fast", "overestimation/ddqn", "collapse", 150_000, [0, 1, 2], "no evaluation >= 18 by 150,000"),
        ("extensions/fast", "overestimation/ddqn", "auc", 150_000, None, "no metric 'auc'; metrics: eval_auc"),
        ("extensions/fast", "overestimation/ddqn", "eval_auc", 150_000, None, "the arms' seed lists differ"),
        ("extensions/fast", "overestimation/ddqn", "eval_auc", 150_000, [0, 7], "has no run of seed 7"),
        ("extensions/fast", "breakout/breakout", "eval_auc", 150_000, [0], "the arms play different games"),
    ],
)
def test_what_does_not_pair_is_refused_in_one_line(committed, a, b, metric, budget, seeds, message):
    with pytest.raises(MetricError, match=message):
        compare.paired(a, b, metric, budget, seeds)


def test_compare_command_prints_a_verdict_and_a_bad_arm_in_one_line():
    lab = [sys.executable, "studies/lab.py", "compare"]
    ok = subprocess.run([*lab, "overestimation/ddqn", "overestimation/dqn"], cwd=ROOT, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "verdict:" in ok.stdout
    bad = subprocess.run([*lab, "extensions/nosuch", "extensions/fast"], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1, bad.stderr
    assert "no runs nosuch-s<seed> in extensions; its arms:" in bad.stderr


def test_compare_defaults_to_the_metric_the_noise_table_finds_cheapest(committed):
    """The lab page's table names the metric and budget that decide a 25% effect in the fewest machine-hours;
    `compare` uses them unless told, and a change to the data that moves the cheapest fails here."""
    best = noise.primary()
    assert (best.metric.name, best.budget) == (compare.PRIMARY_METRIC, compare.BUDGET)
