"""One whole update against a reference written apart from learner.py, and the wrong updates it must catch.

The reference takes the network's forward pass as given (tests/test_networks.py checks it against XLA's own
convolutions) and writes everything after it independently: the double-Q target in numpy, the masked Huber loss
and its gradient in plain JAX, the global-norm clip, Adam (with its bias corrections) and the target update in
float64 numpy. Tolerances are float32 round-off of that arithmetic.

Each test's docstring names the wrong implementations it was run against and caught (see docs/update-tests.md
and benchmarks/mutation_check.py, which applies each wrong version and runs the test that must fail).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_ddqn import make_learner, preset, replay
from tests import golden_update

N_ACTIONS = 4


def config(**kw):
    # Huber delta 0.5 puts some TD errors in the quadratic part and some in the linear part; the clip binds on
    # some steps and not others; Adam's eps is the size of the smaller gradients, so the clipped scale shows in
    # the step (with eps ~ 0, Adam's first step is lr * sign(g) whatever the clip did); lr halves every update;
    # a Polyak step every update plus a hard copy every 2nd; K = 4 updates per learn call.
    base = dict(
        gamma=0.9,
        huber_delta=0.5,
        learning_rate=1e-2,
        lr_decay_every_updates=1,
        lr_decay_factor=0.5,
        adam_eps=1e-4,
        max_grad_norm=0.5,
        target_tau=0.3,
        target_update_every_updates=1,
        target_hard_copy_every_updates=2,
        env_steps_per_update=1,
        replay_capacity=200,
        warmup_env_steps=40,
        batch_size=8,
    )
    return preset("tiny", **{**base, **kw})


class Setup(NamedTuple):
    c: object
    learner: object
    update: object  # jitted learner.update
    learn: object  # jitted learner.learn
    reference_grad: object  # jitted value-and-grad of the reference loss


@pytest.fixture(scope="module")
def setup() -> Setup:
    c = config()
    learner = make_learner(c, N_ACTIONS)
    return Setup(c, learner, jax.jit(learner.update), jax.jit(learner.learn), reference_value_and_grad(c, learner))


def hand_batch(c, seed, batch=12, masked=(3, 7)):
    rng = np.random.default_rng(seed)
    shape = (batch,) + c.obs_shape
    mask = np.ones(batch, np.float32)
    mask[list(masked)] = 0.0
    return replay.Batch(
        obs_tm1=jnp.asarray(rng.integers(0, 256, shape, dtype=np.uint8)),
        action_tm1=jnp.asarray(rng.integers(0, N_ACTIONS, batch), jnp.int32),
        reward_t=jnp.asarray(rng.choice([-1.0, 0.0, 1.0], batch), jnp.float32),
        done_t=jnp.asarray(rng.integers(0, 2, batch), jnp.float32),
        obs_t=jnp.asarray(rng.integers(0, 256, shape, dtype=np.uint8)),
        mask=jnp.asarray(mask),
        discount_t=jnp.full(batch, c.gamma, jnp.float32),
    )


def initial_state(setup: Setup, seed=0):
    """A learner state whose target net differs from its online net (another init), so their argmaxes disagree."""
    state = setup.learner.init(jax.random.PRNGKey(seed))
    return state._replace(target_params=setup.learner.init(jax.random.PRNGKey(seed + 100)).params)


def to64(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def reference_value_and_grad(c, learner):
    """The masked Huber loss of fixed targets y and its gradient, written apart from learner.loss_fn."""
    delta = c.huber_delta

    def loss(params, y, obs_tm1, actions, mask):
        q = learner.q_values(params, obs_tm1)  # [B, A]
        td = y - q[jnp.arange(q.shape[0]), actions]
        a = jnp.abs(td)
        elementwise = jnp.where(a <= delta, 0.5 * td**2, delta * (a - 0.5 * delta))
        return jnp.sum(mask * elementwise) / jnp.sum(mask), td

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


class ReferenceLearner:
    """Double DQN's update written out step by step; carries its own Adam moments."""

    def __init__(self, setup: Setup, params, target_params):
        self.c, self.q, self.value_and_grad = setup.c, jax.jit(setup.learner.q_values), setup.reference_grad
        self.params, self.target = to64(params), to64(target_params)
        self.mu = jax.tree.map(np.zeros_like, self.params)
        self.nu = jax.tree.map(np.zeros_like, self.params)
        self.count = 0

    def forward(self, params, obs):
        return np.asarray(self.q(jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params), obs), np.float64)

    def targets(self, batch):
        q_next_online = self.forward(self.params, batch.obs_t)  # [B, A]
        q_next_target = self.forward(self.target, batch.obs_t)  # [B, A]
        pick = q_next_online.argmax(axis=1)
        bootstrap = q_next_target[np.arange(len(pick)), pick]
        not_done = 1.0 - np.asarray(batch.done_t, np.float64)
        return (
            np.asarray(batch.reward_t, np.float64) + self.c.gamma * not_done * bootstrap,
            q_next_online,
            q_next_target,
        )

    def loss_and_grad(self, batch):
        y, *_ = self.targets(batch)
        params32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), self.params)
        (value, td), grad = self.value_and_grad(
            params32, jnp.asarray(y, jnp.float32), batch.obs_tm1, batch.action_tm1, batch.mask
        )
        return float(value), np.asarray(td, np.float64), to64(grad)

    def step(self, batch):
        loss, td, grad = self.loss_and_grad(batch)
        norm = np.sqrt(sum(np.sum(g**2) for g in jax.tree.leaves(grad)))
        clipped = jax.tree.map(lambda g: g * min(1.0, self.c.max_grad_norm / norm), grad)
        lr = self.c.learning_rate * self.c.lr_decay_factor ** (self.count // self.c.lr_decay_every_updates)
        b1, b2 = 0.9, 0.999
        self.mu = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, self.mu, clipped)
        self.nu = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g**2, self.nu, clipped)
        self.count += 1
        t = self.count
        self.params = jax.tree.map(
            lambda p, m, v: p - lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + self.c.adam_eps),
            self.params,
            self.mu,
            self.nu,
        )
        c = self.c
        if t % c.target_update_every_updates == 0:
            self.target = jax.tree.map(lambda p, q: c.target_tau * p + (1 - c.target_tau) * q, self.params, self.target)
        if c.target_hard_copy_every_updates and t % c.target_hard_copy_every_updates == 0:
            self.target = jax.tree.map(np.copy, self.params)
        return dict(loss=loss, grad_norm=norm, lr=lr, td=td)


def assert_tree_close(actual, expected, rtol=2e-5, atol=1e-6, what=""):
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(actual)[0], jax.tree.leaves(expected)):
        np.testing.assert_allclose(
            np.asarray(a, np.float64), b, rtol=rtol, atol=atol, err_msg=f"{what}{jax.tree_util.keystr(path)}"
        )


def test_fixture_exercises_every_branch(setup):
    """The batch is only a strong check if it has each case in it: online and target argmax disagreeing on
    bootstrapped items, TD errors on both sides of the Huber threshold, masked items, and a clip that binds."""
    c = setup.c
    state = initial_state(setup)
    ref = ReferenceLearner(setup, state.params, state.target_params)
    batch = hand_batch(c, seed=0)
    _, q_online, q_target = ref.targets(batch)
    disagree = (q_online.argmax(1) != q_target.argmax(1)) & (np.asarray(batch.done_t) == 0)
    assert disagree.sum() >= 2
    _, td, _ = ref.loss_and_grad(batch)
    live = np.asarray(batch.mask) > 0
    assert (np.abs(td[live]) > c.huber_delta).any() and (np.abs(td[live]) < c.huber_delta).any()
    assert ref.step(batch)["grad_norm"] > c.max_grad_norm


def test_update_matches_the_reference_over_several_steps(setup):
    """Catches: online and target nets swapped in the target; q_t taken from obs_tm1; the wrong action gathered;
    gamma dropped from the bootstrap; MSE instead of Huber; the masked mean divided by B instead of the mask's sum;
    the clip removed; Adam without its schedule (or the schedule one update off); a Polyak step that drops
    (1 - tau) * target; a hard copy on the wrong update."""
    c = setup.c
    state = initial_state(setup)
    ref = ReferenceLearner(setup, state.params, state.target_params)
    for k in range(4):
        batch = hand_batch(c, seed=k)
        y, *_ = ref.targets(batch)
        expected = ref.step(batch)
        state, metrics = setup.update(state, batch)
        assert set(metrics) == {"loss", "td_abs", "q_taken", "target", "grad_norm", "lr"}
        live = np.asarray(batch.mask) > 0
        np.testing.assert_allclose(float(metrics["target"]), y[live].mean(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(float(metrics["loss"]), expected["loss"], rtol=1e-5)
        np.testing.assert_allclose(float(metrics["grad_norm"]), expected["grad_norm"], rtol=1e-5)
        np.testing.assert_allclose(float(metrics["lr"]), expected["lr"], rtol=1e-6)
        np.testing.assert_allclose(float(metrics["td_abs"]), np.abs(expected["td"][live]).mean(), rtol=1e-5)
        assert_tree_close(state.params, ref.params, what=f"params after update {k + 1}: ")
        assert_tree_close(state.target_params, ref.target, what=f"target after update {k + 1}: ")
    assert int(state.update_count) == 4


def test_learn_advances_the_rng_once_per_update(setup):
    """Catches: `sample_and_update` not storing the split key, so all K updates of a call draw one batch."""
    c = setup.c
    state = setup.learner.init(jax.random.PRNGKey(0))
    buffer = replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack)
    rng = np.random.default_rng(0)
    for i in range(20):
        buffer = replay.add(
            buffer,
            replay.StepRow(
                jnp.asarray(rng.integers(0, 256, (4, 42, 42), dtype=np.uint8)),
                jnp.asarray(rng.integers(0, 4, 4)),
                jnp.asarray(rng.choice([-1.0, 1.0], 4), jnp.float32),
                jnp.zeros(4, bool),
                jnp.ones(4, bool),
                jnp.full(4, i == 0),
            ),
        )
    after, _, _ = setup.learn(state, buffer)
    key, expected = state.rng, state
    for _ in range(4):  # K = num_envs / env_steps_per_update
        key, sample_key = jax.random.split(key)
        batch = replay.sample(buffer, sample_key, c.batch_size, c.frame_stack, n_step=c.n_step, gamma=c.gamma)
        expected, _ = setup.update(expected, batch)
    np.testing.assert_array_equal(after.rng, key)
    # And the K updates are the updates on the K batches those keys draw, in order.
    assert_tree_close(after.params, to64(expected.params), rtol=1e-5, atol=1e-7)


@pytest.mark.skipif(not golden_update.GOLDEN.exists(), reason="no recorded golden state")
def test_with_every_switch_off_the_update_is_the_recorded_one():
    """The extensions (target rule, n-step, dueling, noisy, PER) left the default update as it was: the state
    after a fixed scenario equals the one recorded at b817bf8, before they existed (tests/golden_update.py)."""
    recorded = dict(np.load(golden_update.GOLDEN))
    recorded_on = str(recorded.pop("__recorded_on__"))
    now = golden_update.run_scenario()
    assert sorted(now) == sorted(recorded)
    exact = recorded_on == golden_update.recorded_on()
    for name, value in recorded.items():
        if exact:  # same jaxlib, same CPU: the same arithmetic, bit for bit
            np.testing.assert_array_equal(now[name], value, err_msg=name)
        else:  # another XLA build rounds differently; Adam turns a near-zero gradient's rounding into a step of
            # up to lr (1e-3 here), so a parameter may move by about lr however exact the rest is
            np.testing.assert_allclose(now[name], value, rtol=1e-3, atol=1e-3, err_msg=f"{name} ({recorded_on})")
