"""Bad settings of the second evaluation protocol (config second_eval_eps) are refused; that every evaluation
also runs it, on the same seed, is checked on real runs in tests/test_seeds.py."""

from __future__ import annotations

import pytest

from jax_ddqn.config import ConfigError, preset


@pytest.mark.parametrize(
    "overrides,message",
    [
        (dict(second_eval_eps=1.5), "invalid second_eval_eps=1.5"),
        (dict(second_eval_eps=0.05, second_eval_sticky_action_prob=1.0), "invalid second_eval_sticky_action_prob=1.0"),
    ],
)
def test_bad_second_protocol_is_refused(overrides, message):
    with pytest.raises(ConfigError, match=message):
        preset("tiny", **overrides)
