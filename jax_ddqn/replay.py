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


class ReplayState(NamedTuple):
    frames: jax.Array  # [T, N, H, W] uint8: newest frame of obs_t
    action: jax.Array  # [T, N] uint8: a_t
    reward: jax.Array  # [T, N] float32: r_{t+1} (as learned from, i.e. clipped)
    done: jax.Array  # [T, N] bool: obs_{t+1} ends bootstrapping (terminal or life loss)
    valid: jax.Array  # [T, N] bool: obs_t is not an episode's final obs, so slot t+1 follows it
    first: jax.Array  # [T, N] bool: obs_t is the first obs of an episode
    write_index: jax.Array  # [] int32: slot the next row goes to
    size: jax.Array  # [] int32: rows written so far, at most T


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
    obs_t: jax.Array  # [B, C, H, W] uint8
    mask: jax.Array  # [B] float32: 1.0 for a real transition (0.0 only if resampling ran out)


def init(capacity: int, num_envs: int, frame_shape: tuple[int, int], frame_stack: int) -> ReplayState:
    """An empty buffer of `capacity` transitions split into `num_envs` equal lanes."""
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
    )


def add(state: ReplayState, row: StepRow) -> ReplayState:
    """Write one row for all lanes, overwriting the oldest once full. O(1) in capacity under donation."""
    slots, lanes = state.action.shape
    chex.assert_shape(row.frame, (lanes,) + state.frames.shape[2:])
    chex.assert_type(row.frame, jnp.uint8)
    chex.assert_shape([row.action, row.reward, row.done, row.valid, row.first], (lanes,))
    w = state.write_index

    def put(buffer, value):
        return jax.lax.dynamic_update_index_in_dim(buffer, value.astype(buffer.dtype), w, axis=0)

    return ReplayState(
        frames=put(state.frames, row.frame),
        action=put(state.action, row.action),
        reward=put(state.reward, row.reward),
        done=put(state.done, row.done),
        valid=put(state.valid, row.valid),
        first=put(state.first, row.first),
        write_index=(w + 1) % slots,
        size=jnp.minimum(state.size + 1, slots),
    )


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


def sample(state: ReplayState, key: chex.PRNGKey, batch_size: int, frame_stack: int,
           draws_per_item: int = 8) -> Batch:
    """Uniform over valid transitions.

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
    return transitions_at(state, t, lane, frame_stack)


def transitions_at(state: ReplayState, t: jax.Array, lane: jax.Array, frame_stack: int) -> Batch:
    """The transitions starting at slots `t` [B] of lanes `lane` [B], stacks rebuilt; mask marks the valid ones."""
    slots = state.action.shape[0]
    mask = _is_sampleable(state, t, lane, frame_stack)
    offsets = jnp.arange(-(frame_stack - 1), 2)  # [C + 1]: the stack and its successor frame
    rows = (t[:, None] + offsets[None, :]) % slots  # [B, C + 1]
    window = state.frames[rows, lane[:, None]]  # [B, C + 1, H, W]
    first = state.first[rows, lane[:, None]]  # [B, C + 1]
    return Batch(
        obs_tm1=_stack(window[:, :-1], first[:, :-1]),
        action_tm1=state.action[t, lane].astype(jnp.int32),
        reward_t=state.reward[t, lane],
        done_t=state.done[t, lane].astype(jnp.float32),
        obs_t=_stack(window[:, 1:], first[:, 1:]),
        mask=mask.astype(jnp.float32),
    )


def bytes_per_transition(state: ReplayState) -> float:
    slots, lanes = state.action.shape
    per_row = sum(x.nbytes for x in state[:6])
    return per_row / (slots * lanes)
