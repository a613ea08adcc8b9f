"""The lab answers a name its plans lack in one line, as train.py answers a bad flag: `error: ...` on stderr,
exit status 2, naming what there is (the study's runs where the study exists, else the studies), no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from studies import lab, plans


def test_a_wrong_study_is_one_line_naming_the_studies():
    done = subprocess.run(
        [sys.executable, "studies/lab.py", "run", "nosuch/run"], capture_output=True, text=True, cwd=plans.ROOT
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == f"error: no study 'nosuch'; the studies: {', '.join(plans.studies())}\n"


@pytest.mark.parametrize(
    "argv, names",
    [
        (["returns", "nosuch"], "the studies: " + ", ".join(plans.studies())),
        (["run", "breakout/nosuch"], "its runs: " + ", ".join(plans.runs("breakout"))),
        (["returns", "breakout/fast-s0"], "(fast-s0 is in extensions); its runs: breakout-s0"),
    ],
)
def test_a_wrong_run_is_one_line_naming_what_there_is(argv, names, capsys):
    assert lab.cli(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("error: ") and names in err
