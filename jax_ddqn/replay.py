"""Flat circular replay buffer in pure JAX that stores each frame once.

Layout: arrays of shape [T, N, ...] where N = num_envs lanes and T = capacity / N
slots per lane. Every env step writes one row (all lanes) at `write_index`. A slot
holds the newest frame of the observation an action was taken from, that action,
and what followed it (reward, learning terminal). The next observation is the next
slot of the same lane; frame stacks are rebuilt at sample time from consecutive
slots, with frames that precede the episode's first frame zeroed, exactly as
ALE's frame stack pads at reset.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from jax_ddqn import prioritized as sum_tree  # `prioritized` is init's keyword


class ReplayState(NamedTuple):
    frames: jax.Array  # [T, N, H, W] uint8: newest frame of obs_t
    action: jax.Array  # [T, N] uint8: a_t
    reward: jax.Array  # [T, N] float32: r_{t+1} (as learned from, i.e. clipped)
    done: jax.Array  # [T, N] bool: obs_{t+1} ends bootstrapping (terminal or life loss)
    valid: jax.Array  # [T, N] bool: obs_t is not an episode's final obs, so slot t+1 follows it
    first: jax.Array  # [T, N] bool: obs_t is the first obs of an episode
    write_index: jax.Array  # [] int32: slot the next row goes to
    size: jax.Array  # [] int32: rows written so far, at most T
    # Prioritized replay only (None, an empty pytree, for uniform replay): leaf t * N + n is slot t of lane n.
    # Invariant kept by `add`: a leaf is > 0 exactly where `_is_sampleable`, so the tree never draws an
    # auto-reset step, the newest row (successor unwritten) or a slot without a full stack behind it.
    priority: sum_tree.SumTree | None = None
    max_priority: jax.Array | None = None  # [] float32: the largest priority set so far; new rows get it


class StepRow(NamedTuple):
    """One env step of every lane, as the host hands it to `add`."""

    frame: jax.Array  # [N, H, W] uint8
    action: jax.Array  # [N] integer
    reward: jax.Array  # [N] float32
    done: jax.Array  # [N] bool
    valid: jax.Array  # [N] bool
    first: jax.Array  # [N] bool


class Batch(NamedTuple):
    """Transitions for the learner: `_tm1` is the state acted in, `_t` the one reached."""

    obs_tm1: jax.Array  # [B, C, H, W] uint8
    action_tm1: jax.Array  # [B] int32
    reward_t: jax.Array  # [B] float32
    done_t: jax.Array  # [B] float32 (1.0 = do not bootstrap)
    discount_t: jax.Array  # [B] float32: gamma^k, k = rewards summed (the bootstrap's discount)
    obs_t: jax.Array  # [B, C, H, W] uint8
    mask: jax.Array  # [B] float32: 1.0 for a real transition (0.0 only if resampling ran out or the sum tree is empty)


def init(
    capacity: int, num_envs: int, frame_shape: tuple[int, int], frame_stack: int, *, prioritized: bool = False
) -> ReplayState:
    """An empty buffer of `capacity` transitions split into `num_envs` equal lanes, with a sum tree if `prioritized`."""
    if capacity % num_envs:
        raise ValueError(f"capacity={capacity} must be a multiple of num_envs={num_envs}")
    slots = capacity // num_envs
    if slots < frame_stack + 2:
        raise ValueError(f"capacity/num_envs={slots} slots per lane; need at least frame_stack+2={frame_stack + 2}")
    shape = (slots, num_envs)
    return ReplayState(
        frames=jnp.zeros(shape + tuple(frame_shape), jnp.uint8),
        action=jnp.zeros(shape, jnp.uint8),
        reward=jnp.zeros(shape, jnp.float32),
        done=jnp.zeros(shape, jnp.bool_),
        valid=jnp.zeros(shape, jnp.bool_),
        first=jnp.zeros(shape, jnp.bool_),
        write_index=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        priority=sum_tree.init(capacity) if prioritized else None,
        max_priority=jnp.ones((), jnp.float32) if prioritized else None,
    )


def for_config(c) -> ReplayState:
    """The empty buffer a run of config `c` (jax_ddqn.config.Config) keeps: one device's, one seed's."""
    frame = (c.screen_size, c.screen_size)
    return init(c.replay_capacity, c.num_envs, frame, c.frame_stack, prioritized=c.per_alpha > 0)


def add(state: ReplayState, row: StepRow, *, frame_stack: int | None = None) -> ReplayState:
    """Write one row for all lanes, overwriting the oldest once full. O(1) in capacity under donation.

    A prioritized buffer needs `frame_stack` (static) to keep its tree's zeros where a slot has no full
    stack behind it; the state holds only arrays, so it cannot carry that number itself.
    """
    if state.priority is not None and frame_stack is None:
        raise ValueError("a prioritized buffer's add needs frame_stack= (which slots have a full stack behind them)")
    slots, lanes = state.action.shape
    chex.assert_shape(row.frame, (lanes,) + state.frames.shape[2:])
    chex.assert_type(row.frame, jnp.uint8)
    chex.assert_shape([row.action, row.reward, row.done, row.valid, row.first], (lanes,))
    w = state.write_index

    def put(buffer, value):
        return jax.lax.dynamic_update_index_in_dim(buffer, value.astype(buffer.dtype), w, axis=0)

    new = ReplayState(
        frames=put(state.frames, row.frame),
        action=put(state.action, row.action),
        reward=put(state.reward, row.reward),
        done=put(state.done, row.done),
        valid=put(state.valid, row.valid),
        first=put(state.first, row.first),
        write_index=(w + 1) % slots,
        size=jnp.minimum(state.size + 1, slots),
        priority=state.priority,
        max_priority=state.max_priority,
    )
    if state.priority is None:
        return new
    return new._replace(priority=_refresh_priorities(new, w, frame_stack))


def _refresh_priorities(state: ReplayState, w: jax.Array, frame_stack: int) -> sum_tree.SumTree:
    """The tree after row `w` was written to `state`: only three rows per lane can change sampleability.

    The window of start slots is [oldest + frame_stack - 1, newest - 1] (`_is_sampleable`). Writing row w
    makes w the newest (successor unwritten: not sampleable, and if the buffer was full it overwrote the
    oldest row), makes w - 1 the newest start slot (sampleable if valid[w - 1]), and once full moves the
    oldest row on by one, so the row at the new age frame_stack - 2 loses the full stack behind it. Each
    of the three rows gets max_priority where `_is_sampleable` else 0, so one batched tree update of 3N
    leaves keeps the invariant; rows that stay sampleable keep the priorities the learner gave them. Before
    the buffer is full the third row is one that was never sampleable (zeroed again, harmlessly). The rows
    coincide in corner cases (once full, frame_stack = 1 makes the third row w itself; at size frame_stack
    it is w - 1), and then the same rule gives them the same value, as `sum_tree.update` needs.
    """
    slots, lanes = state.action.shape
    oldest = (state.write_index - state.size) % slots
    rows = jnp.stack([w, (w - 1) % slots, (oldest + frame_stack - 2) % slots])  # [3]
    t = jnp.repeat(rows, lanes)  # [3N]
    lane = jnp.tile(jnp.arange(lanes), 3)  # [3N]
    ok = _is_sampleable(state, t, lane, frame_stack)
    leaves = (t * lanes + lane).astype(jnp.int32)
    return sum_tree.update(state.priority, leaves, jnp.where(ok, state.max_priority, 0.0).astype(jnp.float32))


def num_candidate_slots(state: ReplayState, frame_stack: int) -> jax.Array:
    """Per-lane slots a transition may start at: a full stack of history behind, its successor written."""
    return jnp.maximum(state.size - frame_stack, 0)


def can_sample(state: ReplayState, frame_stack: int) -> jax.Array:
    return num_candidate_slots(state, frame_stack) > 0


def _is_sampleable(state: ReplayState, t: jax.Array, lane: jax.Array, frame_stack: int) -> jax.Array:
    slots = state.action.shape[0]
    oldest = (state.write_index - state.size) % slots
    age = (t - oldest) % slots  # 0 = oldest retained row
    in_window = (age >= frame_stack - 1) & (age <= state.size - 2)
    return in_window & state.valid[t, lane]


def _keep_frames(first: jax.Array) -> jax.Array:
    """[B, C] episode-start flags of one stack (old -> new) -> which frames belong to the newest frame's episode."""
    newest_first = first[:, ::-1].astype(jnp.int32)
    starts_newer = jnp.cumsum(newest_first, axis=1) - newest_first  # firsts strictly newer than this frame
    return (starts_newer == 0)[:, ::-1]


def _stack(frames: jax.Array, first: jax.Array) -> jax.Array:
    keep = _keep_frames(first)
    return jnp.where(keep[:, :, None, None], frames, jnp.zeros_like(frames))


def sample(
    state: ReplayState,
    key: chex.PRNGKey,
    batch_size: int,
    frame_stack: int,
    draws_per_item: int = 8,
    *,
    n_step: int = 1,
    gamma: float | jax.Array = 0.99,
    horizon: jax.Array | None = None,
) -> Batch:
    """Uniform over valid transitions, as n-step windows from them (see `transitions_at`).

    Each item takes the first valid one of `draws_per_item` uniform draws: invalid slots
    (auto-reset steps) are about 1 in an episode length, so a miss on all draws is
    vanishingly rare and comes back with mask 0. Fixed draws rather than a while_loop:
    XLA copies a loop's operands, which here would be the whole buffer on every call.
    """
    slots, lanes = state.action.shape
    count = jnp.maximum(num_candidate_slots(state, frame_stack), 1)
    oldest = (state.write_index - state.size) % slots
    k_age, k_lane = jax.random.split(key)
    shape = (draws_per_item, batch_size)
    ts = (oldest + frame_stack - 1 + jax.random.randint(k_age, shape, 0, count)) % slots  # [D, B]
    lanes_drawn = jax.random.randint(k_lane, shape, 0, lanes)  # [D, B]
    ok = _is_sampleable(state, ts, lanes_drawn, frame_stack)  # [D, B]
    pick = jnp.argmax(ok, axis=0)  # first valid draw (0 when none is)
    t = jnp.take_along_axis(ts, pick[None], axis=0)[0]  # [B]
    lane = jnp.take_along_axis(lanes_drawn, pick[None], axis=0)[0]  # [B]
    return transitions_at(state, t, lane, frame_stack, n_step=n_step, gamma=gamma, horizon=horizon)


def sample_prioritized(
    state: ReplayState,
    key: chex.PRNGKey,
    batch_size: int,
    frame_stack: int,
    *,
    n_step: int = 1,
    gamma: float | jax.Array = 0.99,
    horizon: jax.Array | None = None,
) -> tuple[Batch, jax.Array]:
    """(transitions drawn in proportion to priority, their leaves [B] int32) from a prioritized buffer.

    The tree's zeros are exactly the slots `transitions_at` would mask, so every item comes back with
    mask 1 while any priority is positive; with none (an empty tree) every mask is 0 and the learner
    learns nothing from the batch, as after a uniform miss. The leaves are clamped into the capacity
    because an empty tree's draws land on the last leaf, which may be padding.
    """
    slots, lanes = state.action.shape
    leaves = jnp.minimum(sum_tree.sample(state.priority, key, batch_size), slots * lanes - 1)  # [B]
    batch = transitions_at(
        state, leaves // lanes, leaves % lanes, frame_stack, n_step=n_step, gamma=gamma, horizon=horizon
    )
    return batch._replace(mask=batch.mask * (sum_tree.total(state.priority) > 0)), leaves


def _window_steps(state: ReplayState, steps: jax.Array, lane: jax.Array) -> jax.Array:
    """Slots [B, n] of a window's steps -> k [B], how many of them it sums (1..n)."""
    slots = state.action.shape[0]
    nexts = (steps + 1) % slots  # [B, n]: the obs each step reaches
    ends = (
        state.done[steps, lane[:, None]]  # a terminal or life loss: nothing to bootstrap from
        | ~state.valid[nexts, lane[:, None]]  # reached an episode's final obs: the next slot is a reset step
        | (nexts == (state.write_index - 1) % slots)
    )  # reached the newest row: unwritten or oldest rows follow
    ends = ends | (jnp.arange(ends.shape[1]) == ends.shape[1] - 1)  # the n-th step ends it anyway
    return jnp.argmax(ends, axis=1) + 1  # up to and including the first step that ends it


def _stack_at(state: ReplayState, newest: jax.Array, lane: jax.Array, frame_stack: int) -> jax.Array:
    """The obs [B, C, H, W] whose newest frames are at slots `newest` [B] of lanes `lane` [B]."""
    rows = (newest[:, None] + jnp.arange(-(frame_stack - 1), 1)[None, :]) % state.action.shape[0]  # [B, C]
    return _stack(state.frames[rows, lane[:, None]], state.first[rows, lane[:, None]])


def transitions_at(
    state: ReplayState,
    t: jax.Array,
    lane: jax.Array,
    frame_stack: int,
    *,
    n_step: int = 1,
    gamma: float | jax.Array = 0.99,
    horizon: jax.Array | None = None,
) -> Batch:
    """The n-step transitions starting at slots `t` [B] of lanes `lane` [B], stacks rebuilt; mask marks the valid ones.

    A start t is valid as for one step (`_is_sampleable`). Step j = 0, 1, ... of the window is slot
    t+j: it adds gamma^j reward[t+j], and the window ends after it, so k = j+1 steps count, at the
    first j where
      - done[t+j]: obs_{t+j+1} is a terminal or a life loss; done_t = 1, no bootstrap;
      - not valid[t+j+1]: obs_{t+j+1} is an episode's final obs (a truncation, as a terminal is
        caught above), and slot t+j+2 is ALE's reset step: bootstrap from that last real obs;
      - slot t+j+1 is the newest written row (the write head's predecessor): its successor is
        unwritten (or, once wrapped, the oldest row), so bootstrap from it;
      - j = n_step-1.
    Then obs_t is the stack at slot t+k, discount_t = gamma^k and done_t = done[t+k-1]. Every slot the
    window uses lies from t-(frame_stack-1) to the newest row, inside one episode; the steps after
    its end are gathered too (fixed shape [B, n], no loop) but masked out. n_step=1 gives k = 1: the
    one-step transition, with discount_t = gamma.

    `horizon` ([] int in 1..n_step, traced; None: n_step) ends every window after at most that many steps, as
    n_step=horizon would, in the fixed [B, n_step] shape: the annealed n of jax_ddqn/horizon.py. gamma may be
    traced too.
    """
    if n_step < 1:
        raise ValueError(f"n_step={n_step} must be >= 1")
    slots = state.action.shape[0]
    steps = (t[:, None] + jnp.arange(n_step)[None, :]) % slots  # [B, n]: slots t .. t+n-1
    k = _window_steps(state, steps, lane)  # [B]
    if horizon is not None:
        k = jnp.minimum(k, horizon)  # the window ends at its horizon too: n_step=horizon's first end
    rewards = state.reward[steps, lane[:, None]]  # [B, n]
    discounts = jnp.cumprod(jnp.full(n_step, gamma, jnp.float32))  # [n]: gamma^1 .. gamma^n
    # Summed from the first reward rather than from 0.0, so n_step=1 returns reward[t] bit for bit (-0.0 too).
    reward_t = rewards[:, 0]
    for j in range(1, n_step):
        reward_t = reward_t + jnp.where(j < k, discounts[j - 1] * rewards[:, j], 0.0)
    bootstrap = (t + k) % slots  # [B]
    return Batch(
        obs_tm1=_stack_at(state, t, lane, frame_stack),
        action_tm1=state.action[t, lane].astype(jnp.int32),
        reward_t=reward_t,
        done_t=state.done[(bootstrap - 1) % slots, lane].astype(jnp.float32),
        discount_t=discounts[k - 1],
        obs_t=_stack_at(state, bootstrap, lane, frame_stack),
        mask=_is_sampleable(state, t, lane, frame_stack).astype(jnp.float32),
    )


def bytes_per_transition(state: ReplayState) -> float:
    slots, lanes = state.action.shape
    per_row = sum(x.nbytes for x in state[:6])
    return per_row / (slots * lanes)
