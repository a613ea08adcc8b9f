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
