"""Sum tree: draws follow priorities, zero leaves are never drawn, sums stay exact, IS weights, strata."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from jax_ddqn import prioritized as pr

UPDATE_BATCH = 8  # every test update call has this many leaves, so the jitted update compiles once per tree size

_update = jax.jit(pr.update)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _draw(tree: pr.SumTree, key: jax.Array, batch_size: int, calls: int) -> jax.Array:
    """[calls, batch_size] leaf indices from `calls` independent stratified batches."""
    keys = jax.random.split(key, calls)
    return jax.vmap(pr.sample, in_axes=(None, 0, None))(tree, keys, batch_size)


def _build(priorities: np.ndarray, seed: int = 0) -> pr.SumTree:
    """A tree holding `priorities`, reached the way a buffer reaches it: junk first, then overwritten in shuffled
    batches, so a tree that keeps stale ancestors or mixes old values into new sums is caught."""
    rng = np.random.default_rng(seed)
    capacity = len(priorities)
    tree = pr.init(capacity)
    for values in (rng.uniform(0.0, 5.0, capacity).astype(np.float32), np.asarray(priorities, np.float32)):
        order = rng.permutation(capacity)
        order = np.resize(order, -(-capacity // UPDATE_BATCH) * UPDATE_BATCH)  # pad with repeats, same priority
        for batch in order.reshape(-1, UPDATE_BATCH):
            tree = _update(tree, jnp.asarray(batch, jnp.int32), jnp.asarray(values[batch]))
    return tree


def _leaves(tree: pr.SumTree, capacity: int) -> np.ndarray:
    """Leaves read on the host: `pr.get` in eager mode would compile its ops afresh for every tree size."""
    return np.asarray(tree.nodes)[pr.num_leaves(tree) - 1 :][:capacity]


def _assert_sums_exact(tree: pr.SumTree, leaves: np.ndarray) -> None:
    nodes = np.asarray(tree.nodes)
    internal = np.arange(pr.num_leaves(tree) - 1)
    np.testing.assert_array_equal(nodes[internal], nodes[2 * internal + 1] + nodes[2 * internal + 2])
    np.testing.assert_allclose(nodes[0], np.sum(leaves, dtype=np.float64), rtol=1e-5)


def test_layout_is_flat_levels_with_padding():
    """Pins the documented layout (leaf i is node L-1+i, parent (p-1)//2): kills a tree sized by capacity rather
    than the next power of two, or one whose leaf offset is wrong, which integration code indexing `nodes` relies on."""
    tree = pr.init(5)  # L = 8 leaves: 3 of them padding
    assert tree.nodes.shape == (15,) and tree.nodes.dtype == jnp.float32
    tree = _update(tree, jnp.full(UPDATE_BATCH, 4, jnp.int32), jnp.full(UPDATE_BATCH, 3.0, jnp.float32))
    expected = np.zeros(15, np.float32)
    expected[[11, 5, 2, 0]] = 3.0  # leaf 4 = node 7 + 4, then its ancestors 5, 2, 0
    np.testing.assert_array_equal(tree.nodes, expected)
    assert pr.total(tree) == 3.0
    np.testing.assert_array_equal(pr.get(tree, jnp.array([4, 0], jnp.int32)), [3.0, 0.0])
    with pytest.raises(ValueError, match="capacity"):
        pr.init(0)


def test_sampling_frequencies_match_priorities():
    """Chi-square of 204,800 draws against p_i / sum p. Kills: ancestors never refreshed after leaves change, a
    descent that keeps u when it goes right (forgets u -= left), leaves that store a transform of the priority
    (sampling in proportion to sqrt(p)). Stratified draws vary less than multinomial ones, so the test is
    conservative: a correct tree passes with room to spare."""
    rng = np.random.default_rng(1)
    capacity = 60  # 4 padding leaves
    priorities = np.exp(rng.uniform(np.log(1e-2), np.log(10.0), capacity)).astype(np.float32)  # three decades
    priorities[rng.choice(capacity, 10, replace=False)] = 0.0
    tree = _build(priorities)
    draws = np.asarray(_draw(tree, jax.random.key(2), 4096, 50)).ravel()
    counts = np.bincount(draws, minlength=pr.num_leaves(tree))
    positive = priorities > 0
    assert counts[capacity:].sum() == 0, "padding leaf drawn"
    assert counts[:capacity][~positive].sum() == 0, "zero-priority leaf drawn"
    expected = len(draws) * priorities[positive].astype(np.float64) / priorities.sum(dtype=np.float64)
    result = scipy.stats.chisquare(counts[:capacity][positive], expected)
    assert result.pvalue > 1e-3, result


ZERO_CASES = {
    # name: (capacity, {leaf: priority}); every other leaf is 0
    "single leaf first": (37, {0: 1.0}),
    "single leaf middle": (37, {18: 0.5}),
    "single leaf last, padding after it": (37, {36: 2.0}),
    "last leaf of a power of two": (64, {63: 1.0}),
    "capacity one": (1, {0: 4.0}),
    "tiny beside huge": (50, {i: (1e-30 if i % 2 else 1e30) for i in range(0, 50, 3)}),
    "huge then tiny at the right edge": (50, {0: 1e30, 48: 1e-30, 49: 1e-30}),
}


@pytest.mark.parametrize("case", ZERO_CASES, ids=list(ZERO_CASES))
def test_never_draws_a_zero_priority_leaf(case):
    """Draws on sparse and extreme trees (padding beyond a non-power-of-two capacity, one live leaf, 1e-30 beside
    1e30) land only on positive leaves. Kills stale ancestors and delta-updated ones (ancestor sums that no longer
    match the leaves send the descent into zero leaves). The round-off at segment ends that needs the zero-sum
    guard is too rare to hit by chance; the next test places u there on purpose."""
    capacity, nonzero = ZERO_CASES[case]
    priorities = np.zeros(capacity, np.float32)
    priorities[list(nonzero)] = list(nonzero.values())
    tree = _build(priorities)
    draws = np.asarray(_draw(tree, jax.random.key(3), 4096, 50)).ravel()  # the chi-square test's compile
    assert draws.min() >= 0 and draws.max() < capacity
    assert np.all(priorities[draws] > 0), sorted(set(draws[priorities[draws] == 0].tolist()))


def test_descent_lands_in_its_interval_and_survives_segment_ends():
    """Integer priorities make every sum exact, so u = prefix_i + 0.5 must land on leaf i; u at each prefix sum,
    a float step either side of it, at the total and beyond must still land on a positive leaf. Kills a descent
    that forgets u -= left, compares against the wrong child, or lacks the zero-sum guard."""
    priorities = np.array([0, 3, 0, 0, 1, 2, 0, 5, 1, 0, 0, 4, 0], np.float32)  # 13 leaves: 3 padding
    tree = _build(priorities)
    starts = np.concatenate([[0.0], np.cumsum(priorities)[:-1]]).astype(np.float32)
    positive = np.flatnonzero(priorities)
    inside = starts[positive] + 0.5
    edges = np.concatenate(
        [
            starts,
            np.nextafter(starts, np.float32(-1)),
            np.nextafter(starts, np.float32(np.inf)),
            [priorities.sum(), np.nextafter(priorities.sum(), np.float32(np.inf)), 1e9],
        ]
    )
    u = np.concatenate([inside, np.maximum(edges, 0.0)]).astype(np.float32)
    leaves = np.asarray(jax.jit(pr._descend)(tree, jnp.asarray(u)))
    np.testing.assert_array_equal(leaves[: len(inside)], positive)
    assert np.all(leaves < len(priorities)) and np.all(priorities[leaves] > 0)


def _f32(x: float) -> float:
    return float(np.float32(x))


# No subnormal priorities: XLA on CPU flushes subnormal sums to 0 (update's docstring), so a tree of them is not the
# numpy sum of its children; PER's priorities are at least per_eps ** per_alpha, far above float32's smallest normal.
priority = st.one_of(
    st.just(0.0), st.floats(_f32(1e-30), _f32(1e30), width=32), st.floats(0.0, 10.0, width=32, allow_subnormal=False)
)


@st.composite
def update_sequences(draw):
    capacity = draw(st.sampled_from([1, 3, 7, 8, 13, 33]))  # 5 tree sizes: 5 compiles
    batches = draw(
        st.lists(
            st.tuples(
                st.lists(st.integers(0, capacity - 1), min_size=UPDATE_BATCH, max_size=UPDATE_BATCH),
                st.lists(priority, min_size=UPDATE_BATCH, max_size=UPDATE_BATCH),
            ),
            min_size=1,
            max_size=12,
        )
    )
    return capacity, batches


@settings(max_examples=60, deadline=None)
@given(update_sequences())
def test_every_internal_node_is_the_exact_sum_of_its_children(sequence):
    """After random batched updates (repeated indices carrying one priority each), every internal node equals the
    float32 sum of its children bit for bit and the root is within 1e-5 of the float64 leaf sum. Kills
    delta-updated ancestors (they drift off the children's sum, and add a repeated index's delta twice), a loop
    that stops a level short of the root, and updates that leak into padding leaves."""
    capacity, batches = sequence
    tree = pr.init(capacity)
    leaves = np.zeros(capacity, np.float32)
    for indices, values in batches:
        first = {i: np.float32(v) for i, v in reversed(list(zip(indices, values)))}  # first occurrence wins
        values = np.array([first[i] for i in indices], np.float32)
        leaves[indices] = values
        tree = _update(tree, jnp.asarray(indices, jnp.int32), jnp.asarray(values))
    np.testing.assert_array_equal(_leaves(tree, capacity), leaves)
    assert np.all(np.asarray(tree.nodes)[pr.num_leaves(tree) - 1 + capacity :] == 0), "padding leaf written"
    _assert_sums_exact(tree, leaves)


def test_many_updates_do_not_drift():
    """64,000 random updates in batches of 32 on a 1000-leaf tree inside one jitted scan: the sums stay exact.
    Kills delta updates, whose float32 root wanders from the leaves' sum as updates pile up (flashbax issue 52)."""
    capacity, batch, steps = 1000, 32, 2000
    rng = np.random.default_rng(4)
    indices = np.stack([rng.choice(capacity, batch, replace=False) for _ in range(steps)]).astype(np.int32)
    priorities = rng.uniform(0.0, 100.0, (steps, batch)).astype(np.float32)

    @jax.jit
    def run(indices, priorities):
        def step(tree, update):
            return pr.update(tree, *update), None

        return jax.lax.scan(step, pr.init(capacity), (indices, priorities))[0]

    tree = run(indices, priorities)
    leaves = np.zeros(capacity, np.float32)
    for i, p in zip(indices, priorities):
        leaves[i] = p
    np.testing.assert_array_equal(_leaves(tree, capacity), leaves)
    _assert_sums_exact(tree, leaves)


def _weights_reference(p, total, n, beta):
    w = (n * p.astype(np.float64) / total) ** -beta
    return w / w.max()


_importance_weights = jax.jit(pr.importance_weights)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(_f32(1e-6), 1e3, width=32), min_size=8, max_size=8),
    st.floats(1.0, 1e3),
    st.integers(1, 1_000_000),
    st.floats(0.0, 1.0),
)
def test_importance_weights_match_numpy(p, slack, num_items, beta):
    """The literal DQN Zoo weights (N p / total)^-beta over their batch max, in float64 numpy, for any N and total.
    Kills a missing or wrong normalisation (by the min weight, by the sum), the exponent's sign flipped, and a
    largest weight that is only nearly 1."""
    p = np.array(p, np.float32)
    total = float(p.sum(dtype=np.float64) * slack)
    w = np.asarray(_importance_weights(jnp.asarray(p), jnp.float32(beta)))
    assert w.dtype == np.float32 and w.shape == p.shape
    np.testing.assert_allclose(w, _weights_reference(p, total, num_items, beta), rtol=2e-5)
    assert w.max() == 1.0
    assert w[np.argmin(p)] == 1.0


def test_importance_weights_do_not_overflow_for_tiny_probabilities():
    """With 10 items and a total of 1e10, p = 1e-30 has N P = 1e-39 and, at beta = 1, (N P)^-beta = 1e39, past
    float32's max: kills the literal power, which overflows to inf (and inf / inf = nan) before normalising."""
    p = jnp.array([1e-30, 1e-30, 1.0, 1e3], jnp.float32)
    w = np.asarray(_importance_weights(p, jnp.float32(1.0)))
    np.testing.assert_allclose(w, [1.0, 1.0, 1e-30, 1e-33], rtol=1e-4)


def test_each_stratum_draws_from_its_own_segment():
    """Equal priorities 0.25 over 64 leaves and B = 8: draw i always comes from leaves 8i..8i+7 and, over many keys,
    from all eight of them. Kills unstratified sampling (u = U * total), strata scaled by the leaf count instead
    of the total, and a draw pinned to its segment's start (the uniform offset forgotten)."""
    capacity, batch = 64, 8
    tree = _build(np.full(capacity, 0.25, np.float32))  # total 16, not the leaf count
    draws = _draw(tree, jax.random.key(5), batch, 64)  # [keys, B]
    assert draws.dtype == jnp.int32 and draws.shape == (64, batch)
    draws = np.asarray(draws)
    np.testing.assert_array_equal(draws // (capacity // batch), np.broadcast_to(np.arange(batch), draws.shape))
    for i in range(batch):
        assert set(draws[:, i].tolist()) == set(range(8 * i, 8 * i + 8))
