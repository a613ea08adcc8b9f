"""The falls probe (studies/falls.py): where the paddle is read from a frame, the return-to-go, and the figures that
set a probe's lost games against its won ones."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from jax_ddqn import replay
from jax_ddqn.config import preset
from studies import falls, figures


def frame_with_paddle(rows: range, width: int = 42, height: int = 42, border: bool = True) -> np.ndarray:
    frame = np.full((height, width), 87, np.uint8)  # the background
    lo = int(falls.PADDLE_COLUMNS[0] * width / 160)
    frame[rows.start : rows.stop, lo : lo + 2] = 147
    frame[5, 4:6] = 147  # the other paddle, left, is not read
    if border:
        frame[-1, :] = 236  # a border drawn all across is left out
    return frame


def test_paddle_rows_reads_the_right_hand_paddles_centre_and_nan_without_one():
    frames = np.stack([frame_with_paddle(range(10, 14)), frame_with_paddle(range(30, 34)), frame_with_paddle(range(0))])
    got = falls.paddle_rows(frames)
    assert got[:2].tolist() == [11.5, 31.5]
    assert np.isnan(got[2])


def test_paddle_rows_is_not_fooled_by_the_other_paddle_or_a_border_at_any_width():
    for width in (42, 84, 160):
        frame = frame_with_paddle(range(20, 24), width=width, height=width)
        assert falls.paddle_rows(frame[None])[0] == 21.5, width


@given(st.lists(st.floats(-1, 1), min_size=1, max_size=40), st.floats(0.0, 1.0))
def test_return_to_go_matches_the_sum_it_names(rewards, gamma):
    rewards = np.array(rewards)
    expected = [sum(gamma**k * r for k, r in enumerate(rewards[t:])) for t in range(len(rewards))]
    got = falls.discounted_returns(rewards, np.zeros(len(rewards)), gamma)  # as the probe calls it: one whole game
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)


def game(returned: float, top: float, bottom: float, down: int, gap: float, q: float, g: float) -> dict:
    actions = {"NOOP": 10, "FIRE": 10, "RIGHT": 10, "LEFT": down, "RIGHTFIRE": 10, "LEFTFIRE": 10}
    return dict(
        returned=returned,
        length=800,
        actions=actions,
        mean_max_q=q,
        mean_action_gap=gap,
        mean_return_to_go=g,
        paddle_at_top=top,
        paddle_at_bottom=bottom,
        paddle_mean_row=20.0,
    )


@pytest.fixture
def probe(tmp_path, monkeypatch):
    monkeypatch.setattr(figures, "ROOT", tmp_path)
    (tmp_path / "studies" / "s" / "probes").mkdir(parents=True)

    def write(games: list[dict]) -> str:
        (tmp_path / "studies" / "s" / "probes" / "p.json").write_text(json.dumps(dict(games=games)))
        return "s/probes/p.json"

    return write


def test_the_split_says_every_lost_game_lies_beyond_every_won_one_only_when_it_does(probe):
    path = probe([game(-21, 0.1, 0.5, 40, 0.15, 0.9, -3.0), game(20, 0.1, 0.1, 10, 0.04, 1.2, 1.0)])
    rows = figures.render(f"[[fallssplit {path}]]", "t").splitlines()
    assert rows[0].startswith("| per game | the 1 lost (-15 or lower) | the 1 won |")
    assert (
        rows[2] == "| steps with the paddle at an edge of its range | 60% | 20% | every lost game above every won one |"
    )
    assert rows[5] == "| mean max Q | 0.90 | 1.20 | every lost game below every won one |"
    overlapping = [*[game(-21, 0.1, 0.1, 10, 0.04, 1.2, -3.0)] * 2, game(20, 0.1, 0.5, 40, 0.15, 0.9, 1.0)]
    assert "| steps with the paddle at an edge of its range | 20% | 60% | every lost game below" in figures.render(
        f"[[fallssplit {probe(overlapping)}]]", "t"
    )
    mixed = [game(-21, 0.1, 0.5, 10, 0.1, 1.0, -3.0), game(-18, 0.1, 0.1, 10, 0.1, 1.0, -3.0)]
    mixed.append(game(20, 0.1, 0.2, 10, 0.1, 1.0, 1.0))
    assert "| 20% to 60% | 30% | they overlap |" in figures.render(f"[[fallssplit {probe(mixed)}]]", "t")


def test_the_split_refuses_a_probe_without_both_kinds_of_game(probe):
    path = probe([game(20, 0.1, 0.1, 10, 0.04, 1.2, 1.0)])
    with pytest.raises(figures.FigureError, match="0 game.* at -15 or lower and 1 won: it needs both"):
        figures.render(f"[[fallssplit {path}]]", "t")


def test_the_falls_table_lists_the_games_lowest_first(probe):
    path = probe([game(20, 0.1, 0.1, 10, 0.04, 1.2, 1.0), game(-21, 0.05, 0.6, 40, 0.15, 0.9, -3.0)])
    rows = figures.render(f"[[falls {path}]]", "t").splitlines()
    assert rows[2].startswith("| -21 | 800 | 5% | 60% | 20.0 | 22% | 56% | 0.90 | -3.00 | 0.150 |")
    assert rows[3].startswith("| 20 | 800 | 10% | 10% |")


def test_replay_regions_count_each_written_slot_by_its_paddle_and_its_points(monkeypatch):
    """Three slots of two lanes, two of them written: the paddle at the top (a point lost), in the middle (a point
    won), at the bottom (nothing), and a reset step (not valid); the slot never written, a lost point at the top,
    does not count either."""
    c = preset("tiny")
    frames = np.stack([frame_with_paddle(range(r, r + 4)) for r in (0, 18, 36, 18, 0, 0)]).reshape(3, 2, 42, 42)
    buffer = replay.for_config(c)._replace(
        frames=frames,
        reward=np.array([[-1.0, 1.0], [0.0, -1.0], [-1.0, -1.0]], np.float32),
        valid=np.array([[True, True], [True, False], [True, True]]),
        size=np.int32(2),
    )
    monkeypatch.setattr(falls.checkpoint, "read_meta", lambda ckpt: {"has_replay": True})
    monkeypatch.setattr(falls.checkpoint, "restore_replay", lambda ckpt, template, put: buffer)
    got = falls.replay_regions(c, None, top=1.5, bottom=37.5)
    assert got == {
        "top": dict(transitions=1, lost=1, won=0),
        "middle": dict(transitions=1, lost=0, won=1),
        "bottom": dict(transitions=1, lost=0, won=0),
        "all": dict(transitions=3, lost=1, won=1),
    }
    monkeypatch.setattr(falls.checkpoint, "read_meta", lambda ckpt: {"has_replay": False})
    assert falls.replay_regions(c, None, top=1.5, bottom=37.5) is None


def test_the_replay_figure_writes_each_region_and_refuses_a_probe_without_one(probe):
    path = probe([])
    with pytest.raises(figures.FigureError, match="counted no replay"):
        figures.render(f"[[fallsreplay {path}]]", "t")
    held = {r: dict(transitions=1000 * (i + 1), lost=i, won=10 * i) for i, r in enumerate(("top", "middle", "bottom"))}
    held["all"] = dict(transitions=6000, lost=3, won=30)
    (figures.ROOT / "studies" / path).write_text(json.dumps(dict(games=[], replay=held)))
    rows = figures.render(f"[[fallsreplay {path}]]", "t").splitlines()
    assert rows[2:] == ["| top | 1,000 | 0 | 0 |", "| middle | 2,000 | 1 | 10 |", "| bottom | 3,000 | 2 | 20 |",
                        "| any row | 6,000 | 3 | 30 |"]  # fmt: skip
