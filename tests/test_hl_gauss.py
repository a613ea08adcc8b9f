"""HL-Gauss's histogram head (`head hl_gauss`): the target's histogram, its mean and the cross-entropy against numpy
references written with explicit loops and math.erf, the planted wrong versions those references catch, one update
against numpy (the Double-Q rule over the histograms' means), what composes and what is refused, and a tiny run
through the CLI. With the head off the update is the recorded one bit for bit (tests/test_update_reference.py).
"""

from __future__ import annotations

import math
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import train
from jax_ddqn import ConfigError, hl_gauss, make_learner, preset
from jax_ddqn.config import PRESET_NAMES
from jax_ddqn.evaluate import evaluate, load_agent
from jax_ddqn.hl_gauss import bin_edges, cross_entropy, histogram_mean, target_probs
from jax_ddqn.networks import make_network
from jax_ddqn.run_log import read_metrics
from tests.test_quantile import COMPOSING, check_learns_with, hand_batch, obs_batch, planted, train_tiny, two_nets

ROOT = Path(__file__).resolve().parents[1]
N_ACTIONS = 4


# --- the numpy references, written with loops ------------------------------------------------------------------------


def np_target_probs(y: float, v_min: float, v_max: float, bins: int, sigma: float) -> np.ndarray:
    """The Gaussian N(y, sigma^2), y clipped into [v_min, v_max], bin by bin: the mass between each bin's edges
    over the mass between the support's ends."""
    y = min(max(y, v_min), v_max)
    edge = [v_min + k * (v_max - v_min) / bins for k in range(bins + 1)]
    phi = [0.5 * (1.0 + math.erf((e - y) / (sigma * math.sqrt(2.0)))) for e in edge]
    return np.array([(phi[k + 1] - phi[k]) / (phi[-1] - phi[0]) for k in range(bins)])


def np_softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def np_mean(logits: np.ndarray, v_min: float, v_max: float) -> np.ndarray:
    bins = logits.shape[-1]
    centers = np.array([v_min + (k + 0.5) * (v_max - v_min) / bins for k in range(bins)])
    return (np_softmax(logits) * centers).sum(axis=-1)


def np_cross_entropy(logits: np.ndarray, probs: np.ndarray) -> np.ndarray:
    return np.array([-sum(p * math.log(q) for p, q in zip(pr, np_softmax(lg))) for lg, pr in zip(logits, probs)])


# --- planted wrong versions ------------------------------------------------------------------------------------------

SIGMA_IGNORED = planted(target_probs, "(jnp.sqrt(2.0) * sigma)", "jnp.sqrt(2.0)")
HALF_BIN_OFF = planted(target_probs, "(edges[None, :] - y)", "(edges[None, :] - y + (edges[1] - edges[0]) / 2)")
NOT_NORMALISED = planted(target_probs, "/ (cdf[:, -1:] - cdf[:, :1])", "/ 2.0")
NOT_CLIPPED = planted(target_probs, "jnp.clip(target, edges[0], edges[-1])", "target")
LEFT_EDGES_AS_CENTERS = planted(histogram_mean, "bin_centers(edges)", "edges[:-1]")
PROBS_FOR_LOG_PROBS = planted(cross_entropy, "jax.nn.log_softmax(logits, axis=-1)", "jax.nn.softmax(logits, axis=-1)")

SUPPORT = (-2.0, 3.0, 10)  # v_min, v_max, bins: bin width 0.5, not symmetric about 0
SIGMA = 0.375  # 0.75 of the bin width
TARGETS = np.array([-5.0, -2.0, -1.9, -0.3, 0.0, 0.26, 1.0, 2.74, 3.0, 40.0], np.float32)


def check_target_probs(fn) -> None:
    v_min, v_max, bins = SUPPORT
    got = np.asarray(jax.jit(fn, static_argnums=2)(jnp.asarray(TARGETS), bin_edges(*SUPPORT), SIGMA))
    want = np.stack([np_target_probs(float(y), v_min, v_max, bins, SIGMA) for y in TARGETS])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


def test_a_targets_histogram_matches_numpy():
    """Catches (planted): sigma ignored; the Gaussian off by half a bin; the bins' masses not normalised by the
    support's; a target outside the support not clipped into it."""
    check_target_probs(target_probs)


@pytest.mark.parametrize(
    "namespace", [SIGMA_IGNORED, HALF_BIN_OFF, NOT_NORMALISED, NOT_CLIPPED], ids=["sigma", "half-bin", "Z", "clip"]
)
def test_the_histogram_check_fails_on_each_planted_bug(namespace):
    with pytest.raises(AssertionError):
        check_target_probs(namespace["target_probs"])


@settings(max_examples=40, deadline=None)
@given(
    y=st.floats(-1e4, 1e4, allow_nan=False, width=32),
    bins=st.integers(2, 101),
    ratio=st.floats(0.1, 3.0),
)
def test_a_targets_histogram_is_a_distribution_whatever_the_target(y, bins, ratio):
    edges = bin_edges(-10.0, 10.0, bins)
    p = np.asarray(target_probs(jnp.asarray([y], jnp.float32), edges, ratio * 20.0 / bins))
    assert p.shape == (1, bins) and np.isfinite(p).all() and (p >= 0).all()
    np.testing.assert_allclose(p.sum(), 1.0, rtol=1e-5)


def test_a_targets_histogram_has_the_target_as_its_mean_inside_the_support():
    """At sigma = 0.75 bin widths, the histogram of y (4 sigma or more inside the support) averages back to y over the
    bins' centers to within a thousandth of a bin: the value the head learns is the target it was given. Nearer an
    edge, the Gaussian's mass past it is lost and the mean leans inward."""
    edges = bin_edges(-10.0, 10.0, 51)
    width = 20.0 / 51
    y = jnp.linspace(-10.0 + 4 * 0.75 * width, 10.0 - 4 * 0.75 * width, 997)
    p = target_probs(y, edges, 0.75 * width)
    back = jnp.sum(p * hl_gauss.bin_centers(edges), axis=-1)
    assert float(jnp.max(jnp.abs(back - y))) < 1e-3 * width


def check_mean_and_cross_entropy(mean_fn, cross_entropy_fn) -> None:
    v_min, v_max, bins = SUPPORT
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 2.0, (7, bins)).astype(np.float32)
    probs = np_softmax(rng.normal(0.0, 1.0, (7, bins)))
    edges = bin_edges(*SUPPORT)
    np.testing.assert_allclose(np.asarray(mean_fn(jnp.asarray(logits), edges)), np_mean(logits, v_min, v_max), 1e-5)
    got = np.asarray(cross_entropy_fn(jnp.asarray(logits), jnp.asarray(probs, jnp.float32)))
    np.testing.assert_allclose(got, np_cross_entropy(logits, probs), rtol=1e-5)


def test_the_histograms_mean_and_the_cross_entropy_match_numpy():
    """Catches (planted): the mean over the bins' left edges; probabilities in place of log-probabilities."""
    check_mean_and_cross_entropy(histogram_mean, cross_entropy)


@pytest.mark.parametrize("which", ["mean", "cross_entropy"])
def test_the_mean_and_cross_entropy_check_fails_on_each_planted_bug(which):
    fns = dict(mean=histogram_mean, cross_entropy=cross_entropy)
    fns[which] = (LEFT_EDGES_AS_CENTERS if which == "mean" else PROBS_FOR_LOG_PROBS)[fns[which].__name__]
    with pytest.raises(AssertionError):
        check_mean_and_cross_entropy(fns["mean"], fns["cross_entropy"])


# --- the learner -----------------------------------------------------------------------------------------------------


def hl_config(**kw):
    # A support of 11 bins over [-1.5, 2.5], so targets fall in several bins and the clip at 2.5 is reached by none
    # of the hand batch's; gamma 0.9 against the batch's gamma^k discounts.
    base = dict(head="hl_gauss", hl_gauss_bins=11, hl_gauss_min=-1.5, hl_gauss_max=2.5, gamma=0.9)
    return preset("tiny", **{**base, "target_update_every_updates": 1000, **kw})


def reference_terms(c, params, target_params, batch):
    """(per-item loss [B], target [B], Q of the action taken [B], online and target Q(s') [B, A]) in float64, from
    the network's logits and the loop references."""
    net = make_network(c.architecture, N_ACTIONS, c.conv_impl, dueling=c.dueling, num_atoms=c.hl_gauss_bins)
    apply = jax.jit(net.apply)
    support = (c.hl_gauss_min, c.hl_gauss_max)
    logits = np.asarray(apply(params, batch.obs_tm1), np.float64)  # [B, A, K]
    online_t = np_mean(np.asarray(apply(params, batch.obs_t), np.float64), *support)  # [B, A]
    target_t = np_mean(np.asarray(apply(target_params, batch.obs_t), np.float64), *support)
    b = jax.device_get(batch)
    select = target_t if c.target == "max" else online_t
    a_star = select.argmax(-1)
    y = b.reward_t + b.discount_t * (1.0 - b.done_t) * target_t[np.arange(len(a_star)), a_star]
    taken_logits = logits[np.arange(len(b.action_tm1)), b.action_tm1]  # [B, K]
    sigma = c.hl_gauss_sigma_ratio * (c.hl_gauss_max - c.hl_gauss_min) / c.hl_gauss_bins
    probs = np.stack([np_target_probs(float(v), *support, c.hl_gauss_bins, sigma) for v in y])
    return np_cross_entropy(taken_logits, probs), y, np_mean(taken_logits, *support), online_t, target_t


@pytest.mark.parametrize("target", ["double", "max"])
def test_an_update_matches_the_loop_reference_under_jit(target):
    """The loss is the masked mean of each item's cross-entropy against the histogram of the rule's target, the
    rule read over the histograms' means (double: the online net selects, the target net's mean at that action;
    max: the target net both), bootstrapped with the batch's gamma^k; gradients reach only the online net.
    Catches: online and target nets swapped in the double target; Huber read for the cross-entropy; the first
    action's logits gathered instead of the action taken's (benchmarks/mutation_check.py, the hl_gauss rows)."""
    c = hl_config(target=target)
    learner = make_learner(c, N_ACTIONS)
    state = two_nets(learner, seed=1)  # seed 0's two nets pick the same action at every bootstrapped item
    batch = hand_batch(c)
    per_item, y, taken, online_t, target_t = reference_terms(c, state.params, state.target_params, batch)
    live = np.asarray(batch.mask) > 0
    bootstrapped = live & (np.asarray(batch.done_t) == 0)
    assert (online_t.argmax(-1) != target_t.argmax(-1))[bootstrapped].any()

    new, metrics = jax.jit(learner.update)(state, batch)
    assert set(metrics) == {"loss", "td_abs", "q_taken", "target", "grad_norm", "lr"}
    np.testing.assert_allclose(float(metrics["loss"]), per_item[live].mean(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["target"]), y[live].mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(metrics["q_taken"]), taken[live].mean(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(metrics["td_abs"]), np.abs(y - taken)[live].mean(), rtol=1e-4)
    chex.assert_trees_all_equal(new.target_params, state.target_params)
    assert any(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new.params, state.params)))


def test_q_values_and_acting_read_the_histograms_mean():
    c = hl_config()
    learner = make_learner(c, N_ACTIONS)
    params = two_nets(learner).params
    obs = obs_batch(c, 4, batch=32)
    net = make_network(c.architecture, N_ACTIONS, num_atoms=c.hl_gauss_bins)
    means = np_mean(np.asarray(jax.jit(net.apply)(params, obs), np.float64), c.hl_gauss_min, c.hl_gauss_max)
    q = np.asarray(jax.jit(learner.q_values)(params, obs))
    assert q.shape == (32, N_ACTIONS)
    np.testing.assert_allclose(q, means, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(jax.jit(learner.act)(params, obs, jax.random.PRNGKey(0), 0.0), means.argmax(-1))


@pytest.mark.parametrize("switches", COMPOSING.values(), ids=COMPOSING.keys())
def test_the_head_composes_with_the_other_switches_in_learn(switches):
    """K = 4 sampled updates per call under jit with each combination: finite metrics, every update counted."""
    check_learns_with(
        hl_config(num_envs=4, env_steps_per_update=1, replay_capacity=400, warmup_env_steps=16, **switches)
    )


# --- the config ------------------------------------------------------------------------------------------------------


def test_the_head_is_off_in_every_preset_and_its_flags_parse():
    assert all(preset(name).head == "scalar" for name in PRESET_NAMES)
    flags = ["--head", "hl_gauss", "--hl-gauss-bins", "21", "--hl-gauss-min", "-2", "--hl-gauss-max", "2"]
    c, _ = train.parse(["--preset", "tiny", *flags, "--hl-gauss-sigma-ratio", "0.5"])
    assert (c.head, c.hl_gauss_bins, c.hl_gauss_min, c.hl_gauss_max, c.hl_gauss_sigma_ratio) == (
        "hl_gauss",
        21,
        -2.0,
        2.0,
        0.5,
    )
    default = preset("fast")
    assert (default.hl_gauss_bins, default.hl_gauss_min, default.hl_gauss_max) == (51, -10.0, 10.0)  # C51's support
    assert default.hl_gauss_sigma_ratio == 0.75  # Farebrother et al.'s


@pytest.mark.parametrize(
    "fields,message",
    [
        (dict(head="hl_gauss", target="munchausen"), "invalid target='munchausen': must be 'double' or 'max' with"),
        (dict(head="hl_gauss", hl_gauss_bins=0), "invalid hl_gauss_bins=0: must be > 0"),
        (dict(hl_gauss_min=1.0, hl_gauss_max=1.0), "invalid hl_gauss_max=1.0: must be finite and above hl_gauss_min"),
        (dict(hl_gauss_max=float("inf")), "invalid hl_gauss_max=inf: must be finite and above hl_gauss_min"),
        (dict(hl_gauss_sigma_ratio=0.0), "invalid hl_gauss_sigma_ratio=0.0: must be a finite number > 0"),
    ],
)
def test_what_does_not_compose_is_refused_in_one_line(fields, message):
    with pytest.raises(ConfigError) as raised:
        preset("tiny", **fields)
    assert str(raised.value).startswith(message) and "\n" not in str(raised.value)


# --- through the CLI -------------------------------------------------------------------------------------------------


def test_a_tiny_histogram_run_trains_checkpoints_and_evaluates(tmp_path):
    """`train.py --head hl_gauss` on real Pong: finite losses logged, and its checkpoint loads as a histogram
    learner whose output layer is 6 actions x K bins wide and which plays an evaluation episode."""
    run_dir = tmp_path / "hl"
    train_tiny(run_dir, "--head", "hl_gauss", "--hl-gauss-bins", "9")
    losses = [r["loss"] for r in read_metrics(run_dir) if r["kind"] == "train" and "loss" in r]
    assert losses and np.isfinite(losses).all()
    c, params, _ = load_agent(run_dir)
    assert (c.head, c.hl_gauss_bins) == ("hl_gauss", 9)
    assert params["params"]["q"]["kernel"].shape[-1] == 6 * 9  # Pong's 6 actions x 9 bins
    result = evaluate(c, params, episodes=1, eps=0.05, seed=0, value_estimates=True)
    assert result["episodes"] == 1 and np.isfinite([result["mean"], result["q_taken_mean"]]).all()
