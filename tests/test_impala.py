"""IMPALA's ResNet torso (`--architecture impala`): the forward pass against a numpy network written apart from
flax, its max pool against a numpy pool, both conv implementations equal, and the map sizes the head sees. The
planted wrong versions below show the numpy check fails on them."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_ddqn.config import ConfigError, preset, validate
from jax_ddqn.networks import IMPALA_BLOCKS, IMPALA_HIDDEN, IMPALA_STACKS, QNetwork, make_network, max_pool_3x3_stride_2
from tests.test_layer_norm import np_conv, random_obs

N_ACTIONS = 4


def np_max_pool(x: np.ndarray) -> np.ndarray:
    """3x3 windows of stride 2 over NHWC `x`, SAME as XLA pads (the odd pixel after), padding never the max."""
    b, h, w, c = x.shape
    out_h, out_w = -(-h // 2), -(-w // 2)
    pad_h, pad_w = max((out_h - 1) * 2 + 3 - h, 0), max((out_w - 1) * 2 + 3 - w, 0)
    top, left = pad_h // 2, pad_w // 2
    out = np.empty((b, out_h, out_w, c), x.dtype)
    for i in range(out_h):
        for j in range(out_w):
            rows = slice(max(2 * i - top, 0), min(2 * i - top + 3, h))
            cols = slice(max(2 * j - left, 0), min(2 * j - left + 3, w))
            out[:, i, j] = x[:, rows, cols].max(axis=(1, 2))
    return out


def np_impala_q(params: dict, obs: np.ndarray) -> np.ndarray:
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    relu = lambda v: np.maximum(v, 0.0)  # noqa: E731
    conv = lambda v, name: np_conv(v, p[name]["kernel"], p[name]["bias"], 1, "SAME")  # noqa: E731
    x = np.transpose(obs, (0, 2, 3, 1)).astype(np.float64) / 255.0
    for s in range(len(IMPALA_STACKS)):
        x = np_max_pool(conv(x, f"stack_{s}"))
        for b in range(IMPALA_BLOCKS):
            x = x + conv(relu(conv(relu(x), f"stack_{s}_block_{b}_0")), f"stack_{s}_block_{b}_1")
    x = relu(x).reshape(x.shape[0], -1)
    hidden = relu(x @ p["hidden"]["kernel"] + p["hidden"]["bias"])
    return hidden @ p["q"]["kernel"] + p["q"]["bias"]


def assert_matches_numpy(net: QNetwork, side: int = 42) -> None:
    obs = random_obs(side, batch=3)
    params = jax.jit(net.init)(jax.random.PRNGKey(0), jnp.asarray(obs))
    q = jax.jit(net.apply)(params, jnp.asarray(obs))
    np.testing.assert_allclose(np.asarray(q), np_impala_q(params, obs), rtol=1e-4, atol=1e-5)


def torso_with(net: QNetwork, x, *, skip: bool = True, pool_first: bool = True, final_relu: bool = True):
    """networks.QNetwork._impala_torso written again with one of its parts switchable, for the planted versions."""
    for s, features in enumerate(IMPALA_STACKS):
        x = net._conv(features, 3, 1, "SAME", f"stack_{s}")(x)
        x = max_pool_3x3_stride_2(x) if pool_first else x
        for b in range(IMPALA_BLOCKS):
            inner = net._conv(features, 3, 1, "SAME", f"stack_{s}_block_{b}_0")(nn.relu(x))
            out = net._conv(features, 3, 1, "SAME", f"stack_{s}_block_{b}_1")(nn.relu(inner))
            x = x + out if skip else out
        x = x if pool_first else max_pool_3x3_stride_2(x)
    return nn.relu(x) if final_relu else x


class NoSkip(QNetwork):
    """Wrong: residual blocks without their skip connection (a plain 15-conv stack)."""

    def _impala_torso(self, x):
        return torso_with(self, x, skip=False)


class PoolAfterBlocks(QNetwork):
    """Wrong: the pool after a stack's residual blocks, not between its first conv and them."""

    def _impala_torso(self, x):
        return torso_with(self, x, pool_first=False)


class NoFinalRelu(QNetwork):
    """Wrong: the torso's last ReLU left out (the residual sum reaches the dense layer signed)."""

    def _impala_torso(self, x):
        return torso_with(self, x, final_relu=False)


@pytest.mark.parametrize("conv_impl", ["im2col", "xla"])
def test_forward_matches_numpy(conv_impl):
    """Also caught (planted in a scratch copy of networks.py): the pool of stride 1; the blocks' ReLUs after their
    convs instead of before."""
    assert_matches_numpy(make_network("impala", N_ACTIONS, conv_impl))


def test_planted_torso_is_the_real_one_with_every_part_on():
    class AllOn(QNetwork):
        def _impala_torso(self, x):
            return torso_with(self, x)

    assert_matches_numpy(AllOn(n_actions=N_ACTIONS, architecture="impala"))


@pytest.mark.parametrize("planted", [NoSkip, PoolAfterBlocks, NoFinalRelu], ids=lambda cls: cls.__name__)
def test_the_numpy_check_fails_on_each_planted_torso(planted):
    with pytest.raises(AssertionError):
        assert_matches_numpy(planted(n_actions=N_ACTIONS, architecture="impala"))


@pytest.mark.parametrize("side", [42, 11, 8])
def test_pool_matches_numpy_and_flax_on_odd_and_even_maps(side):
    """Catches: zero padding instead of -inf (a map of negatives pools to 0 at its edge); VALID windows; the odd
    padding pixel before the map instead of after."""
    x = np.random.default_rng(side).normal(-1.0, 1.0, (2, side, side, 3)).astype(np.float32)
    pooled = np.asarray(max_pool_3x3_stride_2(jnp.asarray(x)))
    np.testing.assert_array_equal(pooled, np_max_pool(x))
    np.testing.assert_array_equal(pooled, np.asarray(nn.max_pool(jnp.asarray(x), (3, 3), (2, 2), "SAME")))


def test_map_sizes_and_params_at_42_and_84():
    """At 42x42 the head sees 6x6x32 (42 -> 21 -> 11 -> 6), at 84x84 11x11x32; the params are the torso's 15
    convs and the dense layers, IMPALA_HIDDEN wide."""
    for side, cells in ((42, 6), (84, 11)):
        obs = jnp.asarray(random_obs(side, batch=1))
        params = jax.jit(make_network("impala", N_ACTIONS).init)(jax.random.PRNGKey(0), obs)["params"]
        assert params["hidden"]["kernel"].shape == (cells * cells * IMPALA_STACKS[-1], IMPALA_HIDDEN)
        convs = [name for name in params if name.startswith("stack_")]
        assert len(convs) == len(IMPALA_STACKS) * (1 + 2 * IMPALA_BLOCKS)
        assert params["q"]["kernel"].shape == (IMPALA_HIDDEN, N_ACTIONS)


def test_layer_norm_with_impala_is_refused_early():
    with pytest.raises(ConfigError, match="layer_norm.*impala"):
        validate(preset("fast", architecture="impala", layer_norm=True))
