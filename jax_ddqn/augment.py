"""DrQ's random-shift augmentation of sampled observation stacks: edge-pad, then crop back at a random offset."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def shift_offsets(key: chex.PRNGKey, batch_size: int, pad: int) -> jax.Array:
    """Where each item's crop starts in its padded frame: [B, 2] int32 (row, column), each uniform on 0..2*pad.

    One offset per stack, not per frame: the frames of a stack must move together, or the motion the stack
    encodes (the ball's velocity) would be corrupted.
    """
    return jax.random.randint(key, (batch_size, 2), 0, 2 * pad + 1, jnp.int32)


def shift(stacks: jax.Array, offsets: jax.Array, pad: int) -> jax.Array:
    """stacks [B, S, H, W] edge-padded by `pad` on H and W, item b cropped back to H x W at offsets[b] -> [B, S, H, W].

    Edge ("replicate") padding as DrQ's: a border of zeros would be an edge the game never shows.
    """
    chex.assert_rank(stacks, 4)
    chex.assert_shape(offsets, (stacks.shape[0], 2))
    _, frames, height, width = stacks.shape
    padded = jnp.pad(stacks, ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")  # [B, S, H + 2p, W + 2p]

    def crop(stack, offset):  # [S, H + 2p, W + 2p], [2] -> [S, H, W]
        return jax.lax.dynamic_slice(stack, (0, offset[0], offset[1]), (frames, height, width))

    return jax.vmap(crop)(padded, offsets)


def random_shift(key: chex.PRNGKey, stacks: jax.Array, pad: int) -> jax.Array:
    """stacks [B, S, H, W] each moved by up to `pad` pixels in each axis (DrQ, Kostrikov et al. 2020): the same
    shift for all frames of a stack, an independent one per item, drawn from `key`. Same shape and dtype; pad 0
    returns `stacks` unchanged."""
    if pad == 0:
        return stacks
    return shift(stacks, shift_offsets(key, stacks.shape[0], pad), pad)
