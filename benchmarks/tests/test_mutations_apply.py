"""Every planted bug in benchmarks/mutation_check.py still applies: its original text is in its file exactly once.
A formatter's reflow or a rewrite that moves the line would otherwise leave the check reporting a mutation it can no
longer make (two did, after `ruff format` rewrapped the learner's target call)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(BENCHMARKS))

import mutation_check  # noqa: E402


@pytest.mark.parametrize("mutation", mutation_check.MUTATIONS, ids=lambda m: m.name)
def test_each_mutation_finds_its_original_once(mutation):
    text = (BENCHMARKS.parent / mutation.path).read_text()
    assert text.count(mutation.old) == 1, f"{mutation.path} holds {mutation.old!r} {text.count(mutation.old)} times"
