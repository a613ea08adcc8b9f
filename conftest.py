"""The suite leaves the tree as it found it: tests read the tree, and only commands write it (`python
studies/lab.py report` the pages, a benchmark script its page). Where a session starts on a clean checkout (CI's
fresh clone), a file a test wrote or left behind fails the session, named by `git status --porcelain`. A tree with
edits in progress is not checked: another hand may change it while the tests run."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent
AT_START = pytest.StashKey[str | None]()


def tree_status() -> str | None:
    """`git status --porcelain` of the checkout, or None outside a git checkout."""
    try:
        done = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return done.stdout


def pytest_sessionstart(session: pytest.Session) -> None:
    if not hasattr(session.config, "workerinput"):  # the controller, not each xdist worker
        session.config.stash[AT_START] = tree_status()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if session.config.stash.get(AT_START, None) != "":
        return
    after = tree_status()
    if after:
        session.config.get_terminal_writer().line(
            f"\nerror: the test session changed the tree (tests read it; only commands write it):\n{after}", red=True
        )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
