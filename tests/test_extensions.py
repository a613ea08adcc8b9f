"""The extension switches (target rule, n-step bootstrap, dueling head, noisy layers): the math against numpy,
their wiring into the learner, and validation. Each docstring names the wrong version the test was run against.

Replay's n-step windows are tested in tests/test_nstep.py, the sum tree in tests/test_prioritized.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jax_ddqn import ConfigError, double_q_targets, make_learner, max_q_targets, munchausen_targets, preset, replay
from jax_ddqn.networks import NoisyDense, dueling_q, make_network

N_ACTIONS = 4


@settings(max_examples=40, deadline=None)
@given(data=st.data(), batch=st.integers(1, 12), actions=st.integers(1, 6), gamma=st.floats(0.0, 1.0))
def test_max_q_targets_match_numpy(data, batch, actions, gamma):
    floats = st.floats(-50, 50, width=32)
    rewards = data.draw(hnp.arrays(np.float32, batch, elements=floats))
    dones = data.draw(hnp.arrays(np.bool_, batch))
    q_target = data.draw(hnp.arrays(np.float32, (batch, actions), elements=floats))
    y = max_q_targets(rewards=rewards, dones=dones, q_next_target=q_target, gamma=gamma)
    expected = rewards.astype(np.float64) + gamma * (1 - dones) * q_target.max(axis=1)
    np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-3)
    assert y.dtype == jnp.float32 and y.shape == (batch,)


def numpy_munchausen(rewards, dones, actions, q_target_tm1, q_next_target, gamma, alpha, tau):
    """The M-DQN target as the paper writes it (Vieillard et al. 2020, eq. 8), in float64: pi = softmax(q / tau),
    the bonus alpha * clip(tau ln pi(a|s), -1, 0), the bootstrap sum_a' pi(a'|s') (q(s', a') - tau ln pi(a'|s'))."""

    def log_softmax(q):
        z = q / tau - (q / tau).max(axis=1, keepdims=True)
        return z - np.log(np.exp(z).sum(axis=1, keepdims=True))

    q_tm1, q_next = q_target_tm1.astype(np.float64), q_next_target.astype(np.float64)
    bonus = np.clip(tau * log_softmax(q_tm1)[np.arange(len(actions)), actions], -1.0, 0.0)
    log_pi_next = log_softmax(q_next)
    soft_value = (np.exp(log_pi_next) * (q_next - tau * log_pi_next)).sum(axis=1)
    return rewards.astype(np.float64) + alpha * bonus + gamma * (1 - dones) * soft_value


@settings(max_examples=40, deadline=None)
@given(
    data=st.data(),
    batch=st.integers(1, 12),
    actions=st.integers(1, 6),
    gamma=st.floats(0.0, 1.0),
    alpha=st.floats(0.0, 1.0),
    tau=st.floats(0.01, 10.0),
)
def test_munchausen_targets_match_the_papers_formula(data, batch, actions, gamma, alpha, tau):
    """Catches: the bonus unclipped or clipped at 0 from below; the bonus from Q at s' or of the greedy action;
    the soft value as max_a' Q (no entropy term); tau missing from log pi or from the logsumexp."""
    floats = st.floats(-5, 5, width=32)
    rewards = data.draw(hnp.arrays(np.float32, batch, elements=floats))
    dones = data.draw(hnp.arrays(np.bool_, batch))
    taken = data.draw(hnp.arrays(np.int32, batch, elements=st.integers(0, actions - 1)))
    q_tm1 = data.draw(hnp.arrays(np.float32, (batch, actions), elements=floats))
    q_next = data.draw(hnp.arrays(np.float32, (batch, actions), elements=floats))
    y = munchausen_targets(rewards, dones, taken, q_tm1, q_next, gamma, alpha, tau)
    expected = numpy_munchausen(rewards, dones, taken, q_tm1, q_next, gamma, alpha, tau)
    np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-4)
    assert y.dtype == jnp.float32 and y.shape == (batch,)


def test_munchausen_by_hand_and_its_limit_is_the_max_target():
    """A hand computation: two actions with equal Q at s, so pi(a|s) = 1/2 and the bonus is alpha * tau * ln(1/2)
    (above the clip); at s' Q = (0, ln 3 * tau), so tau logsumexp = tau ln 4. And as tau -> 0 with alpha = 0 the
    soft value becomes the max: the target is plain DQN's."""
    tau, alpha, gamma = 0.5, 0.9, 0.5
    q_tm1 = np.array([[2.0, 2.0]], np.float32)
    q_next = np.array([[0.0, np.log(3.0) * tau]], np.float32)
    r, d, a = np.array([1.0], np.float32), np.array([0.0], np.float32), np.array([1], np.int32)
    y = munchausen_targets(r, d, a, q_tm1, q_next, gamma=gamma, alpha=alpha, tau=tau)
    np.testing.assert_allclose(y, [1.0 + alpha * tau * np.log(0.5) + gamma * tau * np.log(4.0)], rtol=1e-6)
    q_next = np.array([[1.0, 3.0, -2.0]], np.float32)
    y = munchausen_targets(r, d, a, np.zeros((1, 3), np.float32), q_next, gamma=gamma, alpha=0.0, tau=1e-3)
    np.testing.assert_allclose(y, max_q_targets(rewards=r, dones=d, q_next_target=q_next, gamma=gamma), atol=1e-5)
    clipped = munchausen_targets(
        r,
        d,
        np.array([0], np.int32),
        np.array([[0.0, 9.0]], np.float32),
        q_next[:, :2],
        gamma=0.0,
        alpha=alpha,
        tau=1.0,
    )
    np.testing.assert_allclose(clipped, [1.0 - alpha], rtol=1e-6)  # tau ln pi = -9.0001 is clipped at -1


def obs_batch(c, seed, batch=16):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.integers(0, 256, (batch,) + c.obs_shape, dtype=np.uint8))


def batch_with_discounts(c, seed=0, batch=16):
    """A hand-made n-step-like batch: discount_t is gamma^k for a k that varies per item."""
    rng = np.random.default_rng(seed)
    k = rng.integers(1, 4, batch)
    return replay.Batch(
        obs_tm1=obs_batch(c, seed, batch),
        action_tm1=jnp.asarray(rng.integers(0, N_ACTIONS, batch), jnp.int32),
        reward_t=jnp.asarray(rng.choice([-1.0, 0.0, 1.0], batch), jnp.float32),
        done_t=jnp.asarray(rng.random(batch) < 0.2, jnp.float32),
        discount_t=jnp.asarray(c.gamma**k, jnp.float32),
        obs_t=obs_batch(c, seed + 1, batch),
        mask=jnp.ones(batch, jnp.float32),
    )


@pytest.mark.parametrize("target", ["double", "max", "munchausen"])
def test_learner_target_follows_the_rule_and_the_batch_discount(target):
    """Catches: target=max still computing the double-Q target (or the reverse); the learner bootstrapping with
    the config's gamma instead of the batch's gamma^k (an n-step batch then over-discounts nothing); Munchausen's
    log-policy taken from the online net, or at s' instead of s; its alpha or tau not the config's."""
    c = preset("tiny", target=target, gamma=0.9, munchausen_alpha=0.7, munchausen_tau=0.2)
    learner = make_learner(c, N_ACTIONS)
    state = learner.init(jax.random.PRNGKey(0))
    state = state._replace(target_params=learner.init(jax.random.PRNGKey(7)).params)
    batch = batch_with_discounts(c)
    q_online = np.asarray(learner.q_values(state.params, batch.obs_t), np.float64)
    q_target = np.asarray(learner.q_values(state.target_params, batch.obs_t), np.float64)
    picked = q_target[np.arange(len(q_target)), q_online.argmax(1)] if target == "double" else q_target.max(1)
    assert (q_online.argmax(1) != q_target.argmax(1)).any()  # the two rules really differ on this batch
    reward, discount, done = (np.asarray(x, np.float64) for x in (batch.reward_t, batch.discount_t, batch.done_t))
    expected = reward + discount * (1 - done) * picked
    if target == "munchausen":
        q_target_tm1 = np.asarray(learner.q_values(state.target_params, batch.obs_tm1), np.float64)
        args = np.asarray(batch.action_tm1), q_target_tm1, q_target, discount, 0.7, 0.2
        expected = numpy_munchausen(reward, done, *args)
    _, metrics = learner.update(state, batch)
    np.testing.assert_allclose(float(metrics["target"]), expected.mean(), rtol=1e-5, atol=1e-6)


def test_dueling_combines_value_and_mean_centred_advantage():
    """Catches: Q = V + A (no centring); centring on max_a A instead of the mean; the value stream dropped."""
    rng = np.random.default_rng(0)
    value, advantage = rng.normal(size=(5, 1)).astype(np.float32), (rng.normal(size=(5, 3)) + 2.0).astype(np.float32)
    q = np.asarray(dueling_q(jnp.asarray(value), jnp.asarray(advantage)))
    np.testing.assert_allclose(q, value + advantage - advantage.mean(axis=1, keepdims=True), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(q.mean(axis=1, keepdims=True), value, rtol=1e-5, atol=1e-6)  # V identified


@pytest.mark.parametrize("architecture", ["tiny", "a3c42"])
def test_dueling_network_has_two_streams_and_its_q_is_their_combination(architecture):
    c = preset("tiny", architecture=architecture, dueling=True)
    net = make_network(c.architecture, N_ACTIONS, dueling=True)
    obs = obs_batch(c, 0, 3)
    params = net.init(jax.random.PRNGKey(0), obs)
    names = set(params["params"])
    assert {"value_hidden", "value", "advantage_hidden", "advantage"} <= names and "q" not in names
    assert params["params"]["value"]["kernel"].shape[-1] == 1
    assert params["params"]["advantage"]["kernel"].shape[-1] == N_ACTIONS
    q = net.apply(params, obs)
    assert q.shape == (3, N_ACTIONS) and q.dtype == jnp.float32


def noisy_layer_weights(layer, params, fan_in, key):
    """The effective weights and bias a NoisyDense applies, read back through identity inputs."""
    eye = jnp.eye(fan_in, dtype=jnp.float32)
    zero = jnp.zeros((1, fan_in), jnp.float32)
    bias = np.asarray(layer.apply(params, zero, key))[0]
    return np.asarray(layer.apply(params, eye, key)) - bias, bias


def test_noisy_dense_is_factorised_and_mean_without_a_key():
    """Catches: independent (unfactorised) noise per weight; noise missing from the bias; f(x) = x instead of
    sign(x) sqrt|x| (the bias noise must equal the output factor); sigma not initialised to sigma0 / sqrt(fan_in);
    a key=None call that still adds noise."""
    fan_in, features = 6, 5
    layer = NoisyDense(features, sigma0=0.5)
    params = layer.init(jax.random.PRNGKey(0), jnp.zeros((1, fan_in)), None)["params"]
    np.testing.assert_allclose(params["sigma_kernel"], 0.5 / np.sqrt(fan_in), rtol=1e-6)
    np.testing.assert_allclose(params["sigma_bias"], 0.5 / np.sqrt(fan_in), rtol=1e-6)
    bound = 1 / np.sqrt(fan_in)
    assert np.abs(params["mu_kernel"]).max() <= bound and np.abs(params["mu_bias"]).max() <= bound
    variables = {"params": params}
    w_mean, b_mean = noisy_layer_weights(layer, variables, fan_in, None)
    np.testing.assert_allclose(w_mean, params["mu_kernel"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(b_mean, params["mu_bias"], rtol=1e-5, atol=1e-6)
    w, b = noisy_layer_weights(layer, variables, fan_in, jax.random.PRNGKey(3))
    noise_w = (w - np.asarray(params["mu_kernel"])) / np.asarray(params["sigma_kernel"])  # f(e_in) f(e_out)^T
    noise_b = (b - np.asarray(params["mu_bias"])) / np.asarray(params["sigma_bias"])  # f(e_out)
    assert np.abs(noise_b).min() > 0
    f_in = noise_w / noise_b[None, :]  # every column gives the same f(e_in) if the noise is factorised
    np.testing.assert_allclose(f_in, np.repeat(f_in[:, :1], features, axis=1), rtol=1e-3, atol=1e-4)
    # f(e) = sign(e) sqrt|e| of standard normals: |f|^2 = |e| has mean sqrt(2/pi) ~ 0.80; an f(e) = e has |f|^2
    # mean 1 and, more tellingly, far more mass near 0: check the law on many draws of the output factor.
    draws = np.concatenate(
        [noisy_layer_weights(layer, variables, fan_in, jax.random.PRNGKey(s))[1] for s in range(40)]
    ) - np.tile(np.asarray(params["mu_bias"]), 40)
    e = np.abs(draws / np.asarray(params["sigma_bias"][0])) ** 2  # |e|, half-normal if f is right
    np.testing.assert_allclose(e.mean(), np.sqrt(2 / np.pi), rtol=0.15)


def test_noisy_learner_draws_fresh_noise_per_update_and_per_acting_step():
    """Catches: one fixed noise key (the same noise every update); the learner's rng not advanced by an update;
    acting with the mean network (no exploration from noise); evaluation Q-values that are noisy."""
    c = preset("tiny", noisy=True, eps_start=0.0, eps_end=0.0)
    learner = make_learner(c, N_ACTIONS)
    state = learner.init(jax.random.PRNGKey(0))
    obs = obs_batch(c, 0, 32)
    np.testing.assert_array_equal(learner.q_values(state.params, obs), learner.q_values(state.params, obs))
    acts = {tuple(np.asarray(learner.act(state.params, obs, jax.random.PRNGKey(s), 0.0))) for s in range(6)}
    assert len(acts) > 1  # at eps 0, only the weight noise can change the greedy actions
    update = jax.jit(learner.update)
    batch = batch_with_discounts(c)
    after_one, m1 = update(state, batch)
    assert not np.array_equal(after_one.rng, state.rng)
    _, m2 = update(
        after_one._replace(params=state.params, opt_state=state.opt_state, update_count=state.update_count), batch
    )
    assert float(m1["loss"]) != float(m2["loss"])  # same params and batch, new noise: another loss


def test_with_switches_off_the_rng_is_left_for_sampling():
    """Catches: the noisy-net key split running when noisy is off (it would move every default run's samples)."""
    c = preset("tiny")
    learner = make_learner(c, N_ACTIONS)
    state = learner.init(jax.random.PRNGKey(0))
    after, _ = learner.update(state, batch_with_discounts(c))
    np.testing.assert_array_equal(after.rng, state.rng)


@pytest.mark.parametrize(
    "overrides,message",
    [
        (dict(target="triple"), "invalid target='triple': must be one of ('double', 'max', 'munchausen')"),
        (dict(munchausen_alpha=1.5), "invalid munchausen_alpha=1.5: must be in [0, 1]"),
        (dict(munchausen_tau=0.0), "invalid munchausen_tau=0.0: must be a finite number > 0"),
        (dict(munchausen_tau=float("nan")), "invalid munchausen_tau=nan"),
        (dict(n_step=0), "invalid n_step=0: must be > 0"),
        (
            dict(n_step=7, replay_capacity=40, num_envs=4, warmup_env_steps=40, batch_size=8),
            "must leave each of the 4 lanes at least frame_stack+n_step+1=12 slots",
        ),
        (dict(noisy_sigma0=0.0), "invalid noisy_sigma0=0.0"),
        (dict(per_alpha=-0.5), "invalid per_alpha=-0.5"),
        (dict(per_beta_start=1.5), "invalid per_beta_start=1.5: must be in [0, 1]"),
        (dict(per_eps=0.0), "invalid per_eps=0.0"),
        (dict(updates_per_env_step=0), "invalid updates_per_env_step=0: must be > 0"),
        (
            dict(updates_per_env_step=2, env_steps_per_update=2),
            "invalid updates_per_env_step=2: must be 1 when env_steps_per_update=2 > 1",
        ),
        (dict(reset_every_updates=-1), "invalid reset_every_updates=-1: must be >= 0"),
        (dict(reset_shrink=1.5), "invalid reset_shrink=1.5: must be in [0, 1]"),
        (dict(reset_shrink=float("nan")), "invalid reset_shrink=nan: must be in [0, 1]"),
        (
            dict(reset_every_updates=1000, lr_decay_factor=0.5),
            "invalid reset_every_updates=1000: must be 0 with lr_decay_factor=0.5",
        ),
        (dict(anneal_horizon_updates=-1), "invalid anneal_horizon_updates=-1: must be >= 0"),
        (
            dict(anneal_horizon_updates=100, n_step=3, anneal_n_step_from=2),
            "invalid anneal_n_step_from=2: must be >= n_step=3",
        ),
        (
            dict(anneal_horizon_updates=100, gamma=0.99, anneal_gamma_from=0.995),
            "invalid anneal_gamma_from=0.995: must be in (0, gamma=0.99]",
        ),
        (
            dict(anneal_horizon_updates=100, anneal_gamma_from=0.0),
            "invalid anneal_gamma_from=0.0: must be in (0, gamma",
        ),
        (dict(anneal_horizon_updates=100, gamma=1.0), "invalid gamma=1.0: must be < 1 with anneal_horizon_updates"),
        (
            dict(
                anneal_horizon_updates=100,
                anneal_n_step_from=7,
                replay_capacity=40,
                num_envs=4,
                warmup_env_steps=40,
                batch_size=8,
            ),
            "must leave each of the 4 lanes at least frame_stack+n_step+1=12 slots",
        ),
        (dict(policy_average_tau=1.0, eval_policy="averaged"), "invalid policy_average_tau=1.0: must be in [0, 1)"),
        (dict(policy_average_tau=-0.1), "invalid policy_average_tau=-0.1: must be in [0, 1)"),
        (dict(policy_average_tau=0.01), "invalid policy_average_tau=0.01: must be 0 unless the average is played"),
        (
            dict(policy_average_tau=0.01, second_eval_policy="averaged"),
            "must be 0 unless the average is played",
        ),
        (dict(act_policy="averaged"), "invalid act_policy='averaged': can be averaged only with policy_average_tau"),
        (dict(act_policy="target"), "invalid act_policy='target': must be one of ('online', 'averaged')"),
        (dict(eval_policy="averaged"), "invalid eval_policy='averaged': can be averaged only with policy_average_tau"),
        (dict(eval_policy="ema"), "invalid eval_policy='ema': must be one of ('online', 'averaged')"),
        (
            dict(second_eval_eps=0.01, second_eval_policy="averaged"),
            "invalid second_eval_policy='averaged': can be averaged only with policy_average_tau > 0",
        ),
    ],
)
def test_bad_extension_settings_fail_naming_the_field(overrides, message):
    with pytest.raises(ConfigError) as info:
        preset("tiny", **overrides)
    assert message in str(info.value)


def test_double_and_max_differ_where_the_nets_disagree():
    q_online = np.array([[5.0, 1.0, 0.0]], np.float32)
    q_target = np.array([[1.0, 3.0, 9.0]], np.float32)
    r, d = np.array([1.0], np.float32), np.array([0.0], np.float32)
    np.testing.assert_allclose(max_q_targets(rewards=r, dones=d, q_next_target=q_target, gamma=0.5), [5.5])
    np.testing.assert_allclose(
        double_q_targets(rewards=r, dones=d, q_next_online=q_online, q_next_target=q_target, gamma=0.5), [1.5]
    )
