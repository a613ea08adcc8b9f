"""adam_restart_on_sync (Asadi et al. 2023): Adam restarts (moments zero, count 0) on the updates that copy the
online net whole into the target, and on no other; the run it gives equals one restarted by hand; a config without
a hard copy to restart at, or with a decaying learning rate, is refused; off, the update is the recorded one
(tests/test_update_reference.py's golden test)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jax_ddqn import ConfigError, learner, make_learner, preset
from jax_ddqn.learner import hard_copy_due, make_optimizer
from tests.test_extensions import batch_with_discounts

N_ACTIONS = 6
EVERY = 3  # target_update_every_updates in the runs below


@settings(max_examples=60, deadline=None)
@given(
    tau=st.sampled_from([1.0, 0.5]),
    every=st.integers(1, 7),
    hard=st.integers(0, 5),
    count=st.integers(1, 60),
)
def test_hard_copy_due_on_the_updates_a_loop_would_copy_on(tau, every, hard, count):
    c = preset("tiny", target_tau=tau, target_update_every_updates=every, target_hard_copy_every_updates=hard)
    by_hand = (tau == 1.0 and count % every == 0) or (hard > 0 and count % hard == 0)
    assert bool(hard_copy_due(np.int32(count), c)) == by_hand


def run(c, updates: int, restart_by_hand_at: tuple[int, ...] = ()):
    """`updates` updates of one batch each from one init; after each update numbered in `restart_by_hand_at`, the
    optimizer state replaced by the optimizer's init (moments zero, counts 0)."""
    lrn = make_learner(c, N_ACTIONS)
    state, step = lrn.init(jax.random.PRNGKey(0)), jax.jit(lrn.update)
    for k in range(1, updates + 1):
        state = step(state, batch_with_discounts(c, seed=k))[0]
        if k in restart_by_hand_at:
            state = state._replace(opt_state=make_optimizer(c).init(state.params))
    return state


def assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_the_restarted_run_equals_one_restarted_by_hand():
    on = preset("tiny", target_update_every_updates=EVERY, adam_restart_on_sync=True, learning_rate=1e-3)
    off = preset("tiny", target_update_every_updates=EVERY, learning_rate=1e-3)
    got = run(on, 7)
    assert_same(got, run(off, 7, restart_by_hand_at=(3, 6)))
    adam = got.opt_state[1][0]
    assert int(adam.count) == 1  # restarted after update 6, one step since
    with pytest.raises(AssertionError):  # the restarts matter: without them the run differs
        assert_same(got, run(off, 7))


def test_a_restart_on_the_wrong_update_is_caught(monkeypatch):
    """A planted version that restarts one update late fails the by-hand comparison above."""
    on = preset("tiny", target_update_every_updates=EVERY, adam_restart_on_sync=True, learning_rate=1e-3)
    off = preset("tiny", target_update_every_updates=EVERY, learning_rate=1e-3)
    right = learner.hard_copy_due
    monkeypatch.setattr(learner, "hard_copy_due", lambda count, c: right(count - 1, c))
    with pytest.raises(AssertionError):
        assert_same(run(on, 7), run(off, 7, restart_by_hand_at=(3, 6)))


@pytest.mark.parametrize(
    "fields, says",
    [
        (dict(target_tau=0.005, target_update_every_updates=1), "needs a hard copy to restart at"),
        (dict(lr_decay_factor=0.5), "needs lr_decay_factor=1"),
    ],
)
def test_restart_without_a_hard_copy_or_with_a_decaying_rate_is_refused(fields, says):
    with pytest.raises(ConfigError, match=says):
        preset("fast", adam_restart_on_sync=True, **fields).validate()


def test_soft_updates_with_a_hard_copy_restart_at_the_hard_copy():
    c = preset("tiny", target_tau=0.01, target_update_every_updates=1, target_hard_copy_every_updates=4)
    assert [bool(hard_copy_due(np.int32(k), c)) for k in range(1, 9)] == [False] * 3 + [True] + [False] * 3 + [True]
