"""Prioritized replay inside the buffer and the learner: the tree's zeros, sampling, IS weights, priority updates.

Each test's docstring names the wrong versions it was run against and caught (benchmarks/mutation_check.py).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jax_ddqn import checkpoint, make_learner, preset, prioritized, replay
from tests.test_replay import fill


@functools.partial(jax.jit, static_argnums=1)
def inspect(state, frame_stack):
    """([T, N] priority of every slot, [T, N] `_is_sampleable` of every slot), one compile per shape."""
    slots, lanes = state.action.shape
    t, lane = jnp.meshgrid(jnp.arange(slots), jnp.arange(lanes), indexing="ij")
    p = prioritized.get(state.priority, jnp.arange(slots * lanes, dtype=jnp.int32)).reshape(slots, lanes)
    return p, replay._is_sampleable(state, t, lane, frame_stack)


@jax.jit
def with_priorities(state, values):
    """`state` with every sampleable leaf set to `values` [T, N] (> 0) and the max raised to their max, as updates
    would."""
    slots, lanes = state.action.shape
    every = jnp.arange(slots * lanes, dtype=jnp.int32)
    ok = prioritized.get(state.priority, every) > 0
    new = jnp.where(ok, jnp.asarray(values, jnp.float32).ravel(), 0.0)
    return state._replace(
        priority=prioritized.update(state.priority, every, new), max_priority=jnp.maximum(state.max_priority, new.max())
    )


episodes = st.lists(st.lists(st.integers(1, 9), min_size=1, max_size=4), min_size=1, max_size=3)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lengths=episodes,
    frame_stack=st.integers(1, 4),
    extra_slots=st.integers(2, 9),
    steps=st.integers(1, 40),
    events=st.lists(st.integers(1, 8), max_size=3),
    seed=st.integers(0, 2**16),
)
def test_after_every_add_leaves_are_positive_exactly_where_sampleable(
    lengths, frame_stack, extra_slots, steps, events, seed
):
    """Over scripted episodes with resets, life losses, truncations and wraparound, after every add a leaf is > 0
    iff `_is_sampleable`, and the newly sampleable row holds the running max priority (raised in between, as the
    learner's updates raise it). Catches: reset steps not zeroed (valid ignored); the newest row made sampleable
    (row w given max instead of row w-1); the slot that loses its full stack at the oldest end not zeroed; new rows
    at a fixed 1.0 instead of the running max."""
    rng = np.random.default_rng(seed)
    lives_lost_at = {0: events}
    truncate_at = {len(lengths) - 1: events}

    def check(state):
        p, ok = jax.device_get(inspect(state, frame_stack))
        np.testing.assert_array_equal(p > 0, ok)
        newest_start = (int(state.write_index) - 2) % state.action.shape[0]
        np.testing.assert_array_equal(p[newest_start][ok[newest_start]], float(state.max_priority))
        if rng.random() < 0.3:  # as a learner update would: new priorities on sampleable slots, max raised
            return with_priorities(state, rng.uniform(0.1, 5.0, p.shape))
        return state

    fill(
        lengths,
        frame_stack,
        frame_stack + extra_slots,
        steps,
        lives_lost_at,
        truncate_at=truncate_at,
        prioritized=True,
        after_add=check,
    )


def test_sampling_draws_in_proportion_to_priority():
    """Counts of drawn (slot, lane) follow the priorities (chi-square), and every drawn item has mask 1.
    Catches: leaf index taken as lane * T + t instead of t * N + lane; the sampled leaf off by one slot."""
    frame_stack, lanes = 2, 3
    state, _, _ = fill([[5, 7], [4], [9, 3]], frame_stack, 16, 30, prioritized=True)
    _, ok = jax.device_get(inspect(state, frame_stack))
    values = 1.0 + (np.arange(ok.size).reshape(ok.shape) * 7919 % 13)
    state = with_priorities(state, values)
    draw = jax.jit(lambda s, k: replay.sample_prioritized(s, k, 32, frame_stack))
    counts = np.zeros(ok.shape)
    for i in range(150):
        batch, idx = draw(state, jax.random.PRNGKey(i))
        assert np.all(np.asarray(batch.mask) == 1.0)
        np.add.at(counts, (np.asarray(idx) // lanes, np.asarray(idx) % lanes), 1)
    assert counts[~ok].sum() == 0
    expected = values[ok] / values[ok].sum() * counts.sum()
    assert scipy.stats.chisquare(counts[ok], expected).pvalue > 1e-3


def per_config(**kw):
    # K = 1 update per learn call; total_updates = (2000 - 256) // 4 = 436.
    return preset("tiny", per_alpha=0.6, per_beta_start=0.4, per_eps=1e-3, batch_size=16, gamma=0.9, **kw)


def per_buffer(c, rows=24, seed=0):
    buffer = replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack, prioritized=True)
    rng = np.random.default_rng(seed)
    add = jax.jit(functools.partial(replay.add, frame_stack=c.frame_stack))
    for i in range(rows):
        buffer = add(
            buffer,
            replay.StepRow(
                jnp.asarray(rng.integers(0, 256, (c.num_envs, 42, 42), dtype=np.uint8)),
                rng.integers(0, 6, c.num_envs),
                rng.choice([-1.0, 1.0], c.num_envs).astype(np.float32),
                rng.random(c.num_envs) < 0.2,
                rng.random(c.num_envs) < 0.9,
                np.full(c.num_envs, i == 0),
            ),
        )
    return with_priorities(buffer, rng.uniform(0.2, 4.0, buffer.action.shape))


def test_per_update_weights_the_loss_and_sets_priorities_from_abs_td():
    """One learn call (K = 1) against numpy: loss = sum(mask w huber(td)) / sum(mask), w = (min p / p)^beta with beta
    annealed to this update count; afterwards the drawn leaves hold (|td| + eps)^alpha and the max is raised.
    Catches: priorities never updated; IS weights not applied; beta not annealed; priorities from td before abs."""
    c = per_config()
    learner = make_learner(c, 6)
    state = learner.init(jax.random.PRNGKey(3))
    # Past update 0, so an annealed beta differs from per_beta_start; target != online so the target net counts.
    other = learner.init(jax.random.PRNGKey(4))
    state = state._replace(update_count=jnp.int32(218), target_params=other.params)
    buffer = per_buffer(c)

    _, sample_key = jax.random.split(state.rng)
    batch, idx = replay.sample_prioritized(
        buffer, sample_key, c.batch_size, c.frame_stack, n_step=c.n_step, gamma=c.gamma
    )
    p = np.asarray(prioritized.get(buffer.priority, idx), np.float64)
    beta = 0.4 + 0.6 * 218 / 436
    w = (p.min() / p) ** beta
    q_values = jax.jit(learner.q_values)
    q = np.asarray(q_values(state.params, batch.obs_tm1), np.float64)
    q_next = np.asarray(q_values(state.params, batch.obs_t), np.float64)
    q_next_target = np.asarray(q_values(state.target_params, batch.obs_t), np.float64)
    b = jax.device_get(batch)
    y = b.reward_t + b.discount_t * (1 - b.done_t) * q_next_target[np.arange(16), q_next.argmax(1)]
    td = y - q[np.arange(16), b.action_tm1]
    assert b.mask.all() and (td < 0).any() and len(set(p.tolist())) > 1

    after, buffer_after, metrics = jax.jit(learner.learn)(state, buffer)
    np.testing.assert_allclose(float(metrics["per_beta"]), beta, rtol=1e-6)
    quadratic = np.minimum(np.abs(td), c.huber_delta)
    loss = np.sum(w * (0.5 * quadratic**2 + c.huber_delta * (np.abs(td) - quadratic))) / 16
    np.testing.assert_allclose(float(metrics["loss"]), loss, rtol=1e-5)
    expected = (np.abs(td) + c.per_eps) ** c.per_alpha
    np.testing.assert_allclose(np.asarray(prioritized.get(buffer_after.priority, idx)), expected, rtol=1e-5)
    np.testing.assert_allclose(
        float(buffer_after.max_priority), max(float(buffer.max_priority), expected.max()), rtol=1e-5
    )
    np.testing.assert_array_equal(buffer_after.frames, buffer.frames)


def test_prioritized_buffer_survives_a_checkpoint_and_an_old_uniform_one_still_loads(tmp_path):
    """The tree and running max come back as saved; a PER-off replay.npz (the fields written before PER existed)
    restores into a uniform template and is refused, naming the field, by a prioritized one. Catches: the tree
    not saved (restored from the template); a None field handed to np.savez (pickled)."""
    c = per_config()
    learner = make_learner(c, 6)
    state = learner.init(jax.random.PRNGKey(0))
    buffer = per_buffer(c)
    ckpt = checkpoint.save(tmp_path / "run", 96, state, dict(config={}), buffer)
    template = replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack, prioritized=True)
    back = checkpoint.restore_replay(ckpt, template)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(back), jax.device_get(buffer))

    uniform = buffer._replace(priority=None, max_priority=None)
    old = tmp_path / "old"
    checkpoint.save(old, 96, state, dict(config={}))
    ckpt = checkpoint.list_checkpoints(old)[-1]
    np.savez(
        ckpt / "replay.npz",
        **{
            name: np.asarray(getattr(uniform, name))
            for name in ("frames", "action", "reward", "done", "valid", "first", "write_index", "size")
        },
    )
    back = checkpoint.restore_replay(ckpt, template._replace(priority=None, max_priority=None))
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(back), jax.device_get(uniform))
    with pytest.raises(checkpoint.CheckpointError, match="priority_nodes"):
        checkpoint.restore_replay(ckpt, template)
