"""The markdown pages hold together: every relative link resolves, and every file under docs/ is linked from a page.

Reads files only; imports nothing from the project, the studies or the benchmarks.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".git", ".venv", ".ci-venv", "runs", "node_modules", "__pycache__", ".pytest_cache", ".ipynb_checkpoints"}

# `[text](target)` and `![alt](target)`, an optional "title" after the target; `[name]: target` definitions; <img src>.
INLINE = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
DEFINITION = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.MULTILINE)
IMG_SRC = re.compile(r"<img\b[^>]*\bsrc=[\"']([^\"']+)[\"']", re.IGNORECASE)
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(?!`).*?(?<!`)\1(?!`)", re.DOTALL)
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.MULTILINE)
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto:, ...


def repo_files(*pathspecs: str) -> list[Path]:
    """Files git would commit here (tracked, or new and not ignored) that exist now; a walk where git is absent."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z", "--", *pathspecs],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return walk(*pathspecs)
    names = sorted({name for name in out.decode().split("\0") if name})
    return [ROOT / name for name in names if (ROOT / name).is_file()]


def walk(*pathspecs: str) -> list[Path]:
    found = []
    for top, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in SKIP_DIRS]
        for name in files:
            rel = (Path(top) / name).relative_to(ROOT)
            if any(rel.match(spec) or rel.as_posix().startswith(spec.rstrip("/") + "/") for spec in pathspecs):
                found.append(ROOT / rel)
    return sorted(found)


def markdown_pages() -> list[Path]:
    return [p for p in repo_files("*.md") if not set(p.relative_to(ROOT).parts) & SKIP_DIRS]


def link_targets(text: str) -> list[str]:
    """Every link target in a page, code blocks and code spans left out (they show syntax, not links)."""
    prose = CODE_SPAN.sub("", FENCE.sub("", text))
    return [m.group(1) for pattern in (INLINE, DEFINITION, IMG_SRC) for m in pattern.finditer(prose)]


def relative_links(page: Path) -> list[tuple[str, Path]]:
    """(link as written, the path it names) for each relative link of `page`; web links and bare anchors skipped."""
    links = []
    for target in link_targets(page.read_text(encoding="utf-8")):
        if SCHEME.match(target) or target.startswith("#"):
            continue
        path = unquote(target.split("#", 1)[0].split("?", 1)[0])
        links.append((target, (ROOT / path.lstrip("/")) if path.startswith("/") else (page.parent / path)))
    return links


def anchors(page: Path) -> set[str]:
    """The heading anchors GitHub gives a page: lower case, punctuation dropped, spaces to hyphens, repeats numbered."""
    seen: dict[str, int] = {}
    for heading in HEADING.findall(FENCE.sub("", page.read_text(encoding="utf-8"))):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        seen[slug] = seen.get(slug, -1) + 1
        if seen[slug]:
            seen[f"{slug}-{seen[slug]}"] = 0
    return set(seen)


def rel(path: Path) -> str:
    return os.path.relpath(path, ROOT)


def test_every_relative_link_in_every_page_resolves():
    broken = [
        f"{rel(page)}: ({target}) -> {rel(path)} does not exist"
        for page in markdown_pages()
        for target, path in relative_links(page)
        if not path.exists()
    ]
    assert not broken, f"{len(broken)} broken relative link(s):\n" + "\n".join(broken)


def test_every_anchor_into_a_page_names_one_of_its_headings():
    broken = []
    for page in markdown_pages():
        text = page.read_text(encoding="utf-8")
        own = [(t, page) for t in link_targets(text) if t.startswith("#")]
        for target, path in [*own, *relative_links(page)]:
            if "#" in target and path.suffix == ".md" and path.is_file():
                anchor = unquote(target.split("#", 1)[1])
                if anchor and anchor not in anchors(path):
                    broken.append(f"{rel(page)}: ({target}) -> no heading #{anchor} in {rel(path)}")
    assert not broken, f"{len(broken)} link(s) to a missing heading:\n" + "\n".join(broken)


def test_every_file_under_docs_is_linked_from_a_page():
    linked = {
        path.resolve()
        for page in markdown_pages()
        for _, path in relative_links(page)
        if path.resolve() != page.resolve()
    }
    orphans = [rel(f) for f in repo_files("docs/") if f.resolve() not in linked]
    assert not orphans, f"{len(orphans)} file(s) under docs/ that no page links to:\n" + "\n".join(orphans)


def test_the_link_finder_sees_links_and_skips_code():
    text = (
        'See [a](x.md#part), ![pic](img/p.png "title") and [web](https://example.com).\n'
        '`[not](code.md)`\n```\n[nor](fenced.md)\n```\n[ref]: defs/page.md\n<img src="raw.png">\n'
    )
    assert sorted(link_targets(text)) == sorted(
        ["x.md#part", "img/p.png", "https://example.com", "defs/page.md", "raw.png"]
    )


def test_anchors_follow_githubs_heading_slugs(tmp_path):
    page = tmp_path / "p.md"
    page.write_text(
        "# Replay: add (batch 32)\n## `--num-seeds S`, one\n```\n# not a heading\n```\n## Notes\n## Notes\n"
    )
    assert anchors(page) == {"replay-add-batch-32", "--num-seeds-s-one", "notes", "notes-1"}
