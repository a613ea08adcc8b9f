"""Replay buffer: layout, wraparound, validity of every sample, stacks equal to the env's."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jax_ddqn import replay
from jax_ddqn.config import preset
from jax_ddqn.envs import AtariEnvs, crop_plan, make_vector_env
from tests.conftest import ScriptedVectorEnv, frame_id


def fill(
    lengths,
    frame_stack,
    slots,
    steps,
    lives_lost_at=None,
    *,
    truncate_at=None,
    prioritized=False,
    after_add=None,
    env=None,
    add=None,
):
    """Drive AtariEnvs over a scripted env for `steps` steps, adding every row to a fresh buffer.

    `prioritized` gives the buffer a sum tree; `after_add(state) -> state`, if given, sees the buffer after every add;
    `env` is a ready-made scripted env to drive instead of one built from the arguments before it; `add` replaces
    the jitted `replay.add` the training loop runs.
    """
    num_envs = len(lengths)
    c = preset(
        "tiny",
        num_envs=num_envs,
        frame_stack=frame_stack,
        replay_capacity=slots * num_envs,
        warmup_env_steps=num_envs,
        batch_size=1,
        env_steps_per_update=num_envs,
    )
    env = env or ScriptedVectorEnv(lengths, frame_stack, lives_lost_at, truncate_at=truncate_at)
    envs = AtariEnvs(c, num_envs, 0, training=True, env=env)
    envs.reset()
    state = replay.init(slots * num_envs, num_envs, (4, 4), frame_stack, prioritized=prioritized)
    add = add or jitted_add(frame_stack)
    rows = []
    rng = np.random.default_rng(0)
    for _ in range(steps):
        _, row, _ = envs.step(rng.integers(0, 4, num_envs))
        rows.append(row)
        state = add(state, jax.tree.map(jnp.asarray, row))
        if after_add is not None:
            state = after_add(state)
    return state, env, rows


@functools.cache
def jitted_add(frame_stack: int):
    # Jitted as training runs it: eager, each of add's ops compiles for every new shape the properties draw.
    return jax.jit(functools.partial(replay.add, frame_stack=frame_stack))


def decode(frame):
    return int(frame[0, 0]) - 1, int(frame[0, 1]) - 1, (int(frame[0, 2]) - 1) * 250 + int(frame[0, 3]) - 1


@functools.partial(jax.jit, static_argnums=1)
def all_slots(state, frame_stack):
    """Every slot's transition, as the learner's jitted sampler reads it (eager, this took ~4 s per shape)."""
    slots, lanes = state.action.shape
    t, lane = np.meshgrid(np.arange(slots), np.arange(lanes), indexing="ij")
    return replay.transitions_at(state, jnp.asarray(t.ravel()), jnp.asarray(lane.ravel()), frame_stack)


def check_transition(env, obs_tm1, obs_t):
    """obs_tm1 is an obs the env really showed, obs_t the one it showed next in the same episode."""
    lane, episode, t = decode(obs_tm1[-1])
    assert np.array_equal(obs_tm1, env.emitted[obs_tm1[-1].tobytes()])
    successor = frame_id(lane, episode, t + 1)
    assert successor.tobytes() in env.emitted, f"{(lane, episode, t)} has no successor in its episode"
    assert np.array_equal(obs_t, env.emitted[successor.tobytes()])


jitted_sample = jax.jit(replay.sample, static_argnums=(2, 3))
episodes = st.lists(st.lists(st.integers(1, 9), min_size=1, max_size=4), min_size=1, max_size=3)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lengths=episodes, frame_stack=st.integers(1, 4), extra_slots=st.integers(2, 12), steps=st.integers(1, 60))
def test_every_valid_slot_is_a_real_transition_and_none_is_missed(lengths, frame_stack, extra_slots, steps):
    slots = frame_stack + extra_slots
    state, env, _ = fill(lengths, frame_stack, slots, steps)
    batch = jax.device_get(all_slots(state, frame_stack))
    size = int(state.size)
    for i in np.flatnonzero(batch.mask):
        check_transition(env, batch.obs_tm1[i], batch.obs_t[i])
    # Expected count: retained rows (minus the newest, whose successor is unwritten) with a full
    # stack of history behind them, that were not auto-reset steps.
    oldest_step = max(steps - size, 0)
    expected = 0
    for lane in range(len(lengths)):
        lane_log = [entry for entry in env.log if entry[0] == lane][: steps + 1]
        for step in range(oldest_step + frame_stack - 1, steps - 1):
            _, ep, t = lane_log[step]
            _, next_ep, _ = lane_log[step + 1]
            expected += ep == next_ep
    assert int(batch.mask.sum()) == expected


@settings(max_examples=15, deadline=None)
@given(lengths=episodes, frame_stack=st.integers(1, 4), seed=st.integers(0, 2**31 - 1))
def test_sample_returns_only_valid_transitions(lengths, frame_stack, seed):
    state, env, _ = fill(lengths, frame_stack, frame_stack + 6, 40)
    if not bool(replay.can_sample(state, frame_stack)):
        return
    batch = jax.device_get(jitted_sample(state, jax.random.PRNGKey(seed), 64, frame_stack))
    valid_exists = jax.device_get(all_slots(state, frame_stack)).mask.any()
    if valid_exists and min(min(l) for l in lengths) >= 2:
        assert batch.mask.all()
    for i in np.flatnonzero(batch.mask):
        check_transition(env, batch.obs_tm1[i], batch.obs_t[i])


def test_wraparound_keeps_newest_rows_in_lane_order():
    slots = 7
    state, env, rows = fill([[100], [100]], 2, slots, 20)
    assert int(state.size) == slots and int(state.write_index) == 20 % slots
    frames = np.asarray(state.frames)
    for age in range(slots):
        step = 20 - slots + age
        slot = step % slots
        for lane in range(2):
            assert decode(frames[slot, lane]) == (lane, 0, step)


def test_auto_reset_step_is_never_learned_from():
    state, env, rows = fill([[3]], 1, 20, 12)
    valid = np.asarray(state.valid)[:12, 0]
    # steps 0..3 are the episode (final obs at step 3), step 3's action hits the reset.
    assert valid.tolist() == [True, True, True, False] * 3
    done = np.asarray(state.done)[:12, 0]
    assert done.tolist() == [False, False, True, False] * 3


def test_stack_after_reset_is_zero_padded_like_the_env():
    state, env, _ = fill([[5]], 4, 30, 14)
    batch = jax.device_get(all_slots(state, 4))
    first_of_second_episode = frame_id(0, 1, 0).tobytes()
    hits = [i for i in range(len(batch.mask)) if batch.obs_tm1[i][-1].tobytes() == first_of_second_episode]
    assert len(hits) == 1
    obs = batch.obs_tm1[hits[0]]
    assert not obs[:3].any() and np.array_equal(obs[3], frame_id(0, 1, 0))


def test_rewards_clipped_and_life_loss_is_a_learning_terminal():
    state, env, rows = fill([[50]], 1, 40, 10, lives_lost_at={0: [4]})
    assert np.abs(np.asarray(state.reward)).max() == 1.0
    done = np.asarray(state.done)[:10, 0]
    assert done.tolist() == [i == 3 for i in range(10)]  # the step reaching t=4 loses the life


def test_bytes_per_transition_is_one_frame_plus_scalars():
    for side in (42, 84):
        state = replay.init(1000, 4, (side, side), 4)
        frame = side * side
        assert replay.bytes_per_transition(state) <= 1.05 * frame + 16
        assert replay.bytes_per_transition(state) == frame + 8  # uint8 action, f32 reward, 3 bools


def test_init_rejects_capacity_that_does_not_split_into_lanes():
    with pytest.raises(ValueError, match="multiple of num_envs"):
        replay.init(10, 4, (4, 4), 4)
    with pytest.raises(ValueError, match="slots per lane"):
        replay.init(8, 4, (4, 4), 4)


@pytest.mark.parametrize("crop", [(0, 0), (34, 16)], ids=["full-frame", "cropped"])
def test_stacks_match_real_ale_frame_stacking(crop):
    """Frames stored once and restacked equal the stacks AtariVectorEnv itself returns, across resets."""
    c = preset(
        "tiny",
        num_envs=2,
        replay_capacity=400,
        max_episode_frames=120,
        warmup_env_steps=2,
        batch_size=1,
        crop_top=crop[0],
        crop_bottom=crop[1],
    )
    envs = AtariEnvs(c, 2, 3, training=True)
    obs = envs.reset()
    state = replay.init(c.replay_capacity, 2, (42, 42), 4)
    shown = {0: [], 1: []}
    for _ in range(100):
        for lane in range(2):
            shown[lane].append(obs[lane].copy())
        obs, row, _ = envs.step(np.random.default_rng(0).integers(0, 6, 2))
        state = replay.add(state, jax.tree.map(jnp.asarray, row))
    envs.close()
    assert int(state.size) == 100
    valid = np.asarray(state.valid)
    checked = 0
    for t in range(3, 99):
        for lane in range(2):
            b = jax.device_get(replay.transitions_at(state, jnp.array([t]), jnp.array([lane]), 4))
            assert bool(b.mask[0]) == bool(valid[t, lane])
            if b.mask[0]:
                assert np.array_equal(b.obs_tm1[0], shown[lane][t])
                assert np.array_equal(b.obs_t[0], shown[lane][t + 1])
                checked += 1
    assert checked > 150  # episodes of 30 agent steps: several resets crossed
    assert (~valid[:100]).sum() >= 4


def test_crop_keeps_the_chosen_native_rows():
    """crop_top=34, crop_bottom=16 (Pong's playfield, native rows 34-194) come out as rows 9:51 of a 55-row resize."""
    c = preset("tiny", num_envs=1, crop_top=34, crop_bottom=16)
    assert crop_plan(c) == (55, 9) and crop_plan(preset("tiny")) == (42, 0)
    raw = make_vector_env(c, 1)
    raw_obs, _ = raw.reset(seed=5)
    raw.close()
    envs = AtariEnvs(c, 1, 5, training=False)
    obs = envs.reset()
    envs.close()
    assert raw_obs.shape == (1, 4, 55, 42) and obs.shape == (1, 4, 42, 42) and obs.flags["C_CONTIGUOUS"]
    assert np.array_equal(obs, raw_obs[:, :, 9:51])


def scripted_reward(t: int) -> float:
    """The raw reward ScriptedVectorEnv pays on the step that reaches t (see conftest)."""
    return 5.0 * ((t % 3) - 1)


def test_sampled_actions_rewards_and_terminals_are_what_the_env_produced():
    """Each sampled transition's action is the one sent from obs_tm1, its reward the clipped reward of that step
    and done_t whether that step ended the episode. Catches: done_t read one slot late (done[t+1]); rewards clipped
    to [0, 1]; the action of the next or previous slot; rewards stored unclipped."""
    lengths, frame_stack = [[5, 3], [7], [4, 6]], 2
    c = preset(
        "tiny",
        num_envs=3,
        frame_stack=frame_stack,
        replay_capacity=3 * 40,
        warmup_env_steps=3,
        batch_size=1,
        env_steps_per_update=3,
    )
    env = ScriptedVectorEnv(lengths, frame_stack)
    envs = AtariEnvs(c, 3, 0, training=True, env=env)
    obs = envs.reset()
    state = replay.init(c.replay_capacity, 3, (4, 4), frame_stack)
    sent = {}  # (lane, episode, t) of the obs acted from -> action
    rng = np.random.default_rng(1)
    for _ in range(30):
        actions = rng.integers(0, 4, 3)
        for lane in range(3):
            sent.setdefault(decode(obs[lane, -1]), int(actions[lane]))
        obs, row, _ = envs.step(actions)
        state = replay.add(state, jax.tree.map(jnp.asarray, row))
    batch = jax.device_get(all_slots(state, frame_stack))
    checked = rewards_seen = 0
    for i in np.flatnonzero(batch.mask):
        lane, episode, t = decode(batch.obs_tm1[i][-1])
        length = lengths[lane][episode % len(lengths[lane])]
        assert batch.action_tm1[i] == sent[(lane, episode, t)]
        assert batch.reward_t[i] == np.clip(scripted_reward(t + 1), -1.0, 1.0)
        assert batch.done_t[i] == float(t + 1 == length)
        rewards_seen |= 1 << int(batch.reward_t[i] + 1)
        checked += 1
    assert checked > 50 and rewards_seen == 0b111  # -1, 0 and +1 all seen
    assert batch.done_t[batch.mask > 0].sum() >= 6


def test_uniform_sampling_is_uniform_over_valid_transitions():
    """Chi-square of sampled (slot, lane) counts against uniform over the valid transitions. Catches: a sampler
    that draws only lane 0, or only some slots, or that favours slots next to an invalid one (a resample that
    steps to the neighbour instead of redrawing)."""
    from scipy.stats import chisquare

    state, env, _ = fill([[6], [4], [9], [5]], 2, 24, 40)  # wrapped: 40 steps into 24 slots
    valid = jax.device_get(all_slots(state, 2)).mask.reshape(24, 4)
    sample = jax.jit(lambda key: replay.sample(state, key, 512, 2))
    step_of = {}  # (lane, episode, t) of an obs -> the lane's env step that showed it, i.e. the row it was added in
    for lane in range(4):
        for step, entry in enumerate(e for e in env.log if e[0] == lane):
            step_of[entry] = step
    counts = np.zeros((24, 4))
    for k in range(40):
        batch = jax.device_get(sample(jax.random.PRNGKey(k)))
        assert batch.mask.all()
        for obs in batch.obs_tm1:
            lane, episode, t = decode(obs[-1])
            counts[step_of[(lane, episode, t)] % 24, lane] += 1
    assert counts[~valid.astype(bool)].sum() == 0
    observed = counts[valid.astype(bool)]
    assert chisquare(observed).pvalue > 1e-3
