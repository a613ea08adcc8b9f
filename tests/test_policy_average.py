"""The averaged policy (config policy_average_tau): a Polyak average of the online params, kept for evaluation or
acting (config act_policy).

Against a numpy walk of Polyak's rule over the online params each update leaves; training left as it is (the
online net, target, optimizer and RNG of a run with the average are those of the same run without it); old
checkpoints, which kept none, still load; each evaluation plays the net its config names, and acting (both loops'
steps) the net act_policy names. Its bad settings are refused in tests/test_extensions.py."""

from __future__ import annotations

import types

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jax_ddqn import checkpoint, make_learner, preset
from jax_ddqn.evaluate import load_agent
from jax_ddqn.host_loop import HostSteps
from jax_ddqn.learner import LearnerState, policy_params
from jax_ddqn.loop import train
from jax_ddqn.run_log import read_metrics
from jax_ddqn.stepping import StepPlan, chunk_step
from tests.test_extensions import N_ACTIONS, batch_with_discounts

UPDATES = 4


def averaging(tau: float, **kw):
    return preset("tiny", policy_average_tau=tau, eval_policy="averaged", **kw)


def leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x, np.float64) for x in jax.tree.leaves(jax.device_get(tree))]


@settings(max_examples=3, deadline=None)  # each tau compiles its own update
@given(tau=st.floats(1e-3, 0.9))
def test_the_average_follows_polyaks_rule_and_training_is_unchanged(tau):
    """Catches: the average stepped toward the params before the update, tau and 1 - tau swapped, the average
    started from anything but the first params, or its bookkeeping touching the online net, target, optimizer
    or RNG (training must be the run without it)."""
    with_average, without = averaging(tau), preset("tiny")
    learners = make_learner(with_average, N_ACTIONS), make_learner(without, N_ACTIONS)
    states = [learner.init(jax.random.PRNGKey(3)) for learner in learners]
    updates = [jax.jit(learner.update) for learner in learners]
    expected = leaves(states[0].params)
    for k in range(UPDATES):
        batch = batch_with_discounts(with_average, seed=k)
        states = [update(state, batch)[0] for update, state in zip(updates, states)]
        expected = [(1 - tau) * a + tau * p for a, p in zip(expected, leaves(states[0].params))]
    averaged, plain = states
    for got, want in zip(leaves(averaged.averaged_params), expected):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert plain.averaged_params is None
    jax.tree.map(np.testing.assert_array_equal, averaged._replace(averaged_params=None), plain)


def test_policy_params_names_the_net_an_evaluation_plays():
    state = make_learner(averaging(0.5), N_ACTIONS).init(jax.random.PRNGKey(0))
    state = state._replace(averaged_params=jax.tree.map(lambda x: x + 1.0, state.params))
    assert policy_params(state, "online") is state.params
    assert policy_params(state, "averaged") is state.averaged_params


def saved(tmp_path, c, name: str) -> tuple:
    learner = make_learner(c, N_ACTIONS)
    state = learner.init(jax.random.PRNGKey(1))
    state = state._replace(params=jax.tree.map(lambda x: x + 0.25, state.params))  # online and average differ
    return learner, state, checkpoint.save(tmp_path / name, 100, state, dict(config={}))


def test_checkpoints_keep_the_average_and_old_ones_without_it_still_load(tmp_path):
    """Catches: an average dropped or restored from the template; a checkpoint from before the average (its
    learner.msgpack has no such field) refused; a mismatch loaded silently instead of refused by name."""
    learner, state, ckpt = saved(tmp_path, averaging(0.01), "averaged")
    restored = checkpoint.restore_learner(ckpt, learner.init(jax.random.PRNGKey(2)))
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(restored), jax.device_get(state))

    plain_learner, plain_state, plain_ckpt = saved(tmp_path, preset("tiny"), "plain")
    old = checkpoint.serialization.to_state_dict(jax.device_get(plain_state))
    del old["averaged_params"]  # the learner.msgpack written before the field existed
    (plain_ckpt / "learner.msgpack").write_bytes(checkpoint.serialization.msgpack_serialize(old))
    restored = checkpoint.restore_learner(plain_ckpt, plain_learner.init(jax.random.PRNGKey(2)))
    assert restored.averaged_params is None
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(restored.params), jax.device_get(plain_state.params))

    with pytest.raises(checkpoint.CheckpointError, match="trained with policy_average_tau 0 .* this config has it > 0"):
        checkpoint.restore_learner(plain_ckpt, learner.init(jax.random.PRNGKey(2)))
    with pytest.raises(checkpoint.CheckpointError, match="trained with policy_average_tau > 0 .* this config has it 0"):
        checkpoint.restore_learner(ckpt, plain_learner.init(jax.random.PRNGKey(2)))


def test_each_evaluation_plays_the_net_its_config_names(tmp_path, monkeypatch):
    """A real tiny run whose first evaluation plays the average and whose second plays the online net: each
    evaluation gets that net of the learner at its step (the last one's is the final checkpoint's), logs which
    it played, and `load_agent` on best/ plays the average too, or the online net when asked. Catches: the nets
    swapped or both the online."""
    import jax_ddqn.loop as loop

    played = []

    def fake_evaluate(c, params, **kw):
        played.append(params)
        return dict(mean=float(len(played)), std=0.0, min=0.0, max=0.0, eps=kw["eps"], sticky_action_prob=0.0)

    monkeypatch.setattr(loop, "evaluate", fake_evaluate)
    c = averaging(
        0.05,
        second_eval_eps=0.01,
        second_eval_sticky_action_prob=0.0,
        run_dir=str(tmp_path / "run"),
        progress=False,
        total_env_steps=1200,
        eval_every_env_steps=600,
        checkpoint_every_env_steps=0,
    )
    train(c)
    run_dir = tmp_path / "run"
    records = [r for r in read_metrics(run_dir) if r["kind"] in ("eval", "eval2")]
    assert [(r["kind"], r["policy"]) for r in records] == [("eval", "averaged"), ("eval2", "online")] * 2
    last = checkpoint.list_checkpoints(run_dir)[-1]
    n_actions = checkpoint.read_meta(last)["n_actions"]
    final = checkpoint.restore_learner(last, make_learner(c, n_actions).init(jax.random.PRNGKey(0)))
    for got, want in zip(leaves(played[-2]), leaves(final.averaged_params)):
        np.testing.assert_array_equal(got, want)
    for got, want in zip(leaves(played[-1]), leaves(final.params)):
        np.testing.assert_array_equal(got, want)
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(final.params), leaves(final.averaged_params)))
    _, best_params, _ = load_agent(run_dir / checkpoint.BEST)  # best: the last evaluation (means 1, 3)
    for got, want in zip(leaves(best_params), leaves(played[-2])):
        np.testing.assert_array_equal(got, want)
    _, best_online, _ = load_agent(run_dir / checkpoint.BEST, "online")  # `evaluate --policy online`
    for got, want in zip(leaves(best_online), leaves(played[-1])):
        np.testing.assert_array_equal(got, want)


def test_learner_state_built_positionally_keeps_no_average():
    """The five fields older code builds a LearnerState from leave the average unset (None): no leaves."""
    state = LearnerState(1, 2, 3, 4, 5)
    assert state.averaged_params is None and len(jax.tree.leaves(state)) == 5


class Acted(Exception):
    """Raised by a recording `learner.act` once it has the params a loop's step acts with."""


@pytest.mark.parametrize("act_policy", ["online", "averaged"])
def test_acting_uses_the_net_act_policy_names_on_both_loops(act_policy):
    """Catches: acting with the online net whatever act_policy says (or the average whatever it says), on the
    host loop's steps or the compiled chunk's."""
    c = averaging(0.5, act_policy=act_policy)
    got = []

    def act(params, *rest):
        got.append(params)
        raise Acted

    learner = make_learner(c, N_ACTIONS)._replace(act=act)
    state = learner.init(jax.random.PRNGKey(0))
    state = state._replace(averaged_params=jax.tree.map(lambda x: x + 1.0, state.params))
    want = policy_params(state, act_policy)
    run = types.SimpleNamespace(learner=state, replay=None, lanes=types.SimpleNamespace(obs=None), prev_row=None,
                                act_key=jax.random.PRNGKey(0))  # fmt: skip
    plan = StepPlan(*([0] * len(StepPlan._fields)))
    with pytest.raises(Acted), jax.disable_jit():  # the host step's jitted dispatch run as Python: params as given
        HostSteps(c, None, learner, 0).advance([run], 0, 0, 0)
    with pytest.raises(Acted):
        chunk_step(c, learner, None, None, run, plan)
    assert len(got) == 2 and all(params is want for params in got)


def test_a_run_acting_with_the_average_trains_on_other_data(tmp_path):
    """A real tiny run acting with the average (tau 0.05; evaluating the online net, so only acting reads the
    average) ends with other online params than the same seed acting with the online net and evaluating the
    average: the greedy actions, so the data, differ once warm-up's uniform actions end. Catches: act_policy read
    nowhere in the run's steps."""
    finals = []
    for act_policy, eval_policy in (("averaged", "online"), ("online", "averaged")):
        run_dir = str(tmp_path / act_policy)
        kw = dict(act_policy=act_policy, eval_policy=eval_policy, run_dir=run_dir, progress=False)
        c = preset("tiny", policy_average_tau=0.05, total_env_steps=600, eps_decay_env_steps=100, **kw)
        train(c)
        last = checkpoint.list_checkpoints(tmp_path / act_policy)[-1]
        n_actions = checkpoint.read_meta(last)["n_actions"]
        finals.append(checkpoint.restore_learner(last, make_learner(c, n_actions).init(jax.random.PRNGKey(0))))
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(finals[0].params), leaves(finals[1].params)))
