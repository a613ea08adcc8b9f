"""The Q-network: shapes at both input sizes, and im2col convs equal XLA's convs for the same weights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_ddqn.config import ARCHITECTURES
from jax_ddqn.networks import ARCHITECTURE_LAYERS, make_network


# One case per padding and stride pattern: a3c42 (SAME, 3x3/2: a3c42-slim is the same at 16 channels) at the
# default 42x42, and the Nature stack (VALID, 8x8/4, 4x4/2, 3x3/1: seed-text is the same, wider) at 84x84. The other
# architecture x size pairs ran the same im2col code for 10 minutes of the 2-core suite and were dropped.
@pytest.mark.parametrize("architecture,side", [("a3c42", 42), ("nature", 84)])
def test_im2col_matches_xla_conv_and_output_shape(architecture, side):
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 4, side, side), dtype=np.uint8))
    fast, plain = make_network(architecture, 6, "im2col"), make_network(architecture, 6, "xla")
    params = plain.init(jax.random.PRNGKey(0), obs)
    # Jitted: run eagerly, each of the many primitives of the convolutions and their gradients compiled on its own.
    q_plain = jax.jit(plain.apply)(params, obs)
    q_fast = jax.jit(fast.apply)(params, obs)  # same parameter tree: weights are interchangeable
    assert q_fast.shape == (3, 6) and q_fast.dtype == jnp.float32
    np.testing.assert_allclose(q_fast, q_plain, rtol=2e-4, atol=2e-5)
    g_plain = jax.jit(jax.grad(lambda p: plain.apply(p, obs).sum()))(params)
    g_fast = jax.jit(jax.grad(lambda p: fast.apply(p, obs).sum()))(params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4), g_fast, g_plain)


def test_rejects_float_input_and_unknown_architecture():
    net = make_network("tiny", 4)
    with pytest.raises(AssertionError):
        net.init(jax.random.PRNGKey(0), jnp.zeros((1, 4, 42, 42), jnp.float32))
    with pytest.raises(ValueError, match="unknown architecture"):
        make_network("resnet", 4)


def test_layer_table_has_exactly_the_configurable_architectures():
    # config.Architecture is what the CLI offers; a name missing from the table would fail only at network build.
    # impala is the one built apart, by its own torso (tests/test_impala.py).
    assert tuple(ARCHITECTURE_LAYERS) == tuple(a for a in ARCHITECTURES if a != "impala")
