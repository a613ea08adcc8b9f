"""Sum tree for proportional prioritized replay: batched O(K log N) updates, stratified O(B log N) sampling."""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp


class SumTree(NamedTuple):
    """A complete binary tree of priority sums in one flat array.

    L leaves, L = capacity rounded up to a power of two; 2L - 1 nodes; level d starts at node
    2^d - 1, so node p has children 2p + 1 and 2p + 2 and leaf i is node L - 1 + i. Leaves at
    or beyond the capacity (padding) hold 0 forever, so they are never sampled.
    """

    nodes: jax.Array  # [2L - 1] float32


def num_leaves(tree: SumTree) -> int:
    """L, static: the leaf count including padding."""
    return (tree.nodes.shape[0] + 1) // 2


def _depth(tree: SumTree) -> int:
    return num_leaves(tree).bit_length() - 1


def init(capacity: int) -> SumTree:
    """A tree of `capacity` sampleable leaves, every priority 0."""
    if capacity < 1:
        raise ValueError(f"capacity={capacity} must be at least 1")
    leaves = 1 << (capacity - 1).bit_length()
    return SumTree(nodes=jnp.zeros(2 * leaves - 1, jnp.float32))


def update(tree: SumTree, indices: jax.Array, priorities: jax.Array) -> SumTree:
    """Set leaves `indices` [K] int32 to `priorities` [K] float32 and refresh their ancestors.

    Every ancestor is recomputed from its two children, never adjusted by a delta: a float32
    tree kept by adding deltas drifts away from the sum of its leaves until sampling breaks
    (flashbax issue 52 drew all-zero batches), while one rebuilt from children is always the
    exact float32 sum below it. Ancestors shared by several indices get the same value from
    every writer, so the order XLA applies the scatter in does not matter.

    Caller's contract (not checkable under jit): indices lie in [0, capacity), never in the
    padding; priorities are finite and >= 0; an index repeated within one call carries the
    same priority each time (as in PER, where a transition drawn twice in a batch has one
    |TD| error) -- otherwise which of its priorities lands is unspecified. A priority below
    float32's smallest normal (~1.2e-38) counts as 0: XLA on CPU flushes subnormal sums.
    """
    chex.assert_rank([indices, priorities], 1)
    chex.assert_equal_shape([indices, priorities])
    chex.assert_type(indices, jnp.int32)
    chex.assert_type(priorities, jnp.float32)

    def refresh_parents(_, carry):
        nodes, node = carry
        node = (node - 1) // 2
        return nodes.at[node].set(nodes[2 * node + 1] + nodes[2 * node + 2]), node

    node = indices + (num_leaves(tree) - 1)
    nodes = tree.nodes.at[node].set(priorities)
    # A loop, not unrolled levels: XLA on CPU took 10-12 s (2 busy cores) to compile 17-20 unrolled scatter levels.
    nodes, _ = jax.lax.fori_loop(0, _depth(tree), refresh_parents, (nodes, node))
    return SumTree(nodes=nodes)


def total(tree: SumTree) -> jax.Array:
    """[] float32: the sum of all priorities (the root)."""
    return tree.nodes[0]


def get(tree: SumTree, indices: jax.Array) -> jax.Array:
    """[K] float32: the priorities of leaves `indices` [K]."""
    chex.assert_rank(indices, 1)
    chex.assert_type(indices, jnp.int32)
    return tree.nodes[indices + (num_leaves(tree) - 1)]


def _descend(tree: SumTree, u: jax.Array) -> jax.Array:
    """[B] leaf indices whose prefix-sum interval holds `u` [B], never a leaf of priority 0.

    Going right subtracts the left sum, so u is always an offset into the current subtree. At
    a segment end u can round to the subtree's sum or past it; a plain `u < left` test then
    walks into a zero right sibling (or zero padding). Taking the other child whenever the
    chosen one sums to 0 keeps the walk inside nonzero mass: a node of positive sum always
    has a child of positive sum, so the leaf reached is positive whenever the root is.
    """

    def step_down(_, carry):
        node, u = carry
        left = 2 * node + 1
        left_sum, right_sum = tree.nodes[left], tree.nodes[left + 1]
        go_right = ((u >= left_sum) & (right_sum > 0)) | (left_sum == 0)
        return jnp.where(go_right, left + 1, left), jnp.where(go_right, u - left_sum, u)

    node, _ = jax.lax.fori_loop(0, _depth(tree), step_down, (jnp.zeros(u.shape, jnp.int32), u))
    return node - (num_leaves(tree) - 1)


def sample(tree: SumTree, key: chex.PRNGKey, batch_size: int) -> jax.Array:
    """[B] int32 leaf indices drawn in proportion to priority, one per stratum.

    Stratified as in Schaul et al.: [0, total) is cut into B equal segments and draw i is
    uniform in segment i, so a batch spreads over the priority mass rather than clumping.
    Each draw is still marginally proportional to priority within its segment.

    If the total is 0 there is nothing to sample: every draw comes back as the last leaf
    (L - 1, which may be padding). Checking `total(tree) > 0` first is the caller's job.
    """
    strata = jnp.arange(batch_size, dtype=jnp.float32)
    u = (strata + jax.random.uniform(key, (batch_size,))) / batch_size * total(tree)  # [B]
    return _descend(tree, u)


def importance_weights(sampled_priorities: jax.Array, beta: jax.Array, smallest: jax.Array | None = None) -> jax.Array:
    """[B] float32 weights w_i = (N P(i))^-beta / max_j w_j, P(i) = p_i / total (Schaul et al., DQN Zoo).

    After dividing by the batch max, N and the total cancel: w_i = (min_j p_j / p_i)^beta. That form
    is what is computed, because it is exact where it matters and cannot overflow: the literal
    (N P)^-beta overflows float32 for N P below ~1e-38 with beta = 1, and under jit XLA evaluates
    it separately inside the max reduction and the division, rounds the two differently, and the
    largest weight came out 0.99999994. Here the smallest priority gives (p / p)^beta = 1 exactly.
    Sampled priorities must be > 0, which `sample` guarantees.

    `smallest` (default: the batch's own minimum) is the priority the weights are normalised by: a data-parallel
    learner passes the smallest over every device's batch, so the weights are those of the global batch.
    """
    chex.assert_rank(sampled_priorities, 1)
    chex.assert_type(sampled_priorities, jnp.float32)
    chex.assert_rank(beta, 0)
    smallest = jnp.min(sampled_priorities) if smallest is None else smallest
    ratio = smallest / sampled_priorities  # [B], in (0, 1]
    return ratio ** jnp.asarray(beta, jnp.float32)
