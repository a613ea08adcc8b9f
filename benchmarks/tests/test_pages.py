"""Every benchmark page is what its committed JSON gives: each script's render-only path (`--from-json`, or
trajectory_match.py's command from its page) writes the page again into a temporary folder, and a page edited by
hand, or left behind by a change to the template or the data, differs. Nothing is measured."""

from __future__ import annotations

import importlib
import shlex
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1]
ROOT = BENCHMARKS.parent
# The scripts import each other as top-level modules (`from throughput import ...`), as they do when run.
sys.path.insert(0, str(BENCHMARKS))

# page: (script, its render-only arguments, where the page goes: a flag taking a path, or the module's constant)
PAGES = {
    "docs/benchmarks.md": ("throughput", ["--from-json"], "--markdown"),
    "docs/seeds.md": ("seeds", ["--from-json"], "--page"),
    "docs/pinned-pairs.md": ("pinned_pairs", ["--from-json"], "--page"),
    "docs/eval-cost.md": ("eval_cost", ["--from-json"], "--page"),
    "docs/extensions-cost.md": ("extensions_cost", ["--from-json"], "PAGE"),
    "docs/step-budget.md": ("step_budget", ["--from-json"], "--markdown"),
    "docs/sum-tree.md": ("sum_tree", ["--from-json"], "PAGE"),
    "docs/update-tests.md": ("mutation_check", ["--from-json"], "DEFAULT_OUT"),
    "docs/reproducibility.md": ("trajectory_match", None, "PAGE"),
}


def command_on(page: Path) -> list[str]:
    """trajectory_match.py's arguments, from the command its page opens with (the runs it compared)."""
    command = page.read_text().split("`")[1]
    assert command.startswith("python benchmarks/trajectory_match.py "), f"{page} does not open with its command"
    return shlex.split(command)[2:]


@pytest.mark.parametrize("page", PAGES)
def test_every_benchmark_page_regenerates_unchanged_from_its_committed_json(page, tmp_path, monkeypatch):
    name, args, target = PAGES[page]
    committed = ROOT / page
    args = command_on(committed) if args is None else args
    command = shlex.join(["python", f"benchmarks/{name}.py", *args])
    out = tmp_path / committed.name
    script = importlib.import_module(name)
    if target.startswith("--"):
        args = [*args, target, str(out)]
    else:
        monkeypatch.setattr(script, target, out if isinstance(getattr(script, target), Path) else str(out))
    monkeypatch.chdir(ROOT)  # trajectory_match.py names its runs by their paths from the repository root
    monkeypatch.setattr(sys, "argv", [f"benchmarks/{name}.py", *args])
    script.main()
    assert out.read_bytes() == committed.read_bytes(), (
        f"{page} differs from what `{command}` writes from the committed data; regenerate and commit it, or find "
        "what changed the data or the template"
    )
