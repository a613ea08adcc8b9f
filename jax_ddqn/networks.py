"""The Q-network: a flax module used as a pure function of its params."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from jax_ddqn.config import ARCHITECTURES, CONV_IMPLS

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
# IMPALA's ResNet torso (Espeholt et al. 2018, as Dopamine's ImpalaEncoder builds it): per stack a 3x3 conv of
# stride 1, a 3x3 max pool of stride 2 and two residual blocks (ReLU, conv, ReLU, conv, plus the block's input),
# then a ReLU; at 42x42 the maps go 42 -> 21 -> 11 -> 6, so the dense layer sees 6x6x32. The dense width is
# Dopamine's ImpalaDQNNetwork's.
IMPALA_STACKS, IMPALA_BLOCKS, IMPALA_HIDDEN = (16, 32, 32), 2, 512


class Im2ColConv(nn.Module):
    """Strided conv as strided slices + one matmul; same params, padding and outputs as `nn.Conv`.

    XLA's CPU convolutions are slow for these small Atari layers; a single [B*H'*W', k*k*C] x [k*k*C, F] matmul
    is faster forward and backward (docs/benchmarks.md: the "fused K=2" columns, with and without XLA convs, from
    benchmarks/throughput.py), and the kernel layout [kh, kw, C, F] is nn.Conv's.
    """

    features: int
    kernel_size: int
    stride: int
    padding: str = "VALID"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s = self.kernel_size, self.stride
        if self.padding == "SAME":
            x = pad_same(x, k, s)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return im2col_conv(x, kernel, s) + bias


def pad_same(x: jax.Array, k: int, stride: int, value: float = 0.0) -> jax.Array:
    """NHWC `x` padded with `value` as XLA pads for SAME k x k windows of `stride` (the odd pixel goes after)."""
    pads = jax.lax.padtype_to_pads(x.shape[1:3], (k, k), (stride, stride), "SAME")
    return jnp.pad(x, ((0, 0), *pads, (0, 0)), constant_values=value)


def strided_windows(x: jax.Array, k: int, stride: int) -> list[jax.Array]:
    """The k*k strided slices [B, H', W', C] of NHWC `x` that VALID k x k windows of `stride` read, in the
    kernel's (kh, kw) order: slice (i, j) holds each window's pixel at row i, column j."""
    (h, w), s = x.shape[1:3], stride
    out_h, out_w = (h - k) // s + 1, (w - k) // s + 1
    return [
        x[:, i : i + s * (out_h - 1) + 1 : s, j : j + s * (out_w - 1) + 1 : s, :] for i in range(k) for j in range(k)
    ]


def max_pool_3x3_stride_2(x: jax.Array) -> jax.Array:
    """`nn.max_pool(x, (3, 3), (2, 2), "SAME")` of NHWC `x`, as the max of the nine strided windows of the map
    padded with -inf: the im2col network's pool, one elementwise op per slice."""
    return functools.reduce(jnp.maximum, strided_windows(pad_same(x, 3, 2, -jnp.inf), 3, 2))


def im2col_conv(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """VALID conv of NHWC `x` with an HWIO `kernel`: its k*k strided windows, concatenated, then one matmul."""
    k, c = kernel.shape[0], x.shape[-1]
    patches = jnp.concatenate(strided_windows(x, k, stride), axis=-1)  # [B, H', W', k*k*C], the kernel's order
    return jnp.dot(patches, kernel.reshape(k * k * c, -1))


class NoisyDense(nn.Module):
    """Dense layer with factorised Gaussian noise on its weights and bias (Fortunato et al. 2018, eq. 10-11).

    w = mu_w + sigma_w * (f(e_in) f(e_out)^T), b = mu_b + sigma_b * f(e_out), f(x) = sign(x) sqrt|x|, with
    e_in, e_out standard normal from `key`. One noise sample per call, shared by the whole batch (the paper's
    choice for factorised noise). `key=None` gives the mean network, mu alone.
    """

    features: int
    sigma0: float = 0.5

    @nn.compact
    def __call__(self, x: jax.Array, key: jax.Array | None) -> jax.Array:
        fan_in = x.shape[-1]
        bound = 1.0 / jnp.sqrt(fan_in)
        uniform = lambda k, shape: jax.random.uniform(k, shape, jnp.float32, -bound, bound)  # noqa: E731
        sigma = nn.initializers.constant(self.sigma0 / jnp.sqrt(fan_in))
        mu_w = self.param("mu_kernel", uniform, (fan_in, self.features))
        mu_b = self.param("mu_bias", uniform, (self.features,))
        sigma_w = self.param("sigma_kernel", sigma, (fan_in, self.features))
        sigma_b = self.param("sigma_bias", sigma, (self.features,))
        w, b = mu_w, mu_b
        if key is not None:
            k_in, k_out = jax.random.split(key)
            f = lambda e: jnp.sign(e) * jnp.sqrt(jnp.abs(e))  # noqa: E731
            e_in, e_out = f(jax.random.normal(k_in, (fan_in,))), f(jax.random.normal(k_out, (self.features,)))
            w, b = w + sigma_w * jnp.outer(e_in, e_out), b + sigma_b * e_out
        return jnp.dot(x, w) + b


def dueling_q(value: jax.Array, advantage: jax.Array) -> jax.Array:
    """Q = V + A - mean_a A (Wang et al. 2016, eq. 9): value [B, 1], advantage [B, A] -> [B, A]."""
    chex.assert_rank([value, advantage], 2)
    chex.assert_axis_dimension(value, 1, 1)
    return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)


class QNetwork(nn.Module):
    """uint8 frame stacks [B, C, H, W] in, Q-values [B, n_actions] float32 out.

    `dueling` splits the dense part into a value and an advantage stream of the same width; `noisy` makes the
    dense layers `NoisyDense`, whose noise comes from `noise_key` (None: the mean network, as evaluation uses).
    `layer_norm` puts a LayerNorm between every conv or hidden dense layer and its ReLU, as PQN's network does
    (Gallici et al. 2024): over the channels at each position of a conv map, over the units of a hidden layer. The
    output layers (q, value, advantage) stay unnormalised. Off, the params tree is the one without the switch.
    `num_atoms` N > 0 gives each action N outputs, [B, n_actions, N] (Dopamine's word for a distributional head's
    outputs): the quantile head's quantiles (QR-DQN), the histogram head's logits (HL-Gauss); each output layer N
    times as wide; with dueling, V + A - mean_a A per atom. 0: the scalar head, its params tree unchanged.
    """

    n_actions: int
    architecture: str = "nature"
    conv_impl: str = "im2col"
    dueling: bool = False
    noisy: bool = False
    noisy_sigma0: float = 0.5
    layer_norm: bool = False
    num_atoms: int = 0

    def _norm_relu(self, x: jax.Array, name: str) -> jax.Array:
        # flax's LayerNorm reduces over the last axis only, as PQN's `nn.LayerNorm()`: channels, for a conv map.
        return nn.relu(nn.LayerNorm(name=f"{name}_norm")(x) if self.layer_norm else x)

    def _conv(self, features: int, kernel: int, stride: int, padding: str, name: str) -> nn.Module:
        if self.conv_impl == "xla":
            return nn.Conv(features, (kernel, kernel), (stride, stride), padding=padding, name=name)
        return Im2ColConv(features, kernel, stride, padding, name=name)

    def _impala_torso(self, x: jax.Array) -> jax.Array:
        """[B, H, W, C] -> [B, H/8, W/8, 32] (rounded up): IMPALA_STACKS's stacks, then a ReLU."""
        for s, features in enumerate(IMPALA_STACKS):
            x = self._conv(features, 3, 1, "SAME", f"stack_{s}")(x)
            if self.conv_impl == "xla":
                x = nn.max_pool(x, (3, 3), (2, 2), "SAME")
            else:
                x = max_pool_3x3_stride_2(x)
            for b in range(IMPALA_BLOCKS):
                inner = self._conv(features, 3, 1, "SAME", f"stack_{s}_block_{b}_0")(nn.relu(x))
                x = x + self._conv(features, 3, 1, "SAME", f"stack_{s}_block_{b}_1")(nn.relu(inner))
        return nn.relu(x)

    def _hidden(self, x: jax.Array, features: int, name: str, key: jax.Array | None) -> jax.Array:
        return self._norm_relu(self._dense(x, features, name, key), name)

    def _dense(self, x: jax.Array, features: int, name: str, key: jax.Array | None) -> jax.Array:
        if self.noisy:
            return NoisyDense(features, self.noisy_sigma0, name=name)(x, key)
        return nn.Dense(features, name=name)(x)

    @nn.compact
    def __call__(self, obs: jax.Array, noise_key: jax.Array | None = None) -> jax.Array:
        chex.assert_rank(obs, 4)
        chex.assert_type(obs, jnp.uint8)
        # Scaling inside the net keeps the replay buffer and host transfers in uint8.
        x = jnp.transpose(obs, (0, 2, 3, 1)).astype(jnp.float32) / 255.0  # [B, H, W, C]
        if self.architecture == "impala":
            x, hidden = self._impala_torso(x), IMPALA_HIDDEN
        else:
            convs, hidden, padding = ARCHITECTURE_LAYERS[self.architecture]
            for i, (features, kernel, stride) in enumerate(convs):
                x = self._norm_relu(self._conv(features, kernel, stride, padding, f"conv_{i}")(x), f"conv_{i}")
        x = x.reshape((x.shape[0], -1))
        keys = list(jax.random.split(noise_key, 4)) if noise_key is not None else [None] * 4
        n = max(self.num_atoms, 1)  # outputs per action
        if not self.dueling:
            q = self._dense(self._hidden(x, hidden, "hidden", keys[0]), self.n_actions * n, "q", keys[1])
            return self._per_atom(q)
        value = self._dense(self._hidden(x, hidden, "value_hidden", keys[0]), n, "value", keys[1])
        advantage = self._dense(
            self._hidden(x, hidden, "advantage_hidden", keys[2]), self.n_actions * n, "advantage", keys[3]
        )
        if not self.num_atoms:
            return dueling_q(value, advantage)
        # [B, 1, N] and [B, A, N], combined atom by atom: the mean is over actions, never over atoms.
        per_atom = jax.vmap(dueling_q, in_axes=-1, out_axes=-1)
        return per_atom(value.reshape(-1, 1, n), self._per_atom(advantage))

    def _per_atom(self, x: jax.Array) -> jax.Array:
        """[B, A * N] -> [B, A, N] for a head of N atoms; the scalar head's [B, A] as it is."""
        return x.reshape(x.shape[0], self.n_actions, self.num_atoms) if self.num_atoms else x


def make_network(
    architecture: str,
    n_actions: int,
    conv_impl: str = "im2col",
    *,
    dueling: bool = False,
    noisy: bool = False,
    noisy_sigma0: float = 0.5,
    layer_norm: bool = False,
    num_atoms: int = 0,
) -> QNetwork:
    if architecture not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {architecture!r}: must be one of {ARCHITECTURES}")
    if conv_impl not in CONV_IMPLS:
        raise ValueError(f"unknown conv_impl {conv_impl!r}: must be one of {CONV_IMPLS}")
    return QNetwork(
        n_actions=n_actions,
        architecture=architecture,
        conv_impl=conv_impl,
        dueling=dueling,
        noisy=noisy,
        noisy_sigma0=noisy_sigma0,
        layer_norm=layer_norm,
        num_atoms=num_atoms,
    )
