"""The shipped Pong agent: it loads, its files belong together, and it plays as well as its eval.json says."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from jax_ddqn import checkpoint
from jax_ddqn.evaluate import evaluate, load_agent
from jax_ddqn.run_log import read_metrics

AGENT = Path(__file__).resolve().parents[1] / "pretrained" / "pong"


@pytest.fixture(scope="module")
def shipped():
    assert AGENT.is_dir(), "the README promises an agent in pretrained/pong"
    return load_agent(AGENT)


def test_checkpoint_is_the_best_evaluation_of_the_shipped_curve(shipped):
    c, _, ckpt = shipped
    meta = checkpoint.read_meta(ckpt)
    run_config = json.loads((AGENT / "config.json").read_text())["config"]
    assert meta["config"] == run_config and c.game == "pong"
    evals = [r for r in read_metrics(AGENT) if r["kind"] == "eval"]
    at_ckpt = [e for e in evals if e["env_step"] == meta["env_steps"]]
    assert len(at_ckpt) == 1 and at_ckpt[0]["mean"] == meta["counters"]["best_eval_mean"]
    assert at_ckpt[0]["mean"] == max(e["mean"] for e in evals[: evals.index(at_ckpt[0]) + 1])


def test_shipped_agent_scores_what_its_eval_json_records(shipped):
    """eval.json was written by `python -m jax_ddqn.evaluate pretrained/pong --episodes 10 --eps 0.01`; rerun it."""
    c, params, ckpt = shipped
    recorded = json.loads((AGENT / "eval.json").read_text())
    assert Path(recorded["checkpoint"]).name == ckpt.name
    assert (recorded["episodes"], recorded["eps"]) == (10, 0.01)
    again = evaluate(c, params, episodes=10, eps=0.01, seed=recorded["seed"])
    # Same seed: the episodes replay closely (float summation order may differ across jaxlibs).
    assert abs(again["mean"] - recorded["mean"]) <= 1.0
    assert again["mean"] >= 18.0  # the Pong issue's bar for the shipped agent
