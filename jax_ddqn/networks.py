"""The Q-network: a flax module used as a pure function of its params."""

from __future__ import annotations

from typing import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from jax_ddqn.config import ARCHITECTURES, COMPUTE_DTYPES, CONV_IMPLS

# (features, kernel, stride) per conv layer, the hidden dense width, and the conv padding.
ARCHITECTURE_LAYERS: dict[str, tuple[Sequence[tuple[int, int, int]], int, str]] = {
    "nature": (((32, 8, 4), (64, 4, 2), (64, 3, 1)), 512, "VALID"),
    "seed-text": (((64, 8, 4), (128, 4, 2), (128, 3, 1)), 1024, "VALID"),
    # Built for 42x42 (universe-starter-agent's A3C stack): 42 -> 21 -> 11 -> 6 -> 3, so the head sees a
    # 3x3 map; the Nature stack, made for 84x84, ends in a single 1x1 cell at 42x42.
    "a3c42": (((32, 3, 2), (32, 3, 2), (32, 3, 2), (32, 3, 2)), 256, "SAME"),
    # Half a3c42's conv width: a third of its FLOPs, and about half its update time on the 2-core CPU.
    "a3c42-slim": (((16, 3, 2), (16, 3, 2), (16, 3, 2), (16, 3, 2)), 256, "SAME"),
    "tiny": (((8, 8, 4), (8, 4, 2)), 32, "VALID"),
}


class Im2ColConv(nn.Module):
    """Strided conv as strided slices + one matmul; same params, padding and outputs as `nn.Conv`.

    XLA's CPU convolutions are slow for these small Atari layers; a single
    [B*H'*W', k*k*C] x [k*k*C, F] matmul is 1.5-2x faster forward and backward
    (benchmarks/throughput.py), and the kernel layout [kh, kw, C, F] is nn.Conv's.
    """

    features: int
    kernel_size: int
    stride: int
    padding: str = "VALID"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s = self.kernel_size, self.stride
        if self.padding == "SAME":  # XLA's SAME split: the odd pixel of padding goes after
            pads = jax.lax.padtype_to_pads(x.shape[1:3], (k, k), (s, s), "SAME")
            x = jnp.pad(x, ((0, 0), *pads, (0, 0)))
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return im2col_conv(x.astype(self.dtype), kernel.astype(self.dtype), s) + bias.astype(self.dtype)


def im2col_conv(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """VALID conv of NHWC `x` with an HWIO `kernel`: k*k strided slices, concatenated, then one matmul."""
    k, (_, h, w, c), s = kernel.shape[0], x.shape, stride
    out_h, out_w = (h - k) // s + 1, (w - k) // s + 1
    columns = [x[:, i:i + s * (out_h - 1) + 1:s, j:j + s * (out_w - 1) + 1:s, :]
               for i in range(k) for j in range(k)]
    patches = jnp.concatenate(columns, axis=-1)  # [B, H', W', k*k*C], ordered as the kernel's (kh, kw, C)
    return jnp.dot(patches, kernel.reshape(k * k * c, -1))


class QNetwork(nn.Module):
    """uint8 frame stacks [B, C, H, W] in, Q-values [B, n_actions] float32 out.

    `dtype` is what the layers compute in (flax's convention); params and Q-values stay float32 either way.
    """

    n_actions: int
    architecture: str = "nature"
    conv_impl: str = "im2col"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        chex.assert_rank(obs, 4)
        chex.assert_type(obs, jnp.uint8)
        convs, hidden, padding = ARCHITECTURE_LAYERS[self.architecture]
        # Scaling inside the net keeps the replay buffer and host transfers in uint8.
        x = jnp.transpose(obs, (0, 2, 3, 1)).astype(self.dtype) / 255.0  # [B, H, W, C]
        for i, (features, kernel, stride) in enumerate(convs):
            if self.conv_impl == "xla":
                conv = nn.Conv(features, (kernel, kernel), (stride, stride), padding=padding, dtype=self.dtype,
                               name=f"conv_{i}")
            else:
                conv = Im2ColConv(features, kernel, stride, padding, self.dtype, name=f"conv_{i}")
            x = nn.relu(conv(x))
        x = x.reshape((x.shape[0], -1))
        x = nn.relu(nn.Dense(hidden, dtype=self.dtype, name="hidden")(x))
        return nn.Dense(self.n_actions, dtype=self.dtype, name="q")(x).astype(jnp.float32)


def make_network(architecture: str, n_actions: int, conv_impl: str = "im2col",
                 compute_dtype: str = "float32") -> QNetwork:
    if architecture not in ARCHITECTURE_LAYERS:
        raise ValueError(f"unknown architecture {architecture!r}: must be one of {ARCHITECTURES}")
    if conv_impl not in CONV_IMPLS:
        raise ValueError(f"unknown conv_impl {conv_impl!r}: must be one of {CONV_IMPLS}")
    if compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"unknown compute_dtype {compute_dtype!r}: must be one of {COMPUTE_DTYPES}")
    return QNetwork(n_actions=n_actions, architecture=architecture, conv_impl=conv_impl,
                    dtype=jnp.dtype(compute_dtype))
