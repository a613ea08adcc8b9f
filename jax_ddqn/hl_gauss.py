"""HL-Gauss, the histogram loss with Gaussian targets (Imani & White 2018; Farebrother et al. 2024, "Stop
Regressing"): a value held as a histogram's logits over fixed bins of [v_min, v_max], learned by cross-entropy
against the scalar target spread as a Gaussian over the same bins; the value is the histogram's mean.

Pure functions over explicit arrays, one shape each. `target_probs` follows the paper's appendix (the Gaussian's
mass in each bin over its mass on the support) and clips the target into the support first, which the appendix
does not: a target far outside it would leave no mass to normalise.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def bin_edges(v_min: float, v_max: float, num_bins: int) -> jax.Array:
    """[K + 1] float32: the edges of K equal bins over [v_min, v_max]."""
    return jnp.linspace(v_min, v_max, num_bins + 1, dtype=jnp.float32)


def bin_centers(edges: jax.Array) -> jax.Array:
    """[K + 1] edges -> [K] centers."""
    return (edges[:-1] + edges[1:]) / 2


def target_probs(target: jax.Array, edges: jax.Array, sigma: float) -> jax.Array:
    """[B] targets y -> [B, K]: p_k = (Phi((e_{k+1} - y) / sigma) - Phi((e_k - y) / sigma)) / Z, the mass of
    N(y, sigma^2) in bin k over its mass on the support, Z = Phi((e_K - y) / sigma) - Phi((e_0 - y) / sigma);
    y clipped into [e_0, e_K] first."""
    chex.assert_rank([target, edges], 1)
    y = jnp.clip(target, edges[0], edges[-1])[:, None]  # [B, 1]
    cdf = jax.scipy.special.erf((edges[None, :] - y) / (jnp.sqrt(2.0) * sigma))  # [B, K + 1]: 2 Phi - 1
    # Far in a tail float32's erf is flat to an ulp, where a bin's difference can come out an ulp below 0.
    mass = jnp.maximum(cdf[:, 1:] - cdf[:, :-1], 0.0)  # [B, K]
    return mass / (cdf[:, -1:] - cdf[:, :1])


def histogram_mean(logits: jax.Array, edges: jax.Array) -> jax.Array:
    """[..., K] logits -> [...]: the mean of softmax(logits) over the bins' centers."""
    return jnp.sum(jax.nn.softmax(logits, axis=-1) * bin_centers(edges), axis=-1)


def cross_entropy(logits: jax.Array, probs: jax.Array) -> jax.Array:
    """[B, K] logits and [B, K] target probabilities -> [B]: -sum_k p_k log softmax(logits)_k."""
    chex.assert_equal_shape([logits, probs])
    return -jnp.sum(probs * jax.nn.log_softmax(logits, axis=-1), axis=-1)
