"""BBF's receding horizon (jax_ddqn/horizon.py): the schedule against BBF's formula in numpy, its restart at every
reset, and the learner sampling each update's windows at that update's n-step and gamma.

The replay's side (a traced horizon ends windows as that n_step would) is in test_nstep.py.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from jax_ddqn import horizon, make_learner, preset, replay

N_ACTIONS = 6


def bbf_schedule(step, period, initial, final, reverse=False):
    """BBF's exponential_decay_scheduler (spr_agent.py; no warm-up) in float64: log-spaced from initial to final,
    of 1 - value when reversed (gamma)."""
    if reverse:
        initial, final = 1 - initial, 1 - final
    bonus = np.clip((period - step) / period, 0.0, 1.0)
    value = np.exp(bonus * (np.log(initial) - np.log(final)) + np.log(final))
    return 1 - value if reverse else value


def bbf_n_step(step, period, n_from, n_to):
    """BBF's update_horizon_scheduler before its rounding: the schedule of n / n_from, from 1 to n_to / n_from, times
    n_from."""
    return bbf_schedule(step, period, 1.0, n_to / n_from) * n_from


@settings(max_examples=60, deadline=None)
@given(
    step=st.integers(0, 30_000),
    period=st.integers(1, 20_000),
    n_from=st.integers(1, 20),
    n_drop=st.integers(0, 19),
    gamma_to=st.floats(0.9, 0.9999),
    gamma_gap=st.floats(0.0, 0.09),
)
def test_annealed_is_bbfs_schedule(step, period, n_from, n_drop, gamma_to, gamma_gap):
    """Catches: a linear anneal instead of a log-spaced one; gamma log-spaced itself rather than 1 - gamma; n cut
    down (floor) instead of rounded; the anneal's direction reversed."""
    n_to = max(1, n_from - n_drop)
    gamma_from = gamma_to - gamma_gap
    unrounded = bbf_n_step(step, period, n_from, n_to)
    assume(abs(unrounded - np.floor(unrounded) - 0.5) > 1e-3)  # float32 and float64 may round a tie apart
    got = horizon.annealed(jnp.int32(step), period, n_from, n_to, gamma_from, gamma_to)
    assert got.n_step.dtype == jnp.int32 and got.gamma.dtype == jnp.float32
    assert int(got.n_step) == int(np.round(unrounded))
    np.testing.assert_allclose(float(got.gamma), bbf_schedule(step, period, gamma_from, gamma_to, True), atol=2e-6)


def test_bbfs_anneal_ends_where_it_says_and_passes_through_its_midpoint():
    """BBF.gin's 10 -> 3 and 0.97 -> 0.997 over 10k updates, at its ends and half way (by hand: 10 * 0.3 ** 0.5 =
    5.48 -> 5; 1 - 0.03 * 0.1 ** 0.5 = 0.99051)."""
    at = lambda u: horizon.annealed(jnp.int32(u), 10_000, 10, 3, 0.97, 0.997)  # noqa: E731
    assert (int(at(0).n_step), float(at(0).gamma)) == (10, pytest.approx(0.97))
    assert (int(at(5_000).n_step), float(at(5_000).gamma)) == (5, pytest.approx(0.990513, abs=1e-6))
    for u in (10_000, 10_001, 50_000):
        assert (int(at(u).n_step), float(at(u).gamma)) == (3, pytest.approx(0.997))


def test_the_anneal_restarts_at_every_reset_and_runs_once_without_resets():
    """Catches: the anneal counted from the first update only when resets are on (BBF restarts it at each)."""
    c = preset("tiny", n_step=3, gamma=0.99, anneal_horizon_updates=100, anneal_n_step_from=10, reset_every_updates=500)
    at = lambda cfg, u: tuple(float(x) for x in horizon.horizon_at(cfg, jnp.int32(u)))  # noqa: E731
    assert at(c, 500) == at(c, 0) == (10.0, pytest.approx(0.97))
    assert at(c, 550) == at(c, 50) and at(c, 550) != at(c, 499)
    assert at(c, 499) == at(c, 600) == (3.0, pytest.approx(0.99))
    once = dataclasses.replace(c, reset_every_updates=0)
    assert at(once, 0) == at(c, 0) and at(once, 500) == at(once, 100) == (3.0, pytest.approx(0.99))


def long_episode_buffer(c, rows=30, seed=0):
    """A buffer of one long episode per lane with rewards in {-1, 0, 1}: windows of any n up to 10 differ."""
    rng = np.random.default_rng(seed)
    buffer = replay.init(c.replay_capacity, c.num_envs, c.obs_shape[1:], c.frame_stack, prioritized=c.per_alpha > 0)
    for i in range(rows):
        buffer = replay.add(
            buffer,
            replay.StepRow(
                jnp.asarray(rng.integers(0, 256, (c.num_envs,) + c.obs_shape[1:], dtype=np.uint8)),
                jnp.asarray(rng.integers(0, N_ACTIONS, c.num_envs), jnp.int32),
                jnp.asarray(rng.choice([-1.0, 0.0, 1.0], c.num_envs), jnp.float32),
                jnp.zeros(c.num_envs, bool),
                jnp.ones(c.num_envs, bool),
                jnp.asarray([i == 0] * c.num_envs),
            ),
            frame_stack=c.frame_stack,
        )
    return buffer


# Each horizon costs a compile, so prioritized replay is held to one update only: 7 steps where the fixed learner's
# default would take 2.
@pytest.mark.parametrize("per_alpha,updates,horizons", [(0.0, (0, 1, 4, 6), {10, 7, 2}), (0.6, (1,), {7})])
def test_each_update_samples_at_its_own_horizon(per_alpha, updates, horizons):
    """An update at update count u, annealing, is the same update without annealing at n_step and gamma fixed to
    the horizon at u (uniform and prioritized replay alike). Catches: the horizon ignored by either sampler; the
    config's gamma bootstrapped instead of the annealed one; the horizon of another update than the one sampled."""
    small = dict(replay_capacity=400, warmup_env_steps=16, batch_size=16, env_steps_per_update=1, per_alpha=per_alpha)
    anneal = dict(anneal_horizon_updates=4, anneal_n_step_from=10, reset_every_updates=6)
    c = preset("tiny", **small, n_step=2, gamma=0.99, **anneal)
    learner = make_learner(c, N_ACTIONS)
    annealing = jax.jit(learner.sample_and_update)
    buffer = long_episode_buffer(c)
    start = learner.init(jax.random.PRNGKey(0))
    fixed = {}  # (n, gamma) -> the jitted update of a learner with them fixed: one compile each
    seen = set()
    for u in updates:  # not 5: that update would reset, which the fixed learner does not
        now = horizon.horizon_at(c, jnp.int32(u))
        key = (int(now.n_step), float(now.gamma))
        if key not in fixed:
            fixed[key] = jax.jit(
                make_learner(preset("tiny", **small, n_step=key[0], gamma=key[1]), N_ACTIONS).sample_and_update
            )
        state = start._replace(update_count=jnp.int32(u))
        got, _, metrics = annealing(state, buffer)
        want, _, fixed_metrics = fixed[key](state, buffer)
        assert "horizon_n_step" not in fixed_metrics and "horizon_gamma" not in fixed_metrics  # off: not logged
        for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(want.params)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=f"update {u}")
        assert float(metrics["horizon_n_step"]) == int(now.n_step) and float(metrics["horizon_gamma"]) == float(
            now.gamma
        )
        seen.add(int(now.n_step))
    assert seen == horizons  # by hand, round(10 * 0.2 ** (u / 4)): u = 0 and 6 (a reset's restart), 1, 4


def test_the_horizon_is_off_by_default():
    assert preset("ddqn").anneal_horizon_updates == 0 and preset("fast").anneal_horizon_updates == 0
