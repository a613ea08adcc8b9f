"""The shipped agents' pages: pretrained/NAME/README.md is built from pretrained/NAME/page.md, every figure in it a
placeholder (studies/figures.py) read from the agent's own files (eval.json, eval-protocols.json, metrics.jsonl)."""

from __future__ import annotations

from pathlib import Path

from studies import figures, pages
from studies.plans import ROOT


def build() -> list[Path]:
    """Every pretrained/NAME/README.md that has a page.md beside it."""
    written = []
    for template in sorted((ROOT / figures.AGENTS).glob("*/page.md")):
        where = str(template.relative_to(ROOT))
        page = pages.output(template.with_name(pages.PAGE))
        header = pages.GENERATED.format(sources=f"{where} and the agent's files (eval.json, eval-protocols.json)")
        page.write_text(header + figures.render(template.read_text(), where))
        written.append(page)
    return written
