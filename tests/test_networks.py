"""The Q-network: shapes at both input sizes, and im2col convs equal XLA's convs for the same weights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_ddqn.config import ARCHITECTURES
from jax_ddqn.networks import ARCHITECTURE_LAYERS, make_network


@pytest.mark.parametrize("architecture", [a for a in ARCHITECTURES if a != "tiny"])
@pytest.mark.parametrize("side", [42, 84])
def test_im2col_matches_xla_conv_and_output_shape(architecture, side):
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 4, side, side), dtype=np.uint8))
    fast, plain = make_network(architecture, 6, "im2col"), make_network(architecture, 6, "xla")
    params = plain.init(jax.random.PRNGKey(0), obs)
    q_plain = plain.apply(params, obs)
    q_fast = fast.apply(params, obs)  # same parameter tree: weights are interchangeable
    assert q_fast.shape == (3, 6) and q_fast.dtype == jnp.float32
    np.testing.assert_allclose(q_fast, q_plain, rtol=2e-4, atol=2e-5)
    g_plain = jax.grad(lambda p: plain.apply(p, obs).sum())(params)
    g_fast = jax.grad(lambda p: fast.apply(p, obs).sum())(params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4), g_fast, g_plain)


def test_rejects_float_input_and_unknown_architecture():
    net = make_network("tiny", 4)
    with pytest.raises(AssertionError):
        net.init(jax.random.PRNGKey(0), jnp.zeros((1, 4, 42, 42), jnp.float32))
    with pytest.raises(ValueError, match="unknown architecture"):
        make_network("resnet", 4)


def test_layer_table_has_exactly_the_configurable_architectures():
    # config.Architecture is what the CLI offers; a name missing from the table would fail only at network build.
    assert tuple(ARCHITECTURE_LAYERS) == ARCHITECTURES
