"""What the lab's tests share: a lab in a temporary folder with one planned run started there."""

from __future__ import annotations

import json

import pytest

from studies import lab, plans, rundata


@pytest.fixture
def live_run(tmp_path, monkeypatch):
    """A lab in tmp_path (its studies/ and runs/), and a function that plans run NAME of study s (2,000 agent steps,
    evaluated every 500; `fields` as plan.toml's) and starts its live directory: config.json, and metrics.jsonl at
    1,000 agent steps."""
    monkeypatch.setattr(plans, "LAB", tmp_path / "studies")
    monkeypatch.setattr(plans, "LIVE", tmp_path / "runs/studies")
    monkeypatch.setattr(lab, "ROOT", tmp_path)

    def start(name: str, **fields) -> plans.RunPlan:
        run = plans.RunPlan("s", name, ("--seed", "0"), 2_000, 500, **fields)
        monkeypatch.setattr(rundata, "find", lambda _: run)
        run.live.mkdir(parents=True)
        (run.live / "config.json").write_text(json.dumps({"config": {"seed": 0}}))
        (run.live / "metrics.jsonl").write_text(json.dumps({"kind": "train", "env_step": 1_000}) + "\n")
        return run

    return start
