"""Periodic resets with shrink-and-perturb (jax_ddqn/resets.py) against numpy, and their wiring in the learner."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jax_ddqn import make_learner, preset, replay, resets
from jax_ddqn.learner import make_optimizer
from jax_ddqn.networks import make_network
from tests.test_extensions import batch_with_discounts

N_ACTIONS = 6
SHRINK = 0.8  # not 0.5, so shrink and perturb swapped is caught


def leaves_by_path(tree) -> dict[str, np.ndarray]:
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


@pytest.mark.parametrize(
    "architecture,switches",
    [("tiny", {}), ("a3c42", {"layer_norm": True}), ("nature", {"dueling": True}), ("tiny", {"noisy": True})],
)
def test_encoder_mask_keeps_the_convs_and_resets_every_dense_layer(architecture, switches):
    network = make_network(architecture, N_ACTIONS, **switches)
    params = network.init(jax.random.PRNGKey(0), jnp.zeros((1, 4, 84, 84), jnp.uint8))
    mask = leaves_by_path(resets.encoder_mask(params))
    assert mask.keys() == leaves_by_path(params).keys()
    for path, kept in mask.items():
        assert bool(kept) == path.startswith("['params']['conv_"), path
    assert any(mask.values()) and not all(mask.values())


@settings(max_examples=25, deadline=None)
@given(shrink=st.floats(0.0, 1.0), seed=st.integers(0, 2**16))
def test_shrink_and_perturb_matches_numpy(shrink, seed):
    network = make_network("tiny", N_ACTIONS, layer_norm=True)
    init = lambda k: network.init(jax.random.PRNGKey(k), jnp.zeros((1, 4, 84, 84), jnp.uint8))  # noqa: E731
    old, fresh = init(seed), init(seed + 1)
    keep = resets.encoder_mask(old)
    out = leaves_by_path(resets.shrink_and_perturb(old, fresh, keep, shrink))
    old_leaves, fresh_leaves, kept = leaves_by_path(old), leaves_by_path(fresh), leaves_by_path(keep)
    for path, leaf in out.items():
        want = shrink * old_leaves[path] + (1.0 - shrink) * fresh_leaves[path] if kept[path] else fresh_leaves[path]
        np.testing.assert_allclose(leaf, want, rtol=1e-6, atol=1e-7, err_msg=path)


def test_learner_resets_on_the_due_update_as_computed_by_hand():
    """Catches: the reset on the wrong update; the dense layers kept, or the encoder not shrunk; shrink and perturb
    swapped; the target net left alone, or reset with the online net's draw; the optimizer's dense moments or
    counts kept; the encoder's moments dropped."""
    c = preset("tiny", reset_every_updates=2, reset_shrink=SHRINK, target_update_every_updates=1000)
    with_resets, without = make_learner(c, N_ACTIONS), make_learner(preset("tiny"), N_ACTIONS)
    state = with_resets.init(jax.random.PRNGKey(0))
    b = batch_with_discounts(c)
    first, plain_first = with_resets.update(state, b)[0], without.update(state, b)[0]
    for got, want in zip(jax.tree.leaves(first), jax.tree.leaves(plain_first)):
        np.testing.assert_array_equal(got, want)  # update 1 of 2: no reset yet
    second, plain = with_resets.update(first, b)[0], without.update(plain_first, b)[0]

    # By hand: the key is the state's folded with the update count, split for the online and the target draw.
    network = make_network(c.architecture, N_ACTIONS, c.conv_impl)
    online_key, target_key = jax.random.split(jax.random.fold_in(first.rng, 2))
    draw = lambda k: leaves_by_path(network.init(k, jnp.zeros((1,) + c.obs_shape, jnp.uint8)))  # noqa: E731
    for got, before, fresh in (
        (second.params, plain.params, draw(online_key)),
        (second.target_params, plain.target_params, draw(target_key)),
    ):
        for path, leaf in leaves_by_path(got).items():
            encoder = path.startswith("['params']['conv_")
            want = SHRINK * leaves_by_path(before)[path] + (1 - SHRINK) * fresh[path] if encoder else fresh[path]
            np.testing.assert_allclose(leaf, want, rtol=1e-5, atol=1e-7, err_msg=path)

    adam, schedule = second.opt_state[1]
    plain_adam = plain.opt_state[1][0]
    assert int(adam.count) == 0 and int(schedule.count) == 0
    for moments, plain_moments in ((adam.mu, plain_adam.mu), (adam.nu, plain_adam.nu)):
        for path, leaf in leaves_by_path(moments).items():
            want = leaves_by_path(plain_moments)[path] if path.startswith("['params']['conv_") else 0.0
            np.testing.assert_array_equal(leaf, np.broadcast_to(want, leaf.shape), err_msg=path)
    assert int(second.update_count) == 2
    third = with_resets.update(second, b)[0]  # learning goes on from the reset state
    assert int(third.opt_state[1][0].count) == 1 and np.isfinite(jax.tree.leaves(third.params)[0]).all()


def test_resets_fire_inside_the_fused_learn():
    """The reset runs under `lax.cond` inside the scan of K updates: after the 8th update of one learn call, the
    dense layers' Adam moments are fresh, and the rng stream the sampling draws from is the one without resets."""
    small = dict(replay_capacity=400, warmup_env_steps=16, batch_size=8, env_steps_per_update=1, updates_per_env_step=2)
    c = preset("tiny", **small)
    with_resets = make_learner(preset("tiny", **small, reset_every_updates=8), N_ACTIONS)
    without = make_learner(c, N_ACTIONS)
    buffer = replay.init(c.replay_capacity, 4, c.obs_shape[1:], 4)
    rng = np.random.default_rng(0)
    for i in range(12):
        row = replay.StepRow(
            jnp.asarray(rng.integers(0, 256, (4,) + c.obs_shape[1:], dtype=np.uint8)),
            jnp.asarray(rng.integers(0, N_ACTIONS, 4), jnp.int32),
            jnp.zeros(4, jnp.float32),
            jnp.zeros(4, bool),
            jnp.ones(4, bool),
            jnp.asarray([i == 0] * 4),
        )
        buffer = replay.add(buffer, row)
    state = with_resets.init(jax.random.PRNGKey(3))
    after, _, _ = jax.jit(with_resets.learn)(state, buffer)
    plain, _, _ = jax.jit(without.learn)(state, buffer)
    assert int(after.update_count) == 8 and int(after.opt_state[1][0].count) == 0
    assert not np.asarray(after.opt_state[1][0].mu["params"]["q"]["kernel"]).any()
    np.testing.assert_array_equal(after.rng, plain.rng)


def test_reset_optimizer_state_is_a_fresh_init_but_the_kept_leaves():
    c = preset("tiny")
    learner, optimizer = make_learner(c, N_ACTIONS), make_optimizer(c)
    state = learner.init(jax.random.PRNGKey(1))
    for seed in range(3):
        state = learner.update(state, batch_with_discounts(c, seed))[0]
    keep = resets.encoder_mask(state.params)
    out = resets.reset_optimizer_state(optimizer, state.opt_state, state.params, keep)
    fresh = optimizer.init(state.params)
    assert jax.tree.structure(out) == jax.tree.structure(fresh)
    for got, old, new in zip(*(leaves_by_path(t).values() for t in (out, state.opt_state, fresh))):
        assert np.array_equal(got, old) or np.array_equal(got, new)
    assert int(out[1][0].count) == 0
    np.testing.assert_array_equal(
        out[1][0].mu["params"]["conv_0"]["kernel"], state.opt_state[1][0].mu["params"]["conv_0"]["kernel"]
    )
    assert not np.asarray(out[1][0].nu["params"]["hidden"]["kernel"]).any()


def test_resets_are_off_by_default():
    assert preset("ddqn").reset_every_updates == 0 and preset("fast").reset_every_updates == 0
