"""The stability page's targets decide from the runs: met only on five seeds run to the end, missed at the first
fall below the floor after an 18 (whatever comes later), pending otherwise."""

from __future__ import annotations

import pytest

from studies import rundata
from studies.stable import report

TOTAL = 500_000


@pytest.fixture
def fake_runs(monkeypatch):
    """Runs as {name: [evaluation means every 25k]}, each run as far as its evaluations go."""
    made: dict[str, list[float]] = {}

    def evaluations(ref, kind="eval"):
        return [{"env_step": 25_000 * (k + 1), "mean": m} for k, m in enumerate(made[ref])]

    monkeypatch.setattr(rundata, "evaluations", evaluations)
    monkeypatch.setattr(rundata, "progress", lambda ref: ("partial", 25_000 * len(made[ref])))
    return made


def curve(*means: float, to: int = TOTAL) -> list[float]:
    """The means given, then each last one held to `to` agent steps."""
    return [*means, *[means[-1]] * (to // 25_000 - len(means))]


def test_five_seeds_that_hold_to_the_end_meet_it_and_four_do_not_yet(fake_runs):
    for k in range(5):
        fake_runs[f"x-s{k}"] = curve(-20, 5, 18.2, 16, 19)
    assert report.stability([f"x-s{k}" for k in range(5)], TOTAL)[1] is True
    assert report.stability([f"x-s{k}" for k in range(4)], TOTAL)[1] is None


def test_one_fall_below_the_floor_misses_it_at_once_even_if_the_seed_recovers(fake_runs):
    fake_runs["x-s0"] = curve(-20, 18.5, 14.9, 20, to=100_000)
    fake_runs["x-s1"] = curve(-20, 18.5, 15.0, 20, to=100_000)
    assert report.stability(["x-s0"], TOTAL)[1] is False
    assert report.stability(["x-s1"], TOTAL)[1] is None  # 15 is not below the floor


def test_a_seed_run_to_the_end_without_an_18_misses_it(fake_runs):
    for k in range(5):
        fake_runs[f"x-s{k}"] = curve(-20, 18, 19)
    fake_runs["x-s4"] = curve(-20, 17.9)
    assert report.stability([f"x-s{k}" for k in range(5)], TOTAL)[1] is False


def test_every_seed_at_20_by_the_end(fake_runs):
    for k in range(5):
        fake_runs[f"x-s{k}"] = curve(-20, 20.1)
    refs = [f"x-s{k}" for k in range(5)]
    assert report.every_20(refs, TOTAL)[1] is True
    fake_runs["x-s2"] = curve(-20, 19.9)
    assert report.every_20(refs, TOTAL)[1] is False
    fake_runs["x-s2"] = curve(-20, 19.9, to=300_000)  # still running: it may yet
    assert report.every_20(refs, TOTAL)[1] is None


def test_two_nets_table_judges_each_net_of_a_run_that_played_both_on_the_same_games(monkeypatch):
    """A run whose eval2 played its other net on eval's games gets a row, each net's first 18 and lowest after it;
    eval2 on other games (another seed), or the same net twice, gets none. Figures by hand."""

    def evals(kind, policy, means, seed=7):
        return [
            {"kind": kind, "env_step": 25_000 * (k + 1), "mean": m, "eps": 0.01, "sticky_action_prob": 0.0,
             "seed": seed + k, "policy": policy}
            for k, m in enumerate(means)
        ]  # fmt: skip

    data = {
        "a-s0": evals("eval", "averaged", [18.5, 19.0, 18.1]) + evals("eval2", "online", [12.0, 18.0, 3.5]),
        "b-s0": evals("eval", "online", [18.5, 19.0, 18.1]) + evals("eval2", "averaged", [9.0, 9.5, 10.0], seed=8),
        "c-s0": evals("eval", "online", [18.5, 19.0, 18.1]) + evals("eval2", "online", [9.0, 9.5, 10.0]),
    }
    monkeypatch.setattr(rundata, "records", data.__getitem__)
    monkeypatch.setattr(rundata, "progress", lambda ref: ("partial", 75_000))
    assert [r for r in data if rundata.other_net_on_same_games(r)] == ["a-s0"]
    assert report.two_nets_table(list(data)).splitlines()[2:] == [
        "| a-s0 | eps 0.01, no sticky actions, averaged net | s0: 18 at 25k, lowest after 18.1 at 75k (75k, partial) "
        "| eps 0.01, no sticky actions | s0: 18 at 50k, lowest after 3.5 at 75k (< 15) (75k, partial) |"
    ]
    assert report.two_nets_table(["b-s0", "c-s0"]) == "no run yet"
