"""A second evaluation protocol during training (config second_eval_eps): each evaluation also plays the same
number of episodes at that eps with sticky actions, logged beside the first, and best/ follows the first."""

from __future__ import annotations

import pytest

from jax_ddqn import loop
from jax_ddqn.config import ConfigError, preset
from jax_ddqn.run_log import read_metrics


def test_each_evaluation_also_runs_the_second_protocol(tmp_path, monkeypatch):
    calls = []
    real = loop.evaluate

    def recording(c, params, **kw):
        calls.append(kw)
        return real(c, params, **kw)

    monkeypatch.setattr(loop, "evaluate", recording)
    c = preset("tiny", run_dir=str(tmp_path / "r"), total_env_steps=800, eval_every_env_steps=400, eval_episodes=2,
               max_episode_frames=400, second_eval_eps=0.05, second_eval_sticky_action_prob=0.25, progress=False)
    loop.train(c)
    records = read_metrics(c.run_dir)
    first = [(r["env_step"], r["eps"], r["sticky_action_prob"]) for r in records if r["kind"] == "eval"]
    second = [(r["env_step"], r["eps"], r["sticky_action_prob"], r["episodes"]) for r in records if r["kind"] == "eval2"]
    assert first == [(400, 0.01, 0.0), (800, 0.01, 0.0)]
    assert second == [(400, 0.05, 0.25, 2), (800, 0.05, 0.25, 2)]
    # Both protocols play from the same seed at each evaluation; only the first asks for value estimates.
    assert [(k["eps"], k.get("sticky_action_prob"), k.get("value_estimates", False)) for k in calls] == [
        (0.01, None, True), (0.05, 0.25, False)] * 2
    assert calls[0]["seed"] == calls[1]["seed"] != calls[2]["seed"] == calls[3]["seed"]


@pytest.mark.parametrize("overrides,message", [
    (dict(second_eval_eps=1.5), "invalid second_eval_eps=1.5"),
    (dict(second_eval_eps=0.05, second_eval_sticky_action_prob=1.0), "invalid second_eval_sticky_action_prob=1.0"),
])
def test_bad_second_protocol_is_refused(overrides, message):
    with pytest.raises(ConfigError, match=message):
        preset("tiny", **overrides)
