"""DrQ's random shift (jax_ddqn/augment.py) against numpy's edge padding, its offsets' law, and its wiring into the
learner and both loops. Each docstring names the wrong versions the test was run against and caught; the planted
ones below show the checks fail on them.

With augment_pad 0 the update is the recorded one bit for bit: tests/test_update_reference.py's golden test.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train
from jax_ddqn import ConfigError, augment, checkpoint, make_learner, preset, replay
from jax_ddqn.config import PRESET_NAMES
from jax_ddqn.loop import train as train_run
from jax_ddqn.run_log import read_metrics

N_ACTIONS = 4


def reference_shift(stacks: np.ndarray, offsets: np.ndarray, pad: int, mode: str = "edge") -> np.ndarray:
    """Item b of stacks [B, S, H, W] padded by numpy, cropped at offsets[b] = (row, column): written apart from jax."""
    _, _, height, width = stacks.shape
    out = np.empty_like(stacks)
    for b, (dy, dx) in enumerate(np.asarray(offsets)):
        padded = np.pad(stacks[b], ((0, 0), (pad, pad), (pad, pad)), mode=mode)
        out[b] = padded[:, dy : dy + height, dx : dx + width]
    return out


def random_stacks(seed: int, shape) -> np.ndarray:
    # Values 1..255: no pixel is 0, so a zero border shows wherever it is cropped in.
    return np.random.default_rng(seed).integers(1, 256, shape, dtype=np.uint8)


def assert_matches_reference(random_shift, key, stacks, pad):
    out = jax.jit(random_shift, static_argnums=2)(key, jnp.asarray(stacks), pad)
    assert out.shape == stacks.shape and out.dtype == jnp.uint8
    expected = reference_shift(stacks, augment.shift_offsets(key, stacks.shape[0], pad), pad)
    np.testing.assert_array_equal(np.asarray(out), expected)


# --- planted wrong versions ------------------------------------------------------------------------------------------


def zero_padded(key, stacks, pad):
    """Wrong: a border of zeros instead of the edge pixels repeated."""
    offsets = augment.shift_offsets(key, stacks.shape[0], pad)
    padded = jnp.pad(stacks, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    _, s, h, w = stacks.shape
    return jax.vmap(lambda x, o: jax.lax.dynamic_slice(x, (0, o[0], o[1]), (s, h, w)))(padded, offsets)


def offsets_short_by_one(key, stacks, pad):
    """Wrong: offsets drawn from 0..2*pad-1, so the shift by +pad never happens."""
    offsets = jax.random.randint(key, (stacks.shape[0], 2), 0, 2 * pad, jnp.int32)
    return augment.shift(stacks, offsets, pad)


def one_shift_per_batch(key, stacks, pad):
    """Wrong: every item of the batch moved the same way."""
    offsets = jnp.broadcast_to(augment.shift_offsets(key, 1, pad), (stacks.shape[0], 2))
    return augment.shift(stacks, offsets, pad)


def one_shift_per_frame(key, stacks, pad):
    """Wrong: each frame of a stack moved on its own (a stack's motion torn apart)."""
    b, s, h, w = stacks.shape
    frames = stacks.reshape(b * s, 1, h, w)
    return augment.shift(frames, augment.shift_offsets(key, b * s, pad), pad).reshape(b, s, h, w)


# --- the function ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("pad", [1, 2, 3])
def test_random_shift_matches_numpy_edge_padding(pad):
    """Catches: zero (constant) padding; rows and columns swapped (H != W here); a crop of the wrong window."""
    stacks = random_stacks(pad, (16, 4, 10, 13))
    assert_matches_reference(augment.random_shift, jax.random.PRNGKey(pad), stacks, pad)


def test_the_reference_test_fails_on_zero_padding():
    """The planted zero-padded version differs from the reference, so the test above would catch it."""
    stacks = random_stacks(0, (16, 4, 10, 13))
    with pytest.raises(AssertionError):
        assert_matches_reference(zero_padded, jax.random.PRNGKey(2), stacks, 2)


def test_pad_zero_is_the_identity_and_the_centre_offset_too():
    stacks = jnp.asarray(random_stacks(1, (5, 4, 42, 42)))
    assert augment.random_shift(jax.random.PRNGKey(0), stacks, 0) is stacks
    centre = jnp.full((5, 2), 3, jnp.int32)  # offset pad in each axis: no shift at all
    np.testing.assert_array_equal(augment.shift(stacks, centre, 3), stacks)


def position_coded(batch: int, frames: int, side: int) -> np.ndarray:
    """Every pixel's value names its (row, column), the same image in every frame of every stack."""
    image = (np.arange(side)[:, None] * side + np.arange(side)[None, :]).astype(np.uint8)
    return np.broadcast_to(image, (batch, frames, side, side)).copy()


def recovered_offsets(shifted: np.ndarray, pad: int, side: int) -> np.ndarray:
    """[B, S, 2]: the (row, column) each frame's crop started at, read off the frame alone.

    Output pixel (pad, pad) is padded pixel (pad + dy, pad + dx), that is original pixel (dy, dx): no clamping,
    as dy, dx <= 2 * pad < side. Independent of `shift_offsets`, so the law below is the function's own.
    """
    value = shifted[:, :, pad, pad].astype(np.int64)
    return np.stack([value // side, value % side], axis=-1)


def chi_square_of_offsets(random_shift, pad: int, items: int = 5000) -> float:
    side, frames = 12, 2
    shifted = np.asarray(random_shift(jax.random.PRNGKey(7), jnp.asarray(position_coded(items, frames, side)), pad))
    offsets = recovered_offsets(shifted, pad, side)[:, 0]  # [B, 2]
    cells = 2 * pad + 1
    assert offsets.min() >= 0 and offsets.max() < cells
    counts = np.bincount(offsets[:, 0] * cells + offsets[:, 1], minlength=cells * cells)
    expected = items / cells**2
    return float(((counts - expected) ** 2 / expected).sum())


# Chi-square with (2 * 2 + 1)^2 - 1 = 24 degrees of freedom: 51.2 is its 0.999 quantile. The keys are fixed, so the
# test is deterministic; a right version fails it with probability 0.001 over keys.
CHI2_24_999 = 51.2


def test_offsets_cover_every_shift_uniformly():
    """Catches (planted below): offsets from 0..2*pad-1 (no shift by +pad); one shift for the whole batch."""
    assert chi_square_of_offsets(augment.random_shift, pad=2) < CHI2_24_999


@pytest.mark.parametrize("wrong", [offsets_short_by_one, one_shift_per_batch])
def test_the_uniformity_test_fails_on_planted_offsets(wrong):
    assert chi_square_of_offsets(wrong, pad=2) > 10 * CHI2_24_999


def frames_share_their_shift(random_shift) -> bool:
    side, pad = 12, 2
    shifted = np.asarray(random_shift(jax.random.PRNGKey(3), jnp.asarray(position_coded(64, 4, side)), pad))
    offsets = recovered_offsets(shifted, pad, side)  # [B, S, 2]
    return bool((offsets == offsets[:, :1]).all())


def test_all_frames_of_a_stack_move_together():
    """Catches (planted below): each frame of a stack shifted on its own."""
    assert frames_share_their_shift(augment.random_shift)
    assert not frames_share_their_shift(one_shift_per_frame)


# --- config and CLI --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "value,message",
    [
        (-1, "invalid augment_pad=-1: must be an int in [0, screen_size=42)"),
        (42, "invalid augment_pad=42: must be an int in [0, screen_size=42)"),
        (2.0, "invalid augment_pad=2.0"),
    ],
)
def test_bad_augment_pad_fails_naming_the_field(value, message):
    with pytest.raises(ConfigError) as info:
        preset("tiny", augment_pad=value)
    assert message in str(info.value)


def test_augment_pad_is_off_in_every_preset_and_a_cli_flag():
    assert all(preset(name).augment_pad == 0 for name in PRESET_NAMES)
    config, _ = train.parse(["--preset", "tiny", "--augment-pad", "2"])
    assert config.augment_pad == 2


# --- the learner -----------------------------------------------------------------------------------------------------


def filled_buffer(c, rows: int = 20) -> replay.ReplayState:
    """`rows` env steps of random frames, with a sum tree if `c` uses prioritized replay."""
    prioritized = c.per_alpha > 0
    buffer = replay.init(
        c.replay_capacity, c.num_envs, (c.screen_size, c.screen_size), c.frame_stack, prioritized=prioritized
    )
    rng = np.random.default_rng(0)
    for i in range(rows):
        row = replay.StepRow(
            frame=jnp.asarray(random_stacks(i, (c.num_envs, c.screen_size, c.screen_size))),
            action=jnp.asarray(rng.integers(0, N_ACTIONS, c.num_envs), jnp.int32),
            reward=jnp.asarray(rng.choice([-1.0, 0.0, 1.0], c.num_envs), jnp.float32),
            done=jnp.asarray(rng.random(c.num_envs) < 0.1),
            valid=jnp.ones(c.num_envs, bool),
            first=jnp.full(c.num_envs, i == 0),
        )
        buffer = replay.add(buffer, row, frame_stack=c.frame_stack if prioritized else None)
    return buffer


def learner_config(**kw):
    return preset("tiny", replay_capacity=200, warmup_env_steps=40, batch_size=16, **kw)


@pytest.mark.parametrize("per_alpha", [0.0, 0.6])
def test_sample_and_update_learns_from_both_stacks_shifted_independently(per_alpha):
    """The update is `update` on the sampled batch with obs_tm1 and obs_t shifted as numpy does, at offsets drawn
    from two keys split from one that the sample key gives up. Catches: one key (the same shifts) for both stacks;
    obs_t left unshifted; the shift skipped on the prioritized path; the sample key reused for the shifts."""
    c = learner_config(augment_pad=2, per_alpha=per_alpha)
    learner = make_learner(c, N_ACTIONS)
    state = learner.init(jax.random.PRNGKey(0))
    buffer = filled_buffer(c)
    after, _, metrics = jax.jit(learner.sample_and_update)(state, buffer)

    rng, sample_key = jax.random.split(state.rng)
    sample_key, shift_key = jax.random.split(sample_key)
    if per_alpha:
        batch, _ = replay.sample_prioritized(buffer, sample_key, c.batch_size, c.frame_stack, gamma=c.gamma)
    else:
        batch = replay.sample(buffer, sample_key, c.batch_size, c.frame_stack, gamma=c.gamma)
    k_tm1, k_t = jax.random.split(shift_key)
    shifted = batch._replace(
        obs_tm1=jnp.asarray(reference_shift(np.asarray(batch.obs_tm1), augment.shift_offsets(k_tm1, 16, 2), 2)),
        obs_t=jnp.asarray(reference_shift(np.asarray(batch.obs_t), augment.shift_offsets(k_t, 16, 2), 2)),
    )
    assert not np.array_equal(shifted.obs_tm1, batch.obs_tm1) and not np.array_equal(shifted.obs_t, batch.obs_t)
    expected, expected_metrics = jax.jit(learner.update)(state, shifted)
    # The logged means are unweighted, so PER's importance weights leave them alone: Q(s, a) sees obs_tm1, the
    # target sees obs_t.
    for name in ("q_taken", "target"):
        np.testing.assert_allclose(float(metrics[name]), float(expected_metrics[name]), rtol=1e-5, err_msg=name)
    if not per_alpha:
        jax.tree.map(partial(np.testing.assert_allclose, rtol=1e-5, atol=1e-7), after.params, expected.params)
    np.testing.assert_array_equal(after.rng, rng)  # the learner's own key advances as it does without the shift


def test_augment_pad_zero_leaves_the_sample_and_update_untouched():
    """Catches: the shift key split even with augmentation off, which moves every default run's samples (the
    golden test in tests/test_update_reference.py pins the whole update)."""
    c = learner_config()
    learner = make_learner(c, N_ACTIONS)
    state = learner.init(jax.random.PRNGKey(0))
    buffer = filled_buffer(c)
    after, _, _ = jax.jit(learner.sample_and_update)(state, buffer)
    _, sample_key = jax.random.split(state.rng)
    batch = replay.sample(buffer, sample_key, c.batch_size, c.frame_stack, gamma=c.gamma)
    expected, _ = jax.jit(learner.update)(state, batch)
    jax.tree.map(np.testing.assert_array_equal, after.params, expected.params)


# --- both loops ------------------------------------------------------------------------------------------------------


def test_tiny_preset_trains_with_augmentation_in_both_loops_alike(tmp_path):
    """Smoke: a tiny real-Pong run with augment_pad 2 learns (finite losses) in both loops, and the compiled loop
    ends on the host loop's learner, as it does without augmentation (tests/test_compiled_loop.py)."""
    base = preset(
        "tiny",
        augment_pad=2,
        total_env_steps=512,
        checkpoint_every_env_steps=0,
        log_every_env_steps=128,
        checkpoint_buffer=False,
        progress=False,
    )
    learners = {}
    for loop in ("host", "compiled"):
        c = dataclasses.replace(base, loop=loop, run_dir=str(tmp_path / loop))
        assert train_run(c)["env_steps"] == 512
        losses = [m["loss"] for m in read_metrics(c.run_dir) if m["kind"] == "train" and "loss" in m]
        assert losses and np.isfinite(losses).all()
        template = make_learner(c, 6).init(jax.random.PRNGKey(99))
        learners[loop] = checkpoint.restore_learner(checkpoint.list_checkpoints(c.run_dir)[-1], template)
    assert int(learners["host"].update_count) > 0
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(learners["host"]), jax.device_get(learners["compiled"]))
