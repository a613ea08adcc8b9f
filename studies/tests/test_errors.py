"""The lab answers a name its plans lack in one line, as train.py answers a bad flag: `error: ...` on stderr,
exit status 2, naming what there is (the study's runs where the study exists, else the studies), no traceback; and
`pair` starts two runs pinned to a core each, or says in one line why not."""

from __future__ import annotations

import subprocess
import sys

import pytest

from studies import lab, plans, rundata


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


def test_pair_starts_two_runs_each_pinned_to_its_own_core(monkeypatch, tmp_path):
    started = []

    class Started:
        def __init__(self, cmd, **how):
            started.append((cmd, how))
            self.pid = 100 + len(started)

    monkeypatch.setattr(lab.subprocess, "Popen", Started)
    monkeypatch.setattr(lab.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(lab, "ROOT", tmp_path)  # the runs' logs
    monkeypatch.setattr(rundata, "READ_LIVE", False)
    a, b = plans.find("extensions/fast-s4"), plans.find("data_efficient/warm2k-rr2-s3")
    assert lab.start_pair(a, b) == [101, 102]
    assert [cmd[:6] for cmd, _ in started] == [["nice", "-n", "10", "taskset", "-c", core] for core in ("0", "1")]
    assert [cmd[-2:] for cmd, _ in started] == [["run", "extensions/fast-s4"], ["run", "data_efficient/warm2k-rr2-s3"]]
    assert all(how["start_new_session"] and how["cwd"] == tmp_path for _, how in started)
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["fast-s4.log", "warm2k-rr2-s3.log"]


@pytest.mark.parametrize(
    "a, b, message",
    [
        ("extensions/fast-s4", "extensions/fast-s4", "pair needs two runs; fast-s4 was named twice"),
        ("extensions/fast-s0", "extensions/fast-s4", "fast-s0 is done at 300,000 agent steps"),
    ],
)
def test_pair_refuses_what_it_cannot_start_in_one_line(monkeypatch, a, b, message):
    monkeypatch.setattr(rundata, "READ_LIVE", False)
    with pytest.raises(plans.PlanError, match=message):
        lab.start_pair(plans.find(a), plans.find(b))
