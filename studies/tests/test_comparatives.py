"""A comparative over runs on a page is a placeholder computed from the runs (studies/figures.py), so it cannot
stay true after a later run overtakes it: where an evaluation ranks at its step, which runs won every game, and
another study's bar as its plan states it."""

from __future__ import annotations

import pytest

from studies import figures, plans, rundata

EVALS = {  # run -> {kind: [(agent steps, mean, worst game)]}; b's eval2 plays the average on eval's games
    "a-s0": {"eval": [(25_000, 3.0, -2), (50_000, 10.0, 1)]},
    "b-s0": {"eval": [(25_000, -1.0, -9)], "eval2": [(25_000, 5.0, 2)]},
    "c-s0": {"eval": [(25_000, 3.0, -4)]},
}


@pytest.fixture
def lab(monkeypatch):
    planned = {name: plans.RunPlan("s", name, (), 100_000, 25_000) for name in EVALS}
    monkeypatch.setattr(figures, "every_run", lambda: planned)
    monkeypatch.setattr(rundata, "find", planned.__getitem__)
    monkeypatch.setattr(rundata, "progress", lambda name: ("done", 100_000))
    monkeypatch.setattr(rundata, "saved_config", lambda name: {"config": {"game": "pong"}})
    monkeypatch.setattr(rundata, "averaged_at_main_protocol", lambda name: name == "b-s0")
    monkeypatch.setattr(
        rundata,
        "evaluations",
        lambda name, kind="eval": [
            dict(env_step=s, mean=m, min=w, eps=0.01, sticky_action_prob=0.0) for s, m, w in EVALS[name].get(kind, [])
        ],
    )


def test_an_evaluation_ranks_among_every_one_at_its_step_on_its_page(lab):
    assert figures.render("[[rank2 b-s0 25k]]", "t") == (
        "the highest of the 4 evaluations at 25k on the s page (the next: a-s0's 3.0)"
    )
    assert figures.render("[[rank c-s0 25k]]", "t") == (
        "the joint 2nd highest of the 4 evaluations at 25k on the s page (the highest: b-s0's averaged net 5.0)"
    )
    assert figures.render("[[rank b-s0 25k]]", "t").startswith("the 4th highest of the 4")


def test_the_runs_that_won_every_game_before_a_step_are_listed_soonest_first(lab):
    assert figures.render("[[wonall pong 100k]]", "t") == "b-s0 at 25k, a-s0 at 50k"
    assert figures.render("[[wonall pong 50k b-s0]]", "t") == "none"
    assert figures.render("[[wonall breakout 100k]]", "t") == "none"


def test_another_studys_bar_reads_its_plan():
    target = plans.settings("sticky")["target"]
    assert figures.render("[[bar sticky target]]", "t") == (
        f">= {target['bar']:g} within {target['within'] // 1000}k agent steps at eps {target['eps']:g}, "
        f"sticky p = {target['sticky_action_prob']:g}"
    )
    with pytest.raises(figures.FigureError, match="sticky/plan.toml has no bar 'title'"):
        figures.render("[[bar sticky title]]", "t")
