"""BBF's receding horizon (Schwarzer et al. 2023): after each reset, a long n-step and a short discount that anneal
back to the config's, so the freshly reset net first learns from far-reaching, near-sighted targets.

Over the `anneal_horizon_updates` updates after the first update and after every reset, n falls from
`anneal_n_step_from` to `n_step` and gamma rises from `anneal_gamma_from` to `gamma`, both log-spaced: n by its
ratio, gamma by the ratio of 1 - gamma. This is BBF's `exponential_decay_scheduler` (spr_agent.py), n rounded to
the nearest integer (half to even, as numpy's round), with BBF.gin's 10 -> 3 and 0.97 -> 0.997 over 10k updates.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jax_ddqn.config import Config


class Horizon(NamedTuple):
    n_step: jax.Array  # [] int32: the steps a sampled window sums at most
    gamma: jax.Array  # [] float32: its discount per step


def annealed(
    updates_since_reset: jax.Array, period: int, n_from: int, n_to: int, gamma_from: float, gamma_to: float
) -> Horizon:
    """The horizon `updates_since_reset` updates into a `period`-update anneal; `n_to`, `gamma_to` from its end on."""
    progress = jnp.minimum(updates_since_reset.astype(jnp.float32) / period, 1.0)
    n_step = jnp.round(n_from * (n_to / n_from) ** progress).astype(jnp.int32)
    gamma = 1.0 - (1.0 - gamma_from) * ((1.0 - gamma_to) / (1.0 - gamma_from)) ** progress
    return Horizon(n_step, gamma.astype(jnp.float32))


def horizon_at(c: Config, update_count: jax.Array) -> Horizon:
    """The horizon of the update after `update_count` updates: the anneal restarts with every reset."""
    since = update_count % c.reset_every_updates if c.reset_every_updates else update_count
    return annealed(since, c.anneal_horizon_updates, c.anneal_n_step_from, c.n_step, c.anneal_gamma_from, c.gamma)
