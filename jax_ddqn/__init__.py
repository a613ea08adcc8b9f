"""jax-ddqn: a pure-JAX, vectorised Double DQN for Atari."""

from jax_ddqn.config import Config, ConfigError, preset
from jax_ddqn.learner import (
    LearnerState,
    double_q_targets,
    double_quantile_targets,
    make_learner,
    max_q_targets,
    max_quantile_targets,
    munchausen_targets,
    quantile_huber_loss,
)

__all__ = [
    "Config",
    "ConfigError",
    "LearnerState",
    "double_q_targets",
    "double_quantile_targets",
    "make_learner",
    "max_q_targets",
    "max_quantile_targets",
    "munchausen_targets",
    "preset",
    "quantile_huber_loss",
]
