"""Every generated page is what the committed runs give: `python studies/lab.py report` rewrites each study's
page, each shipped agent's, the results index and the README's table, and a page edited by hand, or left behind
by a change to the data or the code, differs. The test puts every file back as it found it."""

from __future__ import annotations

from pathlib import Path

from studies import lab, rundata


def snapshot() -> dict[Path, bytes]:
    """Every file the report may write: the lab's pages, data and pictures, the shipped agents' pages, the README."""
    files = [lab.ROOT / "README.md", *(p for p in (lab.ROOT / "studies").rglob("*") if p.is_file())]
    files += (lab.ROOT / "pretrained").glob("*/README.md")
    return {p: p.read_bytes() for p in files if "runs" not in p.relative_to(lab.ROOT).parts}


def test_every_generated_page_regenerates_unchanged_from_the_committed_data(monkeypatch):
    monkeypatch.setattr(rundata, "READ_LIVE", False)  # the committed copies, not a run training here
    before = snapshot()
    try:
        written = lab.report()
        new = [str(p.relative_to(lab.ROOT)) for p in written if p not in before]
        changed = [
            str(p.relative_to(lab.ROOT))
            for p in written
            if p in before and p.suffix in (".md", ".json") and p.read_bytes() != before[p]
        ]
    finally:
        for p, data in before.items():
            p.write_bytes(data)
        for p in locals().get("written", []):
            if p not in before:
                p.unlink()
    assert not new, f"the report writes pages that are not in the repository: {new}"
    assert not changed, (
        f"these pages differ from what `python studies/lab.py report` writes from the committed data: {changed}; "
        "regenerate and commit them, or find what changed the data or the code"
    )
