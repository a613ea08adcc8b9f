"""Every generated page is what the committed runs give: `python studies/lab.py report` rewrites each study's
page, each shipped agent's, the results index and the README's table, and a page edited by hand, or left behind
by a change to the data or the code, differs. The test renders them into a temporary folder and compares: only
`report` writes the tree."""

from __future__ import annotations

from studies import lab, pages, rundata


def test_every_generated_page_regenerates_unchanged_from_the_committed_data(tmp_path, monkeypatch):
    monkeypatch.setattr(rundata, "READ_LIVE", False)  # the committed copies, not a run training here
    monkeypatch.setattr(pages, "OUT", tmp_path)
    written = lab.report()
    outside = [str(p) for p in written if not p.is_relative_to(tmp_path)]
    assert not outside, f"the report wrote into the tree, not its output folder: {outside}"
    rendered = [p.relative_to(tmp_path) for p in written]
    new = [str(p) for p in rendered if not (lab.ROOT / p).is_file()]
    changed = [
        str(p)
        for p in rendered
        if p.suffix in (".md", ".json")
        and (lab.ROOT / p).is_file()
        and (tmp_path / p).read_bytes() != (lab.ROOT / p).read_bytes()
    ]
    assert not new, f"the report writes pages that are not in the repository: {new}"
    assert not changed, (
        f"these pages differ from what `python studies/lab.py report --committed` writes from the committed data: "
        f"{changed}; regenerate and commit them, or find what changed the data or the code"
    )
