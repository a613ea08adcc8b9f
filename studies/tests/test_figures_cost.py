"""The `cost` figure: an extension's cost per update over plain Double DQN's, read from
benchmarks/results/extensions-cost.json as docs/extensions-cost.md's "x plain" column writes it."""

from __future__ import annotations

import json
import re

import pytest

from studies import figures

DEFAULT = "a3c42 42x42 batch 32 (default preset)"


def row(variant: str, over_plain: float, case: str = DEFAULT) -> dict:
    return dict(case=case, variant=variant, over_plain=over_plain)


@pytest.fixture
def cost_json(tmp_path, monkeypatch):
    """A results file of two runs, as `extensions_cost.py --add` leaves it; the figure reads it."""
    path = tmp_path / "extensions-cost.json"
    runs = [
        {"rows": [row("plain Double DQN", 1.0), row("noisy", 1.048), row("prioritized (alpha 0.6)", 1.0323)]},
        {"rows": [row("plain Double DQN", 1.0), row("layer norm", 1.3417), row("layer norm", 1.1439, "nature 84")]},
    ]
    path.write_text(json.dumps({"runs": runs}))
    monkeypatch.setattr(figures, "EXTENSIONS_COST", path)
    return path


def test_cost_renders_the_ratio_of_the_run_that_holds_the_variant(cost_json):
    text = "[[cost noisy a3c42]], [[cost prioritized a3c42]], [[cost layer_norm a3c42]], [[cost layer_norm nature]]"
    assert figures.render(text, "t") == "1.05, 1.03, 1.34, 1.14"
    assert figures.render("[[cost plain a3c42 2]]", "t") == "1.00"


def test_cost_refuses_an_unknown_variant_or_case_naming_it_and_a_variant_in_several_runs(cost_json):
    with pytest.raises(figures.FigureError, match=r"t: \[\[cost dueling a3c42\]\]: .* no variant 'dueling' in case"):
        figures.render("[[cost dueling a3c42]]", "t")
    with pytest.raises(figures.FigureError, match="no case 'atari'; it has: a3c42 42x42"):
        figures.render("[[cost noisy atari]]", "t")
    with pytest.raises(figures.FigureError, match="is in runs 1, 2 of extensions-cost.json: name one"):
        figures.render("[[cost plain a3c42]]", "t")
    with pytest.raises(figures.FigureError, match="run 2 of extensions-cost.json has no 'noisy'"):
        figures.render("[[cost noisy a3c42 2]]", "t")


def test_cost_renders_what_the_committed_page_shows():
    """Against the committed data: each variant's figure is its row's "x plain" on docs/extensions-cost.md."""
    page = (figures.ROOT / "docs" / "extensions-cost.md").read_text()
    table = re.findall(r"^\| (.+?) \| (\d+) \| (.+?) \| [\d.]+ \| [\d.]+ \| ([\d.]+) \(", page, re.M)
    assert table, "docs/extensions-cost.md has no table rows the test can read"
    for case, run, variant, shown in table:
        words = variant.replace(" ", "_")
        assert figures.render(f"[[cost {words} {case.split()[0]} {run}]]", "t") == shown, (case, run, variant)
