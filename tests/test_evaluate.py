"""Evaluation, Q traces and discounted returns on a scripted env whose returns are known in advance."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

import jax_ddqn.evaluate as evaluate_module
from jax_ddqn import checkpoint
from jax_ddqn.config import preset
from jax_ddqn.envs import AtariEnvs
from jax_ddqn.evaluate import discounted_returns, evaluate, q_trace
from tests.conftest import ScriptedVectorEnv


def raw_return(length: int) -> float:
    """ScriptedVectorEnv's raw score over an episode of `length` steps: 5 * ((t % 3) - 1) for t = 1..length."""
    return float(sum(5.0 * ((t % 3) - 1) for t in range(1, length + 1)))


class FakeLearner(NamedTuple):
    act: object
    q_values: object


def lane_policy(params, obs, key, eps):
    """Lane i always plays action i % 4, whatever eps: the action distribution is known."""
    return jnp.arange(obs.shape[0], dtype=jnp.int32) % 4


def step_values(params, obs):
    """Q(s, a) = a + t(s), t read from the newest frame's pixels (see conftest.frame_id)."""
    t = (obs[:, -1, 0, 2].astype(jnp.float32) - 1) * 250 + obs[:, -1, 0, 3].astype(jnp.float32) - 1
    return jnp.arange(4, dtype=jnp.float32)[None, :] + t[:, None]


@pytest.fixture
def scripted(monkeypatch):
    """Route evaluate's envs and learner to a scripted env and fixed functions; returns a setter for the script."""
    script = {}

    def envs(c, num_envs, seed, *, training, sticky_action_prob=None, noop_max=None, env=None):
        env = ScriptedVectorEnv(script["lengths"][:num_envs], c.frame_stack, truncate_at=script.get("truncate_at"))
        return AtariEnvs(c, num_envs, seed, training=training, env=env)

    monkeypatch.setattr(evaluate_module, "AtariEnvs", envs)
    monkeypatch.setattr(evaluate_module, "make_learner", lambda c, n: FakeLearner(lane_policy, step_values))
    return script


def test_evaluate_reports_each_lanes_first_episode(scripted):
    """Catches: recording a later episode of a lane that finished early; lengths off by the reset step; counting
    the actions of lanes already done (or of reset steps) in the action distribution."""
    lengths = [[7, 2], [3, 9], [12], [5]]
    scripted["lengths"] = lengths
    result = evaluate(preset("tiny"), None, episodes=4, eps=0.0, seed=0)
    firsts = [lane[0] for lane in lengths]
    assert result["returns"] == [raw_return(n) for n in firsts]
    assert result["lengths"] == firsts
    np.testing.assert_allclose(result["mean"], np.mean([raw_return(n) for n in firsts]))
    assert (result["min"], result["max"]) == (min(result["returns"]), max(result["returns"]))
    total = sum(firsts)
    expected = {str(a): firsts[a] / total for a in range(4)}  # lane i plays action i
    assert result["action_distribution"] == pytest.approx(expected)


def test_q_trace_and_discounted_returns_on_a_terminal_and_a_truncated_episode(scripted):
    """Catches: rewards traced raw instead of as learned (clipped); a tail value taken after a terminal; no tail
    value after a truncation; Q read after the step instead of before it."""
    c = preset("tiny", gamma=0.9)
    scripted["lengths"] = [[5]]
    trace = q_trace(c, None, eps=0.0, seed=0)
    assert trace["rewards"].tolist() == [float(np.clip(5.0 * ((t % 3) - 1), -1, 1)) for t in range(1, 6)]
    assert trace["dones"].tolist() == [False] * 4 + [True] and trace["tail_value"] == 0.0
    np.testing.assert_allclose(trace["q"], np.arange(4)[None, :] + np.arange(5)[:, None])  # Q(s_t) for t = 0..4

    scripted.update(lengths=[[50]], truncate_at={0: [6]})
    trace = q_trace(c, None, eps=0.0, seed=0)
    assert len(trace["rewards"]) == 6 and not trace["dones"].any()
    assert trace["tail_value"] == 3.0 + 6  # max_a Q(s_6), the obs the truncation left

    returns = discounted_returns(trace["rewards"], trace["dones"], 0.9, trace["tail_value"])
    r = trace["rewards"]
    expected = [sum(0.9**k * r[t + k] for k in range(6 - t)) + 0.9 ** (6 - t) * 9.0 for t in range(6)]
    np.testing.assert_allclose(returns, expected, rtol=1e-12)


def test_discounted_returns_stop_at_each_terminal():
    """Catches: a return that runs across a terminal into the next episode; gamma applied to the first reward."""
    rewards = np.array([1.0, 0.0, 2.0, 5.0, -1.0, 3.0])
    dones = np.array([False, False, True, False, True, False])
    got = discounted_returns(rewards, dones, 0.5, tail_value=4.0)
    expected = [1 + 0.5 * 0 + 0.25 * 2, 0 + 0.5 * 2, 2.0, 5 + 0.5 * -1, -1.0, 3 + 0.5 * 4.0]
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_value_estimates_pair_each_played_step_with_its_own_return(scripted):
    """Catches: Q read for the greedy instead of the played action; steps after a lane's first episode (or its
    reset step) counted; G_t running into the lane's next episode; raw instead of learned (clipped) rewards."""
    c = preset("tiny", gamma=0.9)
    lengths = [[4, 6], [7], [3, 8]]
    scripted["lengths"] = lengths
    result = evaluate(c, None, episodes=3, eps=0.0, seed=0, value_estimates=True)
    predicted, realised = [], []
    for lane, (n, *_) in enumerate(lengths):
        predicted += [lane % 4 + t for t in range(n)]  # step_values: Q(s_t, a) = a + t; lane i plays action i
        r = [float(np.clip(5.0 * ((t % 3) - 1), -1, 1)) for t in range(1, n + 1)]
        realised += [sum(0.9**k * r[t + k] for k in range(n - t)) for t in range(n)]
    assert result["value_steps"] == sum(lane[0] for lane in lengths)
    np.testing.assert_allclose(result["q_taken_mean"], np.mean(predicted), rtol=1e-6)
    np.testing.assert_allclose(result["return_mean"], np.mean(realised), rtol=1e-12)
    np.testing.assert_allclose(result["overestimation"], np.mean(predicted) - np.mean(realised), rtol=1e-6)
    assert "q_taken_mean" not in evaluate(c, None, episodes=3, eps=0.0, seed=0)


def test_protocols_evaluates_each_standard_protocol_on_the_same_seeds(monkeypatch, tmp_path):
    """Catches: a protocol skipped or run twice; sticky actions or eps not passed through; protocols on different
    seeds (their scores would not be comparable); a table row labelled with another protocol's settings."""
    calls = []

    def fake_evaluate(c, params, *, episodes, eps, seed, noop_max=None, sticky_action_prob=None):
        calls.append((eps, sticky_action_prob, seed, episodes))
        score = 20.0 - 100 * eps - 10 * sticky_action_prob  # distinct per protocol, so a mislabelled row shows
        return dict(
            eps=eps,
            sticky_action_prob=sticky_action_prob,
            noop_max=30,
            episodes=episodes,
            mean=score,
            std=0.5,
            min=score - 1,
            max=score + 1,
        )

    asked = []
    agent = tmp_path / "agent"  # a checkpoint's meta.json, for the agent steps the JSON names
    agent.mkdir()
    (agent / "meta.json").write_text(json.dumps(dict(format_version=checkpoint.FORMAT_VERSION, env_steps=1234)))

    def fake_load_agent(path, policy=None):
        asked.append(policy)
        return preset("tiny"), None, Path(path)

    monkeypatch.setattr(evaluate_module, "load_agent", fake_load_agent)
    monkeypatch.setattr(evaluate_module, "evaluate", fake_evaluate)
    out = tmp_path / "protocols.json"
    argv = [
        str(agent),
        "--protocols",
        "--episodes",
        "30",
        "--seed",
        "7",
        "--policy",
        "averaged",
        "--json-out",
        str(out),
    ]
    result = evaluate_module.main(argv)
    assert asked == ["averaged"] and result["policy"] == "averaged"  # the net asked for, named in the JSON
    assert result["env_steps"] == 1234  # the learner evaluated, read from its checkpoint
    assert sorted(calls) == sorted([(0.01, 0.0, 7, 30), (0.05, 0.0, 7, 30), (0.01, 0.25, 7, 30), (0.05, 0.25, 7, 30)])
    rows = result["table"].splitlines()[2:]
    assert len(rows) == 4
    for (eps, sticky, _, _), row in zip(calls, rows):
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[0] == str(eps) and cells[1] == (f"p = {sticky}" if sticky else "no") and cells[3] == "30"
        assert cells[4] == f"{20.0 - 100 * eps - 10 * sticky:.2f} +- 0.50"
    assert json.loads(out.read_text())["protocols"] == result["protocols"]
