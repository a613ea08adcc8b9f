"""Shared test fixtures: a scripted vector env with ALE's NEXT_STEP auto-reset semantics."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
# One persistent compilation cache per test session, shared with the train.py subprocesses that the CLI and
# reliability tests start (they inherit the environment): without it every process compiles the tiny preset's
# programs afresh (a tiny 800-step run: 51 s cold, 22 s with the cache warm, on 2 cores). A fresh directory per
# session, so no run reads entries another commit wrote; a user's own JAX_COMPILATION_CACHE_DIR is kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache_dir = tempfile.mkdtemp(prefix="jax-ddqn-test-cache-")
    atexit.register(shutil.rmtree, _cache_dir, ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

import jax  # noqa: E402  (after the environment above, which jax reads on import)

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"])
)
jax.config.update(
    "jax_persistent_cache_min_entry_size_bytes", int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"])
)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.spaces import Discrete  # noqa: E402

from jax_ddqn.config import preset  # noqa: E402


def frame_id(lane: int, episode: int, t: int, shape=(4, 4)) -> np.ndarray:
    """A frame whose pixels spell (lane, episode, t): every frame the scripted env shows is unique."""
    f = np.full(shape, 7, np.uint8)
    f[0, 0], f[0, 1], f[0, 2], f[0, 3] = lane + 1, episode + 1, t // 250 + 1, t % 250 + 1
    return f


class ScriptedVectorEnv:
    """Lane i plays episodes of lengths `lengths[i]` (cycled); frame stacks are zero-padded at reset, like ALE.

    NEXT_STEP auto-reset: the step that ends an episode returns its final obs; the next step ignores
    the action and returns the first obs of a new episode with reward 0. `lives_lost_at` and
    `truncate_at` map a lane to the per-episode steps t at which its episodes lose a life, or are
    truncated (a time limit, not a terminal) if they have not terminated by then.
    """

    def __init__(
        self,
        lengths: list[list[int]],
        frame_stack: int,
        lives_lost_at: dict | None = None,
        n_actions=4,
        truncate_at: dict | None = None,
    ):
        self.lengths, self.frame_stack = lengths, frame_stack
        self.num_envs = len(lengths)
        self.single_action_space = Discrete(n_actions)
        self.lives_lost_at = lives_lost_at or {}
        self.truncate_at = truncate_at or {}
        self.emitted = {}  # newest frame bytes -> the full obs stack shown
        self.log = []  # (lane, episode, t) of every obs shown, in order

    def _show(self, lane):
        f = frame_id(lane, self.episode[lane], self.t[lane])
        self.stack[lane] = np.concatenate([self.stack[lane][1:], f[None]])
        self.emitted[f.tobytes()] = self.stack[lane].copy()
        self.log.append((lane, int(self.episode[lane]), int(self.t[lane])))

    def _start(self, lane):
        self.t[lane] = 0
        self.stack[lane] = np.zeros((self.frame_stack, 4, 4), np.uint8)
        self._show(lane)

    def _lives(self):
        return np.array(
            [3 - sum(1 for t in self.lives_lost_at.get(i, []) if t <= self.t[i]) for i in range(self.num_envs)]
        )

    def reset(self, seed=None):
        self.episode = np.zeros(self.num_envs, int)
        self.t = np.zeros(self.num_envs, int)
        self.ended = np.zeros(self.num_envs, bool)
        self.stack = [None] * self.num_envs
        for lane in range(self.num_envs):
            self._start(lane)
        return np.stack(self.stack), {"lives": self._lives()}

    def step(self, actions):
        reward = np.zeros(self.num_envs, np.float32)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        for lane in range(self.num_envs):
            if self.ended[lane]:
                self.episode[lane] += 1
                self._start(lane)
                self.ended[lane] = False
                continue
            self.t[lane] += 1
            self._show(lane)
            reward[lane] = 5.0 * ((self.t[lane] % 3) - 1)  # raw scores beyond [-1, 1], to see clipping
            lengths = self.lengths[lane]
            terminated[lane] = self.t[lane] >= lengths[self.episode[lane] % len(lengths)]
            truncated[lane] = not terminated[lane] and self.t[lane] in self.truncate_at.get(lane, [])
            self.ended[lane] = terminated[lane] or truncated[lane]
        return np.stack(self.stack), reward, terminated, truncated, {"lives": self._lives()}

    def close(self):
        pass


@pytest.fixture
def tiny_config():
    return preset("tiny")
