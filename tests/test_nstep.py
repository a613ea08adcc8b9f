"""n-step windows at sample time: a python walk over the env's history, one-step bit for bit, each way to go wrong.

Wrong versions each caught (the python-walk test catches all of them; the scenario that names each):
  - a window that runs past a terminal: without the done cut it runs past a life loss (life-loss test);
    without the final-obs cut as well, past a terminal into the next episode (terminal test);
  - one that does not bootstrap after a truncation, setting done there (truncation test);
  - one that crosses the write head into stale rows (write-head test);
  - discount gamma^n instead of gamma^k on a window cut short (truncation, terminal, write-head tests);
  - obs_t taken from slot t+1 instead of t+k (long-episode test).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jax_ddqn import replay
from tests.conftest import ScriptedVectorEnv, frame_id
from tests.test_replay import fill

# One buffer shape for every test, and a few (frame_stack, n_step) pairs that cover each value of
# both: each pair costs an XLA compile (seconds on 2 shared cores), the cases cost milliseconds.
SLOTS, LANES = 12, 2
PAIRS = [(1, 2), (1, 4), (2, 1), (3, 5), (4, 1), (4, 3)]
windows_at = jax.jit(replay.transitions_at, static_argnames=("frame_stack", "n_step"))
add = jax.jit(replay.add)


def drive(env, frame_stack, steps):
    """test_replay's `fill` for a ready-made env (one that truncates): the buffer and the rows in time order."""
    state, _, rows = fill(env.lengths, frame_stack, SLOTS, steps, env=env, add=add)
    return state, rows


def every_slot(state):
    """(t, lane) [T * N] of every slot, t-major, as in test_replay's `all_slots`."""
    slots, lanes = state.action.shape
    t, lane = np.meshgrid(np.arange(slots), np.arange(lanes), indexing="ij")
    return jnp.asarray(t.ravel()), jnp.asarray(lane.ravel())


def reference_windows(env, rows, frame_stack, n_step, gamma):
    """{(slot, lane): (return, done, discount, start step, bootstrap step)} for every valid start.

    Walks the history in time order (step i = the i-th obs a lane showed; no circular indexing):
    retained steps are the last SLOTS, the newest one's successor is not written, and obs i+1
    follows obs i iff the env log shows them in the same episode.
    """
    steps = len(rows)
    oldest, newest = max(steps - SLOTS, 0), steps - 1
    windows = {}
    for lane in range(LANES):
        log = [entry for entry in env.log if entry[0] == lane]

        def follows(i, log=log):
            return log[i][1] == log[i + 1][1]

        for start in range(oldest + frame_stack - 1, newest):
            if not follows(start):
                continue
            ret, k = 0.0, 0
            while True:
                i = start + k
                ret += gamma**k * float(rows[i].reward[lane])
                done = bool(rows[i].done[lane])
                k += 1
                if done or k == n_step or i + 1 == newest or not follows(i + 1):
                    break
            windows[start % SLOTS, lane] = (ret, done, gamma**k, start, start + k)
    return windows


def shown(env, lane, step):
    """The full obs stack lane `lane` showed at its step `step`."""
    _, episode, t = [entry for entry in env.log if entry[0] == lane][step]
    return env.emitted[frame_id(lane, episode, t).tobytes()]


def check_against_reference(env, rows, state, frame_stack, n_step, gamma, horizon=None):
    """The windows at every slot against the python walk's; with `horizon`, windows of n_step slots that end after
    `horizon` steps (the annealed n, traced) against the walk's n_step=horizon."""
    window = dict(n_step=n_step, gamma=gamma, horizon=None if horizon is None else jnp.int32(horizon))
    batch = jax.device_get(windows_at(state, *every_slot(state), frame_stack=frame_stack, **window))
    ref = reference_windows(env, rows, frame_stack, n_step if horizon is None else horizon, float(gamma))
    assert {(i // LANES, i % LANES) for i in np.flatnonzero(batch.mask)} == set(ref)
    for (slot, lane), (ret, done, discount, start, end) in ref.items():
        i = slot * LANES + lane
        where = f"slot {slot} lane {lane} (steps {start}..{end})"
        np.testing.assert_allclose(batch.reward_t[i], ret, rtol=1e-5, atol=1e-6, err_msg=where)
        assert batch.done_t[i] == done, where
        np.testing.assert_allclose(batch.discount_t[i], discount, rtol=1e-5, err_msg=where)
        assert batch.action_tm1[i] == rows[start].action[lane], where
        assert np.array_equal(batch.obs_tm1[i], shown(env, lane, start)), where
        assert np.array_equal(batch.obs_t[i], shown(env, lane, end)), where


lane_episodes = st.lists(st.lists(st.integers(1, 9), min_size=1, max_size=4), min_size=LANES, max_size=LANES)
lane_steps = st.lists(st.lists(st.integers(1, 9), max_size=2), min_size=LANES, max_size=LANES)


def scripted_env(lengths, frame_stack, life_losses, truncations):
    return ScriptedVectorEnv(
        lengths, frame_stack, dict(enumerate(life_losses)), truncate_at=dict(enumerate(truncations))
    )


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lengths=lane_episodes,
    truncations=lane_steps,
    life_losses=lane_steps,
    pair=st.sampled_from(PAIRS),
    steps=st.integers(1, 40),
    gamma=st.floats(0.5, 1.0),
)
def test_windows_match_a_python_walk_over_the_history(lengths, truncations, life_losses, pair, steps, gamma):
    """Terminals, truncations, life losses, and wraparound (up to 40 steps into 12 slots)."""
    frame_stack, n_step = pair
    env = scripted_env(lengths, frame_stack, life_losses, truncations)
    state, rows = drive(env, frame_stack, steps)
    check_against_reference(env, rows, state, frame_stack, n_step, gamma)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lengths=lane_episodes,
    truncations=lane_steps,
    life_losses=lane_steps,
    horizon=st.integers(1, 5),
    steps=st.integers(1, 40),
    gamma=st.floats(0.5, 1.0),
)
def test_a_traced_horizon_ends_windows_as_that_n_step_would(lengths, truncations, life_losses, horizon, steps, gamma):
    """jax_ddqn/horizon.py's annealed n: windows gathered over 5 slots but ended after `horizon` steps, and a traced
    gamma, are the python walk's `horizon`-step windows."""
    env = scripted_env(lengths, 3, life_losses, truncations)
    state, rows = drive(env, 3, steps)
    check_against_reference(env, rows, state, 3, 5, jnp.float32(gamma), horizon=horizon)


@functools.partial(jax.jit, static_argnames=("frame_stack",))
def one_step_transitions_at(state, t, lane, frame_stack):
    """replay.transitions_at as it was before n-step returns, kept verbatim to hold n_step=1 to it."""
    slots = state.action.shape[0]
    mask = replay._is_sampleable(state, t, lane, frame_stack)
    offsets = jnp.arange(-(frame_stack - 1), 2)
    rows = (t[:, None] + offsets[None, :]) % slots
    window = state.frames[rows, lane[:, None]]
    first = state.first[rows, lane[:, None]]
    return dict(
        obs_tm1=replay._stack(window[:, :-1], first[:, :-1]),
        action_tm1=state.action[t, lane].astype(jnp.int32),
        reward_t=state.reward[t, lane],
        done_t=state.done[t, lane].astype(jnp.float32),
        obs_t=replay._stack(window[:, 1:], first[:, 1:]),
        mask=mask.astype(jnp.float32),
    )


def assert_bits_equal(old, new, gamma):
    """Every field of the old one-step output has the same dtype and bytes in `new`; discount_t is gamma."""
    for name, value in jax.device_get(old).items():
        new_value = np.asarray(getattr(new, name))
        assert value.dtype == new_value.dtype and np.array_equal(value.view(np.uint8), new_value.view(np.uint8)), name
    assert np.array_equal(np.asarray(new.discount_t), np.full(len(new.mask), gamma, np.float32))


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lengths=lane_episodes,
    truncations=lane_steps,
    life_losses=lane_steps,
    frame_stack=st.sampled_from([2, 4]),
    steps=st.integers(1, 40),
    gamma=st.floats(0.5, 1.0),
)
def test_one_step_is_the_old_transition_bit_for_bit(lengths, truncations, life_losses, frame_stack, steps, gamma):
    """Every field of every slot, also with the rewards negated so that each 0.0 is a -0.0."""
    state, _ = drive(scripted_env(lengths, frame_stack, life_losses, truncations), frame_stack, steps)
    for s in (state, state._replace(reward=-state.reward)):
        new = windows_at(s, *every_slot(s), frame_stack=frame_stack, n_step=1, gamma=gamma)
        assert_bits_equal(one_step_transitions_at(s, *every_slot(s), frame_stack=frame_stack), new, gamma)


sample = jax.jit(replay.sample, static_argnames=("batch_size", "frame_stack", "draws_per_item", "n_step"))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lengths=lane_episodes,
    truncations=lane_steps,
    life_losses=lane_steps,
    steps=st.integers(4, 40),
    gamma=st.floats(0.5, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_sample_draws_the_same_starts_whatever_n(lengths, truncations, life_losses, steps, gamma, seed):
    """With one key, n_step=1 items are the old transitions bit for bit, n_step=3 items the reference's windows."""
    env = scripted_env(lengths, 4, life_losses, truncations)
    state, rows = drive(env, 4, steps)
    key = jax.random.PRNGKey(seed)
    one = jax.device_get(sample(state, key, batch_size=16, frame_stack=4, n_step=1, gamma=gamma))
    old = jax.device_get(one_step_transitions_at(state, *every_slot(state), frame_stack=4))
    by_frame = {old["obs_tm1"][i, -1].tobytes(): i for i in np.flatnonzero(old["mask"])}
    for i in np.flatnonzero(one.mask):
        j = by_frame[one.obs_tm1[i, -1].tobytes()]
        got = jax.tree.map(lambda x, i=i: x[i : i + 1], one)
        assert_bits_equal({k: v[j : j + 1] for k, v in old.items()}, got, gamma)
    three = jax.device_get(sample(state, key, batch_size=16, frame_stack=4, n_step=3, gamma=gamma))
    assert np.array_equal(three.mask, one.mask) and np.array_equal(three.obs_tm1, one.obs_tm1)
    ref = reference_windows(env, rows, 4, 3, gamma)
    by_start = {shown(env, lane, w[3])[-1].tobytes(): w for (_, lane), w in ref.items()}
    for i in np.flatnonzero(three.mask):
        ret, done, discount, _, _ = by_start[three.obs_tm1[i, -1].tobytes()]
        np.testing.assert_allclose([three.reward_t[i], three.discount_t[i]], [ret, discount], rtol=1e-5, atol=1e-6)
        assert three.done_t[i] == done


# The scenarios below all use frame_stack 4, n_step 3 and gamma 0.5 (one compile, exact sums).
def window(state, step):
    """The window starting at lane 0's step `step` (written at slot step % SLOTS)."""
    t = jnp.array([step % SLOTS])
    return jax.device_get(windows_at(state, t, jnp.array([0]), frame_stack=4, n_step=3, gamma=0.5))


def scripted_reward(t):
    """The clipped reward of the step that reaches obs t in ScriptedVectorEnv."""
    return float(np.clip(5.0 * ((t % 3) - 1), -1, 1))


def test_long_episode_sums_n_rewards_and_bootstraps_n_steps_on():
    """One long episode: the window is n steps, obs_t the stack at slot t+n (not t+1)."""
    env = scripted_env([[100], [100]], 4, [[], []], [[], []])
    state, rows = drive(env, 4, 12)
    b = window(state, 4)
    assert b.mask[0] == 1 and b.done_t[0] == 0
    expected = sum(0.5**j * scripted_reward(5 + j) for j in range(3))
    np.testing.assert_allclose([b.reward_t[0], b.discount_t[0]], [expected, 0.125])
    assert np.array_equal(b.obs_t[0], shown(env, 0, 7))
    check_against_reference(env, rows, state, 4, 3, 0.5)


def test_window_stops_at_a_terminal():
    """Episodes of 6 steps: from t=4 the window is 2 steps and ends in done, short of the next episode."""
    env = scripted_env([[6], [6]], 4, [[], []], [[], []])
    state, rows = drive(env, 4, 12)
    b = window(state, 4)
    assert b.mask[0] == 1 and b.done_t[0] == 1
    np.testing.assert_allclose([b.reward_t[0], b.discount_t[0]], [scripted_reward(5) + 0.5 * scripted_reward(6), 0.25])
    assert np.array_equal(b.obs_t[0], shown(env, 0, 6))  # the terminal obs, which done keeps out of the target
    check_against_reference(env, rows, state, 4, 3, 0.5)


def test_window_stops_at_a_life_loss():
    """A life lost on reaching t=5 ends the window there with done, though the episode goes on."""
    env = scripted_env([[50], [50]], 4, [[5], []], [[], []])
    state, rows = drive(env, 4, 12)
    b = window(state, 3)
    assert b.mask[0] == 1 and b.done_t[0] == 1
    np.testing.assert_allclose([b.reward_t[0], b.discount_t[0]], [scripted_reward(4) + 0.5 * scripted_reward(5), 0.25])
    check_against_reference(env, rows, state, 4, 3, 0.5)


def test_truncation_bootstraps_from_the_last_real_obs_with_gamma_to_the_steps_taken():
    """Episodes truncated at t=6: from t=4 the window is 2 steps, no done, discount gamma^2, obs_t the final obs."""
    env = scripted_env([[50], [50]], 4, [[], []], [[6], []])
    state, rows = drive(env, 4, 12)
    assert not np.asarray(state.valid)[6, 0] and not np.asarray(state.done)[:, 0].any()
    b = window(state, 4)
    assert b.mask[0] == 1 and b.done_t[0] == 0
    np.testing.assert_allclose([b.reward_t[0], b.discount_t[0]], [scripted_reward(5) + 0.5 * scripted_reward(6), 0.25])
    assert np.array_equal(b.obs_t[0], shown(env, 0, 6))
    check_against_reference(env, rows, state, 4, 3, 0.5)


def test_window_stops_at_the_write_head():
    """A wrapped buffer of one long episode: the rows after the newest are older steps of the same episode,
    valid and not done, so only the write-head cut keeps a window from running on into them."""
    env = scripted_env([[100], [100]], 4, [[], []], [[], []])
    steps = 20
    state, rows = drive(env, 4, steps)
    newest = steps - 1
    for start in (newest - 3, newest - 2, newest - 1):
        b = window(state, start)
        assert b.mask[0] == 1 and b.done_t[0] == 0
        np.testing.assert_allclose(b.discount_t[0], 0.5 ** (newest - start))
        assert np.array_equal(b.obs_t[0], shown(env, 0, newest))
    assert window(state, newest).mask[0] == 0
    check_against_reference(env, rows, state, 4, 3, 0.5)
