"""The host loop (`--loop host`): one env step per call, the envs stepped by ale-py's AtariVectorEnv from Python.

The step is jax_ddqn/stepping.py's, written as plain Python: act and add to replay in one jitted dispatch, learn
when due (a plain `if`), step the envs. Acting and learning are dispatched asynchronously and the env step waits
only for the actions, so the envs run while XLA runs the updates. tests/test_compiled_loop.py keeps it equal to the
compiled loop's chunk (`stepping.chunk_step`): same seed, same episodes, replay and learner.
"""

from __future__ import annotations

from functools import partial

import jax
import numpy as np
from ale_py.vector_env import AtariVectorEnv

from jax_ddqn import replay
from jax_ddqn.config import Config
from jax_ddqn.envs import LaneState, advance_lanes, crop_frames, initial_lanes
from jax_ddqn.learner import Learner, policy_params
from jax_ddqn.run_dir import RunStart
from jax_ddqn.stepping import RunState, Stepped, act, plan_steps, zero_row


def act_and_add(learner: Learner, frame_stack: int, params, buffer, obs, row, key, iteration, eps, add: bool):
    """Acting and the replay add as one dispatch, whose per-call overhead is a large share of an env step (raw
    AtariVectorEnv's time per step is on docs/benchmarks.md, the env-layer rows); `add` is false only on a
    segment's first step, which has no previous row."""
    actions = act(learner, params, obs, key, iteration, eps)
    return actions, replay.add(buffer, row, frame_stack=frame_stack) if add else buffer


class HostSteps:
    """One env step of the run per `advance` call (one run: `--loop host` takes no seeds)."""

    def __init__(self, c: Config, env: AtariVectorEnv, learner: Learner, rows_in_buffer: int):
        self.config, self.env = c, env
        self.act_and_add = jax.jit(partial(act_and_add, learner, c.frame_stack), static_argnums=7, donate_argnums=1)
        # Donated: learn returns the buffer (its sum tree updated under PER), and an undonated jit copies it.
        self.learn = jax.jit(learner.learn, donate_argnums=1)
        self.rows_in_buffer = rows_in_buffer  # host mirror of buffer.size: the hot loop never waits on it
        self.first = True

    def start(self, start: RunStart, metrics: dict) -> RunState:
        obs, info = self.env.reset(seed=start.env_seed)
        lanes = initial_lanes(np, np.ascontiguousarray(crop_frames(self.config, obs)), info["lives"])
        return RunState(start.learner, start.replay, lanes, zero_row(lanes), metrics, start.act_key)

    def advance(self, states: list[RunState], iteration: int, env_steps: int, episodes_learning: int) -> Stepped:
        """The step of stepping.py's module doc: act on the newest obs and add the previous row, learn when due,
        then step the envs."""
        (state,) = states
        c = self.config
        plan, rows = plan_steps(c, iteration, env_steps, 1, self.rows_in_buffer, self.first, episodes_learning)
        x = jax.tree.map(lambda v: v[0], plan)
        params = policy_params(state.learner, c.act_policy)
        actions, buffer = self.act_and_add(
            params, state.replay, state.lanes.obs, state.prev_row, state.act_key, x.iteration, x.epsilon,
            bool(x.add_prev),
        )  # fmt: skip
        learner, metrics = state.learner, state.metrics
        if x.learn:
            learner, buffer, metrics = self.learn(learner, buffer)
        lanes, row, finished = self.step_envs(state.lanes, actions)
        self.rows_in_buffer, self.first = int(rows[0]), False
        state = RunState(learner, buffer, lanes, row, metrics, state.act_key)
        return Stepped([state], [jax.tree.map(lambda v: np.asarray(v)[None], finished)], plan.epsilon, 1)

    def step_envs(self, lanes: LaneState, actions):
        """-> (lanes, row, Finished): the envs stepped with `actions`, as numpy lane bookkeeping."""
        actions = np.asarray(actions)  # waits for the actions only: the updates dispatched run on meanwhile
        obs, reward, terminated, truncated, info = self.env.step(actions.astype(np.int32))
        obs = np.ascontiguousarray(crop_frames(self.config, obs))
        return advance_lanes(np, self.config, True, lanes, actions, obs, reward, terminated, truncated, info["lives"])

    def close(self) -> None:
        self.env.close()
