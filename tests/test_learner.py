"""The Double-DQN math against numpy, and the update step on hand-made batches (no env).

The whole update against an independent reference (loss, gradient, clip, Adam, target updates) is in
tests/test_update_reference.py."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jax_ddqn import double_q_targets, make_learner, preset, replay
from jax_ddqn.learner import huber, lr_schedule


def numpy_double_q(rewards, dones, q_next_online, q_next_target, gamma):
    out = np.empty(len(rewards), np.float64)
    for i in range(len(rewards)):
        a_star = int(np.argmax(q_next_online[i]))  # numpy breaks ties to the first index, like jnp
        out[i] = rewards[i] + gamma * (1.0 - float(dones[i])) * q_next_target[i, a_star]
    return out


class TestDoubleQTargets(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_online_selects_target_evaluates(self):
        # Online argmax is action 0, target argmax is action 2: a plain max would give 10 + 0.9 * 9.
        q_online = np.array([[5.0, 1.0, 0.0]], np.float32)
        q_target = np.array([[1.0, 3.0, 9.0]], np.float32)
        f = self.variant(
            lambda *a: double_q_targets(rewards=a[0], dones=a[1], q_next_online=a[2], q_next_target=a[3], gamma=0.9)
        )
        y = f(np.array([10.0], np.float32), np.array([0.0], np.float32), q_online, q_target)
        np.testing.assert_allclose(y, [10.0 + 0.9 * 1.0])
        vanilla = 10.0 + 0.9 * q_target.max()
        assert abs(float(y[0]) - vanilla) > 7.0

    @chex.variants(with_jit=True, without_jit=True)
    def test_terminal_gives_reward_only_bool_or_float(self):
        q = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
        for dones in (np.array([True, False]), np.array([1.0, 0.0], np.float32)):
            y = self.variant(
                lambda r, d, a, b: double_q_targets(rewards=r, dones=d, q_next_online=a, q_next_target=b, gamma=0.5)
            )(np.array([1.0, -1.0], np.float32), dones, q, q)
            np.testing.assert_allclose(y, [1.0, -1.0 + 0.5 * 4.0])
            assert y.dtype == jnp.float32 and y.shape == (2,)

    def test_ties_take_first_action_like_numpy(self):
        q_online = np.array([[2.0, 2.0, 1.0]], np.float32)
        q_target = np.array([[7.0, -7.0, 0.0]], np.float32)
        y = double_q_targets(
            rewards=np.zeros(1, np.float32),
            dones=np.zeros(1),
            q_next_online=q_online,
            q_next_target=q_target,
            gamma=1.0,
        )
        np.testing.assert_allclose(y, [7.0])


@settings(max_examples=50, deadline=None)
@given(data=st.data(), batch=st.integers(1, 16), actions=st.integers(1, 8), gamma=st.floats(0.0, 1.0))
def test_double_q_targets_match_numpy_reference(data, batch, actions, gamma):
    floats = st.floats(-100, 100, width=32)
    rewards = data.draw(hnp.arrays(np.float32, batch, elements=floats))
    dones = data.draw(hnp.arrays(np.bool_, batch))
    q_online = data.draw(hnp.arrays(np.float32, (batch, actions), elements=st.sampled_from([-1.0, 0.0, 0.5, 3.0])))
    q_target = data.draw(hnp.arrays(np.float32, (batch, actions), elements=floats))
    y = double_q_targets(rewards=rewards, dones=dones, q_next_online=q_online, q_next_target=q_target, gamma=gamma)
    np.testing.assert_allclose(y, numpy_double_q(rewards, dones, q_online, q_target, gamma), rtol=1e-5, atol=1e-3)


def test_huber_matches_definition():
    x = np.linspace(-3, 3, 13)
    ref = np.where(np.abs(x) <= 1.0, 0.5 * x**2, np.abs(x) - 0.5)
    np.testing.assert_allclose(huber(jnp.asarray(x), 1.0), ref, rtol=1e-6)


def make_batch(c, n_actions=4, seed=0, batch=8):
    rng = np.random.default_rng(seed)
    shape = (batch,) + c.obs_shape
    return replay.Batch(
        obs_tm1=jnp.asarray(rng.integers(0, 256, shape, dtype=np.uint8)),
        action_tm1=jnp.asarray(rng.integers(0, n_actions, batch), jnp.int32),
        reward_t=jnp.asarray(rng.choice([-1.0, 0.0, 1.0], batch), jnp.float32),
        done_t=jnp.asarray(rng.integers(0, 2, batch), jnp.float32),
        discount_t=jnp.full(batch, c.gamma, jnp.float32),
        obs_t=jnp.asarray(rng.integers(0, 256, shape, dtype=np.uint8)),
        mask=jnp.ones(batch, jnp.float32),
    )


def cfg(**kw):
    base = dict(screen_size=42, architecture="tiny", learning_rate=1e-3, target_update_every_updates=1000)
    return preset("tiny", **{**base, **kw})


def test_gradients_reach_only_online_params():
    c = cfg()
    learner = make_learner(c, 4)
    state = learner.init(jax.random.PRNGKey(1))
    state = state._replace(target_params=jax.tree.map(lambda x: x + 0.1, state.params))  # targets differ
    new, _ = jax.jit(learner.update)(state, make_batch(c))
    chex.assert_trees_all_equal(new.target_params, state.target_params)
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new.params, state.params)
    assert all(jax.tree.leaves(changed))


@pytest.mark.parametrize(
    "update_count,expected", [(0, 2.5e-4), (4999, 2.5e-4), (5000, 2.5e-4 * 0.95), (12_000, 2.5e-4 * 0.95**2)]
)
def test_step_lr_schedule_like_torch_steplr(update_count, expected):
    c = preset("seed")
    np.testing.assert_allclose(float(lr_schedule(c)(update_count)), expected, rtol=1e-6)


@pytest.mark.parametrize(
    "ratio,per_call",
    [(dict(env_steps_per_update=2), 2), (dict(env_steps_per_update=1, updates_per_env_step=2), 8)],
    ids=["half-an-update-per-step", "two-updates-per-step"],
)
def test_fused_learn_compiles_once_and_samples_inside_jit(ratio, per_call):
    """K updates per call: num_envs / env_steps_per_update, or num_envs * updates_per_env_step (replay ratio 2).
    Catches: updates_per_env_step ignored (K = 4 with two updates per agent step)."""
    c = cfg(num_envs=4, replay_capacity=400, warmup_env_steps=16, batch_size=8, **ratio)
    learner = make_learner(c, 4)
    state = learner.init(jax.random.PRNGKey(8))
    buffer = replay.init(c.replay_capacity, 4, (42, 42), 4)
    rng = np.random.default_rng(0)
    add = jax.jit(replay.add, donate_argnums=0)
    learn = jax.jit(learner.learn)
    for i in range(30):
        row = replay.StepRow(
            jnp.asarray(rng.integers(0, 256, (4, 42, 42), dtype=np.uint8)),
            jnp.asarray(rng.integers(0, 4, 4), jnp.int32),
            jnp.zeros(4, jnp.float32),
            jnp.zeros(4, bool),
            jnp.ones(4, bool),
            jnp.asarray([i == 0] * 4),
        )
        buffer = add(buffer, row)
        if i >= 10:
            state, _, metrics = learn(state, buffer)
    assert int(state.update_count) == 20 * per_call
    assert learn._cache_size() == 1 and add._cache_size() == 1
    chex.assert_shape(metrics["loss"], ())


def test_act_is_greedy_at_eps_zero_and_random_at_one():
    c = cfg()
    learner = make_learner(c, 4)
    state = learner.init(jax.random.PRNGKey(9))
    obs = make_batch(c, batch=64).obs_tm1
    greedy = np.argmax(np.asarray(learner.q_values(state.params, obs)), axis=1)
    np.testing.assert_array_equal(learner.act(state.params, obs, jax.random.PRNGKey(0), 0.0), greedy)
    random = np.asarray(learner.act(state.params, obs, jax.random.PRNGKey(0), 1.0))
    assert len(set(random.tolist())) == 4


def test_learns_a_pixel_bandit_through_replay_and_learn():
    """End to end without ALE: the action must match the frame's brightness; rows go through replay."""
    c = preset(
        "tiny",
        num_envs=8,
        env_steps_per_update=1,
        replay_capacity=800,
        warmup_env_steps=64,
        batch_size=32,
        learning_rate=1e-3,
        target_update_every_updates=1,
        gamma=0.0,
    )
    learner = make_learner(c, 2)
    state = learner.init(jax.random.PRNGKey(0))
    buffer = replay.init(c.replay_capacity, 8, (42, 42), 4)
    add, learn, act = jax.jit(replay.add, donate_argnums=0), jax.jit(learner.learn), jax.jit(learner.act)
    rng = np.random.default_rng(0)

    def frames(bright):
        return (bright[:, None, None] * rng.integers(150, 256, (8, 42, 42))).astype(np.uint8)

    for i in range(60):
        bright = rng.integers(0, 2, 8)
        action = rng.integers(0, 2, 8)
        row = replay.StepRow(
            frames(bright),
            action,
            (action == bright).astype(np.float32),
            np.ones(8, bool),
            np.ones(8, bool),
            np.ones(8, bool),
        )
        buffer = add(buffer, row)
        if i >= 8:
            state, _, _ = learn(state, buffer)
    bright = rng.integers(0, 2, 256)
    obs = np.zeros((256, 4, 42, 42), np.uint8)
    obs[:, -1] = (bright[:, None, None] * 200).astype(np.uint8)
    greedy = np.asarray(act(state.params, obs, jax.random.PRNGKey(1), 0.0))
    assert (greedy == bright).mean() > 0.95
