"""The data-parallel learner (jax_ddqn/parallel.py) on two simulated CPU devices.

JAX fixes its device count when its backend starts, and the rest of the suite runs in this process on one
device, so the two-device program runs once in a subprocess (`python -m tests.test_parallel OUT`, XLA asked
for two host devices) and saves what it computed, each device's copy of every array apart; the tests below
compare those in numpy. Mutations each test was run against and caught are named in its docstring.
"""

from __future__ import annotations

import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_ddqn import make_learner, parallel, prioritized, replay
from tests.simulated_devices import run_on_simulated_devices
from tests.test_update_reference import config as reference_config
from tests.test_update_reference import hand_batch

N_ACTIONS = 4
DEVICES = 2
LEARN_CALLS = 3
# The reference sums the global batch in one pass, the devices in two halves and then across: float32 round-off
# of a few ulps in the loss and gradient. Adam's step lr * m / (sqrt(v) + eps) carries a gradient's relative
# error into the parameters, scaled by lr = 1e-2 at most, so parameters agree to about 1e-7 absolute.
RTOL, ATOL = 1e-5, 1e-6


def config():
    # As tests/test_update_reference.py's, except that the clip never binds (max_grad_norm 10), so a gradient
    # summed the wrong number of times also shows in the step and not only in grad_norm: Adam's eps is the size
    # of the smaller gradients. PER is on for `learn`; `update` is unweighted either way. One update per `learn`
    # call (env_steps_per_update = num_envs), so a call is one `sample_and_update` and its reference is one
    # update: K > 1 is the same scan as on one device (tests/test_update_reference.py checks it there).
    return reference_config(max_grad_norm=10.0, env_steps_per_update=4, per_alpha=0.6, per_beta_start=0.4)


# --- the two-device program (runs in the subprocess) ---------------------------------------------------------


def random_rows(c, seed, count=20) -> list[replay.StepRow]:
    rng = np.random.default_rng(seed)
    lanes = c.num_envs
    return [
        replay.StepRow(
            frame=rng.integers(0, 256, (lanes, c.screen_size, c.screen_size), dtype=np.uint8),
            action=rng.integers(0, N_ACTIONS, lanes).astype(np.int32),
            reward=rng.choice([-1.0, 0.0, 1.0], lanes).astype(np.float32),
            done=rng.random(lanes) < 0.1,
            valid=rng.random(lanes) < 0.95,
            first=(rng.random(lanes) < 0.1) | (i == 0),
        )
        for i in range(count)
    ]


def reprioritised(buffer: replay.ReplayState, seed: int, low: float, high: float) -> replay.ReplayState:
    """`buffer` with its sampleable leaves' priorities drawn from [low, high) (the zeros kept)."""
    capacity = buffer.action.size
    leaves = jnp.arange(capacity, dtype=jnp.int32)
    old = np.asarray(prioritized.get(buffer.priority, leaves))
    new = np.where(old > 0, np.random.default_rng(seed).uniform(low, high, capacity), 0.0).astype(np.float32)
    return buffer._replace(
        priority=prioritized.update(buffer.priority, leaves, jnp.asarray(new)), max_priority=jnp.float32(new.max())
    )


def per_device(prefix: str, tree) -> dict[str, np.ndarray]:
    """Each device's copy of every leaf of a (replicated or sharded) output, as {prefix/device<d>/path: array}."""
    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        for shard in sorted(x.addressable_shards, key=lambda s: s.device.id):
            out[f"{prefix}/device{shard.device.id}/{jax.tree_util.keystr(path)}"] = np.array(shard.data)
    return out


def flat(prefix: str, tree) -> dict[str, np.ndarray]:
    return {
        f"{prefix}/{jax.tree_util.keystr(path)}": np.array(x)
        for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]
    }


def concatenated(trees):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def two_device_results() -> dict[str, np.ndarray]:
    assert jax.device_count() == DEVICES, jax.devices()
    c = config()
    mesh = parallel.data_mesh()
    learner, sharded_learner = make_learner(c, N_ACTIONS), make_learner(c, N_ACTIONS, data_axis=parallel.DATA_AXIS)
    init = jax.jit(learner.init)
    # The target net from another init, so the online and target argmaxes disagree (as test_update_reference's).
    state = init(jax.random.PRNGKey(0))._replace(target_params=init(jax.random.PRNGKey(100)).params)
    on_devices = partial(parallel.on_devices, mesh=mesh)
    REP, SHARDED = parallel.REPLICATED, parallel.SHARDED
    results = {}

    # (a) `update`: device 0's batch has 3 of its 8 items masked, device 1's none, so a per-device mean is wrong.
    # The expected update is weighted by ones, which is the unweighted update and the same program as PER's below
    # (one compile fewer on a loaded 2-core CPU).
    update = jax.jit(learner.update)
    sharded_update = jax.jit(on_devices(sharded_learner.update, in_specs=(REP, SHARDED), out_specs=(REP, REP)))
    expected, got = state, parallel.replicate(state, mesh)
    for k in range(2):  # the second update takes the hard target copy
        halves = [
            hand_batch(c, seed=2 * k, batch=c.batch_size, masked=(1, 4, 6)),
            hand_batch(c, seed=2 * k + 1, batch=c.batch_size, masked=()),
        ]
        expected, expected_metrics = update(expected, concatenated(halves), jnp.ones(2 * c.batch_size))
        got, metrics = sharded_update(got, parallel.shard(halves, mesh))
    results |= flat("update/expected", (expected, expected_metrics)) | per_device("update/got", (got, metrics))
    results["update/mask_totals"] = np.array([h.mask.sum() for h in halves])

    # `replay.add` into each device's shard, against the same rows added on one device.
    add = jax.jit(partial(replay.add, frame_stack=c.frame_stack))
    rows = [random_rows(c, seed=d) for d in range(DEVICES)]
    shards = parallel.init_replay(c, mesh)
    sharded_add = jax.jit(on_devices(add, in_specs=(SHARDED, SHARDED), out_specs=SHARDED), donate_argnums=0)
    for step_rows in zip(*rows):
        shards = sharded_add(shards, parallel.shard(step_rows, mesh))
    buffers = []
    for device_rows in rows:
        buffer = replay.for_config(c)
        for row in device_rows:
            buffer = add(buffer, row)
        buffers.append(buffer)
    results |= flat("add/expected", jax.tree.map(lambda *xs: jnp.stack(xs), *buffers))
    results |= flat("add/got", shards)

    # (a) PER's one-update `learn`: device 1's priorities all lie above device 0's, so its own smallest is not
    # the global batch's and per-device weight normalisation would be wrong. The expected update draws each
    # device's batch as the learner does (the split key folded with the device index) and weights the
    # concatenation as one batch.
    per_buffers = [
        reprioritised(buffers[0], seed=0, low=0.1, high=1.0),
        reprioritised(buffers[1], seed=1, low=2.0, high=4.0),
    ]
    rng, sample_rng = jax.random.split(state.rng)
    sample = jax.jit(
        partial(
            replay.sample_prioritized,
            batch_size=c.batch_size,
            frame_stack=c.frame_stack,
            n_step=c.n_step,
            gamma=c.gamma,
        )
    )
    draws = [sample(b, jax.random.fold_in(sample_rng, d)) for d, b in enumerate(per_buffers)]
    batch = concatenated([batch for batch, _ in draws])
    drawn = jnp.concatenate([prioritized.get(b.priority, leaves) for b, (_, leaves) in zip(per_buffers, draws)])
    is_weight = prioritized.importance_weights(drawn, jnp.float32(c.per_beta_start))
    expected, expected_metrics = update(state._replace(rng=rng), batch, is_weight)
    expected_metrics |= {"per_beta": jnp.float32(c.per_beta_start), "is_weight_min": jnp.min(is_weight)}
    learn = jax.jit(on_devices(sharded_learner.learn, in_specs=(REP, SHARDED), out_specs=(REP, SHARDED, REP)))
    got, _, metrics = learn(parallel.replicate(state, mesh), parallel.shard(per_buffers, mesh))
    results |= flat("per/expected", (expected, expected_metrics)) | per_device("per/got", (got, metrics))
    results["per/batch_mask"] = np.array(batch.mask)

    # (b) Several `learn` calls, each device sampling its own shard and setting its own priorities.
    got = parallel.replicate(state, mesh)
    for _ in range(LEARN_CALLS):
        got, shards, metrics = learn(got, shards)
    results |= per_device("learn/state", (got, metrics)) | per_device("learn/priority", shards.priority)
    results |= flat("learn/initial", state)
    return results


# --- the tests (this process, numpy only) --------------------------------------------------------------------


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict[str, np.ndarray]:
    out = tmp_path_factory.mktemp("parallel") / "results.npz"
    run_on_simulated_devices("tests.test_parallel", out, DEVICES)
    return dict(np.load(out))


def group(results, prefix: str) -> dict[str, np.ndarray]:
    return {k[len(prefix) + 1 :]: v for k, v in results.items() if k.startswith(prefix + "/")}


def assert_every_device_matches(results, what: str):
    expected = group(results, f"{what}/expected")
    for d in range(DEVICES):
        got = group(results, f"{what}/got/device{d}")
        assert sorted(got) == sorted(expected)
        for name, value in expected.items():
            np.testing.assert_allclose(
                got[name].astype(np.float64),
                value.astype(np.float64),
                rtol=RTOL,
                atol=ATOL,
                err_msg=f"{what}, device {d}: {name}",
            )


def test_update_on_two_devices_is_the_update_on_their_concatenation(results):
    """Two `update`s on per-device batches give, on each device, the one-device update on the concatenated batch:
    params, target params, Adam's state, update count, rng and every metric.

    Caught: the gradient psum dropped; the loss normalised by the device's own mask total (each device's mean,
    summed), or by twice it (the devices' means averaged); the metrics left per-device. The shard_map's
    replication check left on makes every test here error (the learn path no longer traces); `update` alone
    still traces, and then JAX's autodiff sums the gradient itself and the learner's psum doubles grad_norm."""
    totals = results["update/mask_totals"]
    assert totals[0] != totals[1]  # the fixture has the case a per-device mean gets wrong
    assert_every_device_matches(results, "update")


def test_per_update_on_two_devices_weights_the_global_batch(results):
    """Prioritized `learn` (one update) on two shards equals the one-device update on both devices' draws
    concatenated, with the importance weights normalised over the whole batch.

    Caught: the weights normalised by each device's own smallest priority (the pmin dropped); the sampling
    key not folded with the device index (both devices draw the same leaves); is_weight_min left per-device."""
    assert results["per/batch_mask"].all()  # both trees had mass: every item is a real, weighted transition
    assert_every_device_matches(results, "per")


def test_add_writes_each_devices_rows_into_its_own_shard(results):
    """Caught: each device given the other device's rows (`parallel.shard` stacking them in reverse)."""
    expected, got = group(results, "add/expected"), group(results, "add/got")
    assert sorted(got) == sorted(expected)
    for name, value in expected.items():
        np.testing.assert_array_equal(got[name], value, err_msg=name)


def test_learn_keeps_both_devices_on_identical_parameters(results):
    """After several `learn` calls on different shards, every array of the learner state and every metric is
    bit for bit the same on both devices, though the sum trees (set by each device's own td errors) differ.

    Caught: the gradient psum dropped (each device steps on its own batch); the metrics (loss, is_weight_min)
    left per-device."""
    state0, state1 = group(results, "learn/state/device0"), group(results, "learn/state/device1")
    assert sorted(state0) == sorted(state1)
    for name, value in state0.items():
        np.testing.assert_array_equal(state1[name], value, err_msg=name)
    initial = group(results, "learn/initial")
    assert all(
        not np.array_equal(state0[f"[0]{name}"], value) for name, value in initial.items() if name.startswith(".params")
    )  # it learned
    trees = group(results, "learn/priority")
    assert not np.array_equal(trees["device0/.nodes"], trees["device1/.nodes"])


if __name__ == "__main__":
    np.savez(sys.argv[1], **two_device_results())
