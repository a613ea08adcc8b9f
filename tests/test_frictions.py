"""Small frictions of the first runs, one test each: the bar's speed, plotting without matplotlib, a crop's error."""

from __future__ import annotations

import sys
import tomllib
from collections import deque
from pathlib import Path

import pytest

from jax_ddqn import loop, plot
from jax_ddqn.config import ConfigError, preset

ROOT = Path(__file__).resolve().parents[1]
WARMUP_SPS, LEARNING_SPS = 1437.0, 60.0  # what a default run showed on the 2-core CPU


def test_recent_rate_follows_the_end_of_warm_up_within_its_window():
    # Host-loop-like marks: 8 agent steps a call, 10k steps of warm-up, then learning.
    t, steps = 0.0, 0
    marks = deque([(t, steps)])
    while steps < 10_000:
        t, steps = t + 8 / WARMUP_SPS, steps + 8
        assert loop.recent_rate(marks, t, steps) == pytest.approx(WARMUP_SPS)
    learning_started = t
    while t < learning_started + loop.BAR_RATE_WINDOW_S + 1.0:
        t, steps = t + 8 / LEARNING_SPS, steps + 8
        rate = loop.recent_rate(marks, t, steps)
    assert rate == pytest.approx(LEARNING_SPS)  # no warm-up step is left in the window
    # The marks kept are one window's worth (plus the base), not the run's.
    assert len(marks) <= loop.BAR_RATE_WINDOW_S * LEARNING_SPS / 8 + 2
    assert marks[0][0] <= t - loop.BAR_RATE_WINDOW_S


def test_recent_rate_spans_a_long_call_from_the_mark_before_it():
    # A compiled chunk of 1000 learning steps takes longer than the window: its rate is the chunk's alone.
    marks = deque([(0.0, 0)])
    assert loop.recent_rate(marks, 0.7, 1000) == pytest.approx(1000 / 0.7)
    assert loop.recent_rate(marks, 0.7 + 1000 / LEARNING_SPS, 2000) == pytest.approx(LEARNING_SPS)
    assert list(marks) == [(0.7, 1000), (0.7 + 1000 / LEARNING_SPS, 2000)]


def test_the_bars_sps_is_the_recent_rate_after_every_stepper_call(monkeypatch):
    # Compiled-loop chunks of 1000 agent steps; the log at 10k (end of warm-up) sets the bar's other fields.
    c = preset("tiny", progress=False)
    clock = [0.0]
    monkeypatch.setattr(loop.time, "perf_counter", lambda: clock[0])
    progress, env_steps = loop.Progress(c, runs=1, env_steps=0), 0
    for sps in [WARMUP_SPS] * 10 + [LEARNING_SPS]:
        clock[0] += 1000 / sps
        env_steps += 1000
        progress.advanced(1000, env_steps)
        assert float(progress.fields["sps"]) == pytest.approx(sps, abs=1)
    progress.show(ep=3)  # what log_if_due adds stays beside it
    clock[0] += 1000 / LEARNING_SPS
    progress.advanced(1000, env_steps + 1000)
    assert progress.fields == {"sps": "60", "ep": 3}
    assert progress.bar.postfix == "sps=60, ep=3, eta=0:00:00"  # tiny's 2k agent steps are long past


def test_the_bars_eta_is_the_learning_phases_not_the_warm_ups(monkeypatch):
    # The default run's pace: 10k agent steps of warm-up at 1437 per second, then learning at 60, in chunks of 1000.
    c = preset("fast", progress=False)
    clock = [0.0]
    monkeypatch.setattr(loop.time, "perf_counter", lambda: clock[0])
    progress, env_steps = loop.Progress(c, runs=1, env_steps=0), 0
    for sps in [WARMUP_SPS] * 10 + [LEARNING_SPS] * 3:
        clock[0] += 1000 / sps
        env_steps += 1000
        progress.advanced(1000, env_steps)
        if env_steps <= c.warmup_env_steps:
            assert progress.eta == "?"  # no learning yet: nothing to tell the rest by
    hours, minutes, seconds = map(int, progress.eta.split(":"))
    left = (c.total_env_steps - env_steps) / LEARNING_SPS  # 2.7 hours; tqdm's average since the start said 0.3
    assert hours * 3600 + minutes * 60 + seconds == pytest.approx(left, abs=1)
    assert progress.bar.postfix.endswith(f"eta={progress.eta}")


def test_plot_without_matplotlib_says_which_extra_brings_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    with pytest.raises(plot.PlotError) as raised:
        plot.plot_runs([tmp_path], tmp_path / "x.png")
    message = str(raised.value)
    assert "pip install -e '.[plot]'" in message
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    (requirement,) = extras["plot"]  # the extra the message names brings matplotlib, and only it
    assert requirement.startswith("matplotlib") and f"pip install '{requirement}'" in message
    for extra in ("dev", "notebooks"):  # which keep it, at the same version
        assert requirement in extras[extra]


def test_too_large_a_crop_top_is_named_with_what_is_allowed():
    # Pong's default crop drops 16 rows at the bottom: 144 at the top leaves the 50 rows the nets need.
    with pytest.raises(ConfigError, match=r"invalid crop_top=300: .* 50 of the 210 .*, so crop_top <= 144 with crop_"):
        preset("ddqn", crop_top=300)
    assert preset("ddqn", crop_top=144).crop_top == 144


def test_too_large_a_crop_bottom_is_named_with_what_is_allowed():
    with pytest.raises(ConfigError, match=r"invalid crop_bottom=200: .*, so crop_bottom <= 160 with crop_top=0$"):
        preset("tiny", crop_bottom=200)
    # Both past half: the larger is named first.
    with pytest.raises(ConfigError, match=r"invalid crop_top=90: .*, so crop_top <= 80 with crop_bottom=80$"):
        preset("tiny", crop_top=90, crop_bottom=80)
