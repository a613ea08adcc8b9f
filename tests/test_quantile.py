"""QR-DQN's quantile head (`head quantile`): the midpoints, the Double-Q quantile target and the quantile Huber loss
against numpy references written with explicit loops, the planted wrong versions those references catch, the
[B, A, N] network, one update against numpy, what composes and what is refused, and a tiny run through the CLI.

A planted version is the package's own function with one piece of text replaced (`planted`), so each shows that
the reference check fails on that one bug. With the head off the update is the recorded one bit for bit
(tests/test_update_reference.py's golden test).
"""

from __future__ import annotations

import inspect
import subprocess
import sys
import textwrap
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import train
from jax_ddqn import ConfigError, make_learner, preset, prioritized, replay
from jax_ddqn.config import PRESET_NAMES
from jax_ddqn.evaluate import evaluate, load_agent
from jax_ddqn.learner import (
    double_quantile_targets,
    huber,
    max_quantile_targets,
    quantile_huber_loss,
    quantile_midpoints,
)
from jax_ddqn.networks import make_network
from jax_ddqn.run_log import read_metrics
from tests.test_prioritized_replay import per_buffer, per_config

ROOT = Path(__file__).resolve().parents[1]
N_ACTIONS = 4


# --- the numpy references, written with loops ------------------------------------------------------------------------


def np_midpoints(n: int) -> np.ndarray:
    return np.array([(2 * i - 1) / (2 * n) for i in range(1, n + 1)])


def np_quantile_huber_loss(theta: np.ndarray, target: np.ndarray, kappa: float) -> np.ndarray:
    """Dabney et al.'s eq. 10 item by item: for each predicted quantile i and target sample j, u = target_j -
    theta_i, the Huber of u at kappa weighted by |tau_i - 1{u < 0}| and divided by kappa; summed over i, averaged
    over j."""
    batch, n = theta.shape
    m = target.shape[1]
    out = np.zeros(batch)
    for b in range(batch):
        for i in range(n):
            tau = (2 * (i + 1) - 1) / (2 * n)
            for j in range(m):
                u = float(target[b, j]) - float(theta[b, i])
                h = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
                out[b] += abs(tau - (1.0 if u < 0 else 0.0)) * h / kappa / m
    return out


def np_quantile_targets(rewards, dones, theta_select, theta_target, gamma) -> np.ndarray:
    """a* = the argmax of theta_select's mean over quantiles (the first on ties); y_i = r + gamma (1 - done)
    theta_target(s', a*)_i."""
    batch, actions, n = theta_select.shape
    gamma = np.broadcast_to(np.asarray(gamma, np.float64), (batch,))
    y = np.empty((batch, n))
    for b in range(batch):
        means = [sum(float(theta_select[b, a, i]) for i in range(n)) / n for a in range(actions)]
        a_star = max(range(actions), key=lambda a: (means[a], -a))
        for i in range(n):
            y[b, i] = float(rewards[b]) + gamma[b] * (1.0 - float(dones[b])) * float(theta_target[b, a_star, i])
    return y


# --- planted wrong versions ------------------------------------------------------------------------------------------


def planted(fn, old: str, new: str, callers=()) -> dict:
    """A namespace holding `fn` with `old` replaced by `new` in its source, beside the module's other names; the
    `callers` are compiled there again, unchanged, so that they call the planted `fn`."""
    source = textwrap.dedent(inspect.getsource(fn))
    assert source.count(old) == 1, f"{old!r} is not in {fn.__name__} exactly once: update the planted bug"
    namespace = dict(fn.__globals__)
    exec(compile(source.replace(old, new), f"<planted {fn.__name__}>", "exec"), namespace)
    for caller in callers:
        exec(compile(textwrap.dedent(inspect.getsource(caller)), f"<{caller.__name__}>", "exec"), namespace)
    return namespace


FLIPPED_INDICATOR = planted(quantile_huber_loss, "(u < 0)", "(u > 0)")
KAPPA_IGNORED = planted(quantile_huber_loss, "huber(u, kappa) / kappa", "huber(u, 1.0)")
REDUCTION_SWAPPED = planted(  # mean over the predicted quantiles, sum over the target samples
    quantile_huber_loss,
    "jnp.sum(jnp.mean(weight * huber(u, kappa) / kappa, axis=-1), axis=-1)",
    "jnp.mean(jnp.sum(weight * huber(u, kappa) / kappa, axis=-1), axis=-1)",
)
PAIRS_TRANSPOSED = planted(  # u_ji = theta_j - target_i: tau then weights the target samples
    quantile_huber_loss, "u = target[:, None, :] - theta[:, :, None]", "u = theta[:, None, :] - target[:, :, None]"
)
HALF_STEP_MIDPOINTS = planted(  # tau_i = i / N
    quantile_midpoints, "(2 * i - 1) / (2 * num_quantiles)", "i / num_quantiles", callers=(quantile_huber_loss,)
)
TARGET_NET_SELECTS = planted(
    double_quantile_targets, "jnp.mean(theta_next_online, axis=-1)", "jnp.mean(theta_next_target, axis=-1)"
)
FIRST_QUANTILE_SELECTS = planted(  # the online net selects, but by its lowest quantile instead of its mean
    double_quantile_targets, "jnp.mean(theta_next_online, axis=-1)", "theta_next_online[..., 0]"
)


# --- the midpoints ---------------------------------------------------------------------------------------------------


def check_midpoints(midpoints) -> None:
    for n in (1, 2, 5, 200):
        tau = midpoints(n)
        assert tau.shape == (n,) and tau.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(tau), np_midpoints(n), rtol=1e-6)


def test_midpoints_match_numpy():
    """Catches (planted): tau_i = i / N, half a step off."""
    check_midpoints(quantile_midpoints)


def test_the_midpoint_check_fails_on_the_half_step():
    with pytest.raises(AssertionError):
        check_midpoints(HALF_STEP_MIDPOINTS["quantile_midpoints"])


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 400))
def test_midpoints_are_centred_bins(n):
    """Each tau_i is the centre of the i-th of N equal bins of [0, 1]: strictly increasing, symmetric about 1/2,
    a step of 1/N apart, half a step from each end."""
    tau = np.asarray(quantile_midpoints(n), np.float64)
    np.testing.assert_allclose(tau + tau[::-1], 1.0, atol=1e-6)
    np.testing.assert_allclose(np.diff(tau), 1.0 / n, atol=1e-6)
    np.testing.assert_allclose([tau[0], 1.0 - tau[-1]], 0.5 / n, atol=1e-6)


# --- the quantile Huber loss -----------------------------------------------------------------------------------------


def loss_cases():
    """(theta [B, N], target [B, M], kappa): N != M (so the two axes' reductions differ) and N == M (the learner's
    case); errors of both signs, on both sides of kappa; kappa != 1 (so dropping it shows)."""
    rng = np.random.default_rng(0)
    return [
        (rng.normal(0, 1.5, (3, 5)).astype(np.float32), rng.normal(0.5, 1.5, (3, 7)).astype(np.float32), 0.7),
        (rng.normal(0, 2.0, (4, 6)).astype(np.float32), rng.normal(-0.5, 2.0, (4, 6)).astype(np.float32), 1.6),
    ]


def check_loss(loss, cases=None) -> None:
    for theta, target, kappa in loss_cases() if cases is None else cases:
        out = loss(jnp.asarray(theta), jnp.asarray(target), kappa)
        assert out.shape == (theta.shape[0],) and out.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(out), np_quantile_huber_loss(theta, target, kappa), rtol=1e-5)


def test_loss_cases_exercise_every_branch():
    for theta, target, kappa in loss_cases():
        u = target[:, None, :] - theta[:, :, None]
        assert (u < 0).any() and (u > 0).any()
        assert (np.abs(u) < kappa).any() and (np.abs(u) > kappa).any() and kappa != 1.0


class TestQuantileHuberLoss(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_the_loop_reference(self):
        """Catches (planted): the indicator flipped to 1{u > 0}; kappa ignored; the reductions swapped (mean over
        the quantiles, sum over the targets); the pairs transposed; the midpoints half a step off."""
        check_loss(self.variant(quantile_huber_loss, static_argnums=2))

    @chex.variants(with_jit=True, without_jit=True)
    def test_by_hand(self):
        # tau = 1/4, 3/4; u = 2 - 0 = 2 above the first quantile (weight tau = 1/4), u = 2 - 4 = -2 below the
        # second (weight 1 - tau = 1/4); huber_1(2) = 1.5: 0.25 * 1.5 + 0.25 * 1.5. A flipped indicator: 2.25.
        loss = self.variant(quantile_huber_loss, static_argnums=2)
        np.testing.assert_allclose(loss(jnp.array([[0.0, 4.0]]), jnp.array([[2.0]]), 1.0), [0.75], rtol=1e-6)


@pytest.mark.parametrize(
    "bug,square_only",
    [
        (FLIPPED_INDICATOR, False),
        (KAPPA_IGNORED, False),
        (REDUCTION_SWAPPED, False),
        (PAIRS_TRANSPOSED, True),  # with N != M its pairs do not even broadcast; N == M gives a wrong number
        (HALF_STEP_MIDPOINTS, False),
    ],
    ids=["flipped-indicator", "kappa-ignored", "reductions-swapped", "pairs-transposed", "half-step-midpoints"],
)
def test_the_loss_check_fails_on_each_planted_bug(bug, square_only):
    cases = [case for case in loss_cases() if case[0].shape == case[1].shape or not square_only]
    with pytest.raises(AssertionError):
        check_loss(bug["quantile_huber_loss"], cases)


@settings(max_examples=30, deadline=None)
@given(
    data=st.data(),
    batch=st.integers(1, 4),
    n=st.integers(1, 8),
    m=st.integers(1, 8),
    kappa=st.floats(0.05, 5.0),
    shift=st.floats(-20.0, 20.0),
)
def test_loss_matches_the_loop_reference_and_its_symmetries(data, batch, n, m, kappa, shift):
    """Against the loops on any shapes and kappa; unchanged when theta and the targets shift together and when the
    target samples are permuted (only their set matters); never negative."""
    floats = st.floats(-10, 10, width=32)
    theta = data.draw(hnp.arrays(np.float32, (batch, n), elements=floats))
    target = data.draw(hnp.arrays(np.float32, (batch, m), elements=floats))
    out = np.asarray(quantile_huber_loss(jnp.asarray(theta), jnp.asarray(target), kappa), np.float64)
    np.testing.assert_allclose(out, np_quantile_huber_loss(theta, target, kappa), rtol=1e-4, atol=1e-5)
    assert (out >= 0).all()
    shifted = quantile_huber_loss(jnp.asarray(theta) + shift, jnp.asarray(target) + shift, kappa)
    np.testing.assert_allclose(shifted, out, rtol=1e-3, atol=1e-3)
    permuted = target[:, np.random.default_rng(n * m).permutation(m)]
    np.testing.assert_allclose(quantile_huber_loss(jnp.asarray(theta), jnp.asarray(permuted), kappa), out, rtol=1e-5)


def test_one_quantile_is_half_the_scalar_huber_over_kappa():
    """N = 1: tau = 1/2 on both sides, so the loss is huber_kappa(u) / (2 kappa), the scalar head's loss scaled."""
    u = jnp.linspace(-3.0, 3.0, 13)
    out = quantile_huber_loss(jnp.zeros((13, 1)), u[:, None], 0.5)
    np.testing.assert_allclose(out, huber(u, 0.5) / (2 * 0.5), rtol=1e-6)


def test_minimising_the_loss_finds_the_midpoint_quantiles_of_the_targets():
    """What the loss is for: with a small kappa, descending it moves theta_i to the tau_i-quantile of the target
    samples (Dabney et al., Lemma 2). A flipped indicator would find the 1 - tau_i quantiles, in reverse order."""
    targets = jnp.asarray(np.random.default_rng(0).normal(1.0, 1.0, (1, 801)), jnp.float32)
    grad = jax.grad(lambda theta: quantile_huber_loss(theta, targets, 0.01).sum())

    @jax.jit
    def descend(theta):
        return jax.lax.fori_loop(0, 4000, lambda _, t: t - 0.05 * grad(t), theta)

    theta = np.asarray(descend(jnp.zeros((1, 4))))[0]
    np.testing.assert_allclose(theta, np.quantile(np.asarray(targets[0]), np_midpoints(4)), atol=0.03)


# --- the target distribution -----------------------------------------------------------------------------------------


def target_case():
    """Bootstrapped items where the online net's mean picks another action than the target net's mean, and than
    the online net's lowest quantile; an n-step batch's per-item discounts; terminals."""
    rng = np.random.default_rng(1)
    batch, n = 24, 5
    online = rng.normal(0, 1, (batch, N_ACTIONS, n)).astype(np.float32)
    target = rng.normal(0, 1, (batch, N_ACTIONS, n)).astype(np.float32)
    rewards = rng.choice([-1.0, 0.0, 1.0], batch).astype(np.float32)
    dones = (rng.random(batch) < 0.25).astype(np.float32)
    discounts = (0.9 ** rng.integers(1, 4, batch)).astype(np.float32)
    return rewards, dones, online, target, discounts


def check_double_targets(targets) -> None:
    rewards, dones, online, target, discounts = target_case()
    for gamma in (discounts, 0.9):
        y = targets(rewards, dones, online, target, gamma)
        assert y.shape == (len(rewards), online.shape[-1]) and y.dtype == jnp.float32
        expected = np_quantile_targets(rewards, dones, online, target, gamma)
        np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-5, atol=1e-6)


def test_target_case_tells_the_selectors_apart():
    rewards, dones, online, target, _ = target_case()
    live = dones == 0
    pick = online.mean(-1).argmax(-1)
    assert (pick != target.mean(-1).argmax(-1))[live].sum() >= 3
    assert (pick != online[..., 0].argmax(-1))[live].sum() >= 3
    assert (~live).sum() >= 2


class TestQuantileTargets(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_double_matches_the_loop_reference(self):
        """Catches (planted): the target net picking the action; the online net picking by its lowest quantile."""
        check_double_targets(self.variant(double_quantile_targets))

    @chex.variants(with_jit=True, without_jit=True)
    def test_max_is_the_target_net_selecting(self):
        rewards, dones, online, target, discounts = target_case()
        y = self.variant(max_quantile_targets)(rewards, dones, target, discounts)
        np.testing.assert_allclose(y, np_quantile_targets(rewards, dones, target, target, discounts), rtol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_by_hand_online_selects_target_evaluates(self):
        # Online means 5, 1, 0 pick action 0; the target's means 2, 0, 9 would pick action 2.
        online = jnp.array([[[4.0, 6.0], [0.0, 2.0], [-1.0, 1.0]]])
        target = jnp.array([[[1.0, 3.0], [0.0, 0.0], [8.0, 10.0]]])
        r, d = jnp.array([1.0]), jnp.array([0.0])
        np.testing.assert_allclose(self.variant(double_quantile_targets)(r, d, online, target, 0.5), [[1.5, 2.5]])
        np.testing.assert_allclose(self.variant(max_quantile_targets)(r, d, target, 0.5), [[5.0, 6.0]])
        np.testing.assert_allclose(
            self.variant(double_quantile_targets)(r, jnp.array([1.0]), online, target, 0.5), [[1.0, 1.0]]
        )


@pytest.mark.parametrize("bug", [TARGET_NET_SELECTS, FIRST_QUANTILE_SELECTS], ids=["target-selects", "lowest-quantile"])
def test_the_target_check_fails_on_each_planted_bug(bug):
    with pytest.raises(AssertionError):
        check_double_targets(bug["double_quantile_targets"])


@settings(max_examples=30, deadline=None)
@given(data=st.data(), batch=st.integers(1, 6), actions=st.integers(1, 5), n=st.integers(1, 6))
def test_double_targets_match_the_loop_reference_on_any_shapes(data, batch, actions, n):
    # Integer-valued quantiles: their means are exact in float32 and float64, so ties break alike (the first).
    ints = st.integers(-20, 20).map(float)
    online = data.draw(hnp.arrays(np.float32, (batch, actions, n), elements=ints))
    target = data.draw(hnp.arrays(np.float32, (batch, actions, n), elements=ints))
    rewards = data.draw(hnp.arrays(np.float32, batch, elements=ints))
    dones = data.draw(hnp.arrays(np.bool_, batch))
    gamma = data.draw(hnp.arrays(np.float32, batch, elements=st.floats(0.0, 1.0, width=32)))
    y = double_quantile_targets(rewards, dones, online, target, gamma)
    np.testing.assert_allclose(y, np_quantile_targets(rewards, dones, online, target, gamma), rtol=1e-5, atol=1e-5)


# --- the network -----------------------------------------------------------------------------------------------------


def obs_batch(c, seed, batch=6):
    return jnp.asarray(np.random.default_rng(seed).integers(0, 256, (batch,) + c.obs_shape, dtype=np.uint8))


@pytest.mark.parametrize("dueling,noisy", [(False, False), (True, False), (False, True)])
def test_the_quantile_head_emits_n_quantiles_per_action(dueling, noisy):
    c = preset("tiny")
    net = make_network(c.architecture, N_ACTIONS, dueling=dueling, noisy=noisy, num_atoms=7)
    params = jax.jit(net.init)(jax.random.PRNGKey(0), obs_batch(c, 0))
    theta = jax.jit(net.apply)(params, obs_batch(c, 1), jax.random.PRNGKey(1) if noisy else None)
    assert theta.shape == (6, N_ACTIONS, 7) and theta.dtype == jnp.float32
    assert np.unique(np.asarray(theta).round(6)).size > N_ACTIONS * 7 // 2  # the quantiles are not one value


def test_dueling_quantiles_are_value_plus_mean_centred_advantage_per_quantile():
    """theta(s, a, i) = V(s, i) + A(s, a, i) - mean_a A(s, a, i), and so V is the mean over the actions. Catches:
    the advantage centred over the quantiles instead of the actions (benchmarks/mutation_check.py)."""
    c = preset("tiny")
    net = make_network(c.architecture, N_ACTIONS, dueling=True, num_atoms=5)
    obs = obs_batch(c, 2)
    params = net.init(jax.random.PRNGKey(3), obs)
    theta, state = net.apply(params, obs, capture_intermediates=True, mutable=["intermediates"])
    value = np.asarray(state["intermediates"]["value"]["__call__"][0])  # [B, N]
    advantage = np.asarray(state["intermediates"]["advantage"]["__call__"][0]).reshape(-1, N_ACTIONS, 5)
    expected = value[:, None, :] + advantage - advantage.mean(axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(theta), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(theta).mean(axis=1), value, rtol=1e-4, atol=1e-5)


def test_the_scalar_heads_params_and_outputs_are_untouched():
    """num_atoms 0 is the network as it was: the same tree and values under one key, [B, A] out."""
    c = preset("tiny")
    obs, key = obs_batch(c, 0), jax.random.PRNGKey(0)
    old = make_network(c.architecture, N_ACTIONS).init(key, obs)
    new = make_network(c.architecture, N_ACTIONS, num_atoms=0).init(key, obs)
    jax.tree.map(np.testing.assert_array_equal, old, new)
    assert make_network(c.architecture, N_ACTIONS).apply(old, obs).shape == (6, N_ACTIONS)


# --- the learner -----------------------------------------------------------------------------------------------------


def quantile_config(**kw):
    # kappa 0.5, unlike huber_delta (1), so either one read for the other shows; gamma 0.9 against the batch's
    # gamma^k discounts.
    base = dict(head="quantile", num_quantiles=6, quantile_kappa=0.5, gamma=0.9, target_update_every_updates=1000)
    return preset("tiny", **{**base, **kw})


def hand_batch(c, seed=0, batch=12, masked=(2, 9)):
    rng = np.random.default_rng(seed)
    mask = np.ones(batch, np.float32)
    mask[list(masked)] = 0.0
    return replay.Batch(
        obs_tm1=obs_batch(c, seed, batch),
        action_tm1=jnp.asarray(rng.integers(0, N_ACTIONS, batch), jnp.int32),
        reward_t=jnp.asarray(rng.choice([-1.0, 0.0, 1.0], batch), jnp.float32),
        done_t=jnp.asarray(rng.random(batch) < 0.25, jnp.float32),
        discount_t=jnp.asarray(c.gamma ** rng.integers(1, 4, batch), jnp.float32),
        obs_t=obs_batch(c, seed + 1, batch),
        mask=jnp.asarray(mask),
    )


def reference_terms(c, n_actions, params, target_params, batch):
    """(per-item loss [B], target [B, N], theta of the action taken [B, N], online and target theta(s') [B, A, N])
    in float64, from the network's forward pass and the loop references."""
    net = make_network(c.architecture, n_actions, c.conv_impl, dueling=c.dueling, num_atoms=c.num_quantiles)
    apply = jax.jit(net.apply)
    theta = np.asarray(apply(params, batch.obs_tm1), np.float64)
    online_t = np.asarray(apply(params, batch.obs_t), np.float64)
    target_t = np.asarray(apply(target_params, batch.obs_t), np.float64)
    b = jax.device_get(batch)
    select = target_t if c.target == "max" else online_t
    y = np_quantile_targets(b.reward_t, b.done_t, select, target_t, b.discount_t)
    taken = theta[np.arange(len(b.action_tm1)), b.action_tm1]
    return np_quantile_huber_loss(taken, y, c.quantile_kappa), y, taken, online_t, target_t


def two_nets(learner, seed=0):
    state = learner.init(jax.random.PRNGKey(seed))
    return state._replace(target_params=learner.init(jax.random.PRNGKey(seed + 100)).params)


@pytest.mark.parametrize("target", ["double", "max"])
def test_an_update_matches_the_loop_reference_under_jit(target):
    """The loss is the masked mean of each item's quantile Huber loss against the rule's target distribution,
    bootstrapped with the batch's gamma^k; the logged q_taken and target are the means of the quantiles; gradients
    reach only the online net. Catches: online and target nets swapped in the double target; the target rule
    ignored; the config's gamma in place of the batch's discount; huber_delta read for kappa; the first action's
    quantiles gathered instead of the action taken's (benchmarks/mutation_check.py, the quantile rows)."""
    c = quantile_config(target=target)
    learner = make_learner(c, N_ACTIONS)
    state = two_nets(learner)
    batch = hand_batch(c)
    per_item, y, taken, online_t, target_t = reference_terms(c, N_ACTIONS, state.params, state.target_params, batch)
    live = np.asarray(batch.mask) > 0
    bootstrapped = live & (np.asarray(batch.done_t) == 0)
    assert (online_t.mean(-1).argmax(-1) != target_t.mean(-1).argmax(-1))[bootstrapped].any()

    new, metrics = jax.jit(learner.update)(state, batch)
    assert set(metrics) == {"loss", "td_abs", "q_taken", "target", "grad_norm", "lr"}
    assert all(np.isfinite(float(v)) for v in metrics.values())
    np.testing.assert_allclose(float(metrics["loss"]), per_item[live].mean(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["target"]), y.mean(-1)[live].mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(metrics["q_taken"]), taken.mean(-1)[live].mean(), rtol=1e-4, atol=1e-6)
    td = np.abs(y.mean(-1) - taken.mean(-1))[live].mean()
    np.testing.assert_allclose(float(metrics["td_abs"]), td, rtol=1e-5)
    chex.assert_trees_all_equal(new.target_params, state.target_params)
    assert any(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new.params, state.params)))


def test_q_values_and_acting_read_the_mean_over_quantiles():
    """evaluate, act and the CLI's value traces see [B, A] Q-values: the mean of each action's quantiles.
    Catches: q_values reading one quantile (the first) instead of the mean (benchmarks/mutation_check.py)."""
    c = quantile_config()
    learner = make_learner(c, N_ACTIONS)
    params = learner.init(jax.random.PRNGKey(0)).params
    obs = obs_batch(c, 4, batch=32)
    net = make_network(c.architecture, N_ACTIONS, num_atoms=c.num_quantiles)
    theta = np.asarray(jax.jit(net.apply)(params, obs), np.float64)
    q = np.asarray(jax.jit(learner.q_values)(params, obs))
    assert q.shape == (32, N_ACTIONS)
    np.testing.assert_allclose(q, theta.mean(-1), rtol=1e-5, atol=1e-6)
    greedy = jax.jit(learner.act)(params, obs, jax.random.PRNGKey(0), 0.0)
    np.testing.assert_array_equal(greedy, theta.mean(-1).argmax(-1))


def test_prioritized_replay_takes_its_priorities_from_each_items_quantile_loss():
    """One learn call with PER and 3-step windows: the loss is the IS-weighted mean of the per-item quantile loss,
    and the drawn leaves then hold (loss_i + eps)^alpha, as Dopamine prioritises QR-DQN (sqrt(loss) there, alpha
    1/2). Catches: priorities from the mean TD |mean y - mean theta| (benchmarks/mutation_check.py)."""
    c = per_config(head="quantile", num_quantiles=6, quantile_kappa=0.5, n_step=3)
    learner = make_learner(c, 6)
    state = learner.init(jax.random.PRNGKey(3))
    state = state._replace(update_count=jnp.int32(218), target_params=learner.init(jax.random.PRNGKey(4)).params)
    buffer = per_buffer(c)
    _, sample_key = jax.random.split(state.rng)
    batch, idx = replay.sample_prioritized(buffer, sample_key, c.batch_size, c.frame_stack, n_step=3, gamma=c.gamma)
    assert len(set(np.asarray(batch.discount_t).round(6).tolist())) > 1  # windows of several lengths
    p = np.asarray(prioritized.get(buffer.priority, idx), np.float64)
    w = (p.min() / p) ** (0.4 + 0.6 * 218 / 436)
    per_item, *_ = reference_terms(c, 6, state.params, state.target_params, batch)
    assert np.asarray(batch.mask).all() and len(set(p.tolist())) > 1

    _, after, metrics = jax.jit(learner.learn)(state, buffer)
    np.testing.assert_allclose(float(metrics["loss"]), np.sum(w * per_item) / c.batch_size, rtol=1e-5)
    expected = (per_item + c.per_eps) ** c.per_alpha
    np.testing.assert_allclose(np.asarray(prioritized.get(after.priority, idx)), expected, rtol=1e-5)


# Switches a distributional head composes with, each set in one learn check (`check_learns_with`).
COMPOSING = {
    "dueling-noisy": dict(dueling=True, noisy=True),
    "max-layernorm-resets": dict(target="max", layer_norm=True, reset_every_updates=2),
    "per-nstep-shift-average": dict(
        per_alpha=0.5, n_step=3, augment_pad=2, policy_average_tau=0.01, eval_policy="averaged"
    ),
}


@pytest.mark.parametrize("switches", COMPOSING.values(), ids=COMPOSING.keys())
def test_the_head_composes_with_the_other_switches_in_learn(switches):
    """K = 4 sampled updates per call under jit with each combination: finite metrics, every update counted."""
    check_learns_with(
        quantile_config(num_envs=4, env_steps_per_update=1, replay_capacity=400, warmup_env_steps=16, **switches)
    )


def check_learns_with(c) -> None:
    """Two learn calls of K = 4 updates each under jit on 16 random rows of 4 lanes: finite metrics, 8 updates."""
    learner = make_learner(c, N_ACTIONS)
    state = learner.init(jax.random.PRNGKey(0))
    buffer = replay.init(c.replay_capacity, 4, (42, 42), 4, prioritized=c.per_alpha > 0)
    rng = np.random.default_rng(0)
    add = jax.jit(lambda b, r: replay.add(b, r, frame_stack=4))
    for i in range(16):
        row = replay.StepRow(
            jnp.asarray(rng.integers(0, 256, (4, 42, 42), dtype=np.uint8)),
            jnp.asarray(rng.integers(0, N_ACTIONS, 4), jnp.int32),
            jnp.asarray(rng.choice([-1.0, 0.0, 1.0], 4), jnp.float32),
            jnp.asarray(rng.random(4) < 0.1),
            jnp.ones(4, bool),
            jnp.full(4, i == 0),
        )
        buffer = add(buffer, row)
    learn = jax.jit(learner.learn)
    for _ in range(2):
        state, buffer, metrics = learn(state, buffer)
    assert int(state.update_count) == 8
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics


# --- the config ------------------------------------------------------------------------------------------------------


def test_the_head_is_off_in_every_preset_and_a_cli_flag():
    assert all(preset(name).head == "scalar" for name in PRESET_NAMES)
    c, _ = train.parse(["--preset", "tiny", "--head", "quantile", "--num-quantiles", "51", "--quantile-kappa", "2"])
    assert (c.head, c.num_quantiles, c.quantile_kappa) == ("quantile", 51, 2.0)
    assert preset("ddqn").num_quantiles == 200 and preset("ddqn").quantile_kappa == 1.0  # Dopamine's QR-DQN


@pytest.mark.parametrize(
    "fields,message",
    [
        (dict(head="categorical"), "invalid head='categorical': must be one of ('scalar', 'quantile', 'hl_gauss')"),
        (dict(head="quantile", target="munchausen"), "invalid target='munchausen': must be 'double' or 'max' with"),
        (dict(head="quantile", num_quantiles=0), "invalid num_quantiles=0: must be > 0"),
        (dict(head="quantile", quantile_kappa=0.0), "invalid quantile_kappa=0.0: must be a finite number > 0"),
        (dict(quantile_kappa=float("inf")), "invalid quantile_kappa=inf: must be a finite number > 0"),
    ],
)
def test_what_does_not_compose_is_refused_in_one_line(fields, message):
    with pytest.raises(ConfigError) as raised:
        preset("tiny", **fields)
    assert str(raised.value).startswith(message) and "\n" not in str(raised.value)


# --- through the CLI -------------------------------------------------------------------------------------------------


def train_tiny(run_dir: Path, *flags: str) -> None:
    """`train.py --preset tiny` with `flags` for 800 agent steps, checkpointed at the end, logged every 400."""
    args = ["--preset", "tiny", "--no-progress", *flags, "--total-steps", "800", "--checkpoint-every", "800"]
    proc = subprocess.run(
        [sys.executable, "train.py", *args, "--log-every-env-steps", "400", "--run-dir", str(run_dir)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_a_tiny_quantile_run_of_two_seeds_trains_checkpoints_and_evaluates(tmp_path):
    """`train.py --head quantile --num-seeds 2` on real Pong: both seeds log finite losses, their checkpoints
    load as quantile learners whose Q-values are [B, A], and one plays an evaluation episode."""
    run_dir = tmp_path / "qr"
    train_tiny(run_dir, "--head", "quantile", "--num-quantiles", "8", "--num-seeds", "2")
    for seed in (0, 1):
        losses = [r["loss"] for r in read_metrics(run_dir / f"s{seed}") if r["kind"] == "train" and "loss" in r]
        assert losses and np.isfinite(losses).all()
    c, params, _ = load_agent(run_dir / "s1")
    assert (c.head, c.num_quantiles, c.seed) == ("quantile", 8, 1)
    assert params["params"]["q"]["kernel"].shape[-1] == 6 * 8  # Pong's 6 actions x 8 quantiles
    result = evaluate(c, params, episodes=1, eps=0.05, seed=0, value_estimates=True)
    assert result["episodes"] == 1 and np.isfinite([result["mean"], result["q_taken_mean"]]).all()
