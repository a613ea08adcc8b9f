"""Host-side Atari: ale-py's C++ AtariVectorEnv plus vectorised per-lane bookkeeping.

ALE runs in NEXT_STEP auto-reset mode: the step that ends an episode returns its real
final observation; the following step ignores its action and returns the first
observation of a new episode. That "reset step" is marked invalid in replay, so no
transition is ever learned from one episode's final frame to the next one's first.
"""

from __future__ import annotations

import difflib
from typing import NamedTuple

import numpy as np
from ale_py import roms
from ale_py.vector_env import AtariVectorEnv

from jax_ddqn.config import NATIVE_HEIGHT, NATIVE_WIDTH, Config, game_id
from jax_ddqn.replay import StepRow


class UnknownGameError(ValueError):
    pass


def check_game(game: str) -> str:
    """The ROM id for `game`, or an error that lists close matches."""
    ids = roms.get_all_rom_ids()
    if game in ids:
        return game
    normalised = game_id(game)
    if normalised in ids:
        return normalised
    close = difflib.get_close_matches(normalised, ids, n=5, cutoff=0.5)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    raise UnknownGameError(f"unknown game {game!r}: not one of the {len(ids)} ALE ROMs shipped with ale-py.{hint}")


class Finished(NamedTuple):
    """Per lane, the episode an env step ended: [N] each, [T, N] over T steps; numpy or jax arrays. The one record
    of an ended episode, from the env step through a compiled chunk to the loop's log and evaluation."""

    ended: np.ndarray  # bool: an episode ended on this step
    returns: np.ndarray  # its raw game score (meaningful where ended)
    lengths: np.ndarray  # its agent steps

    @property
    def lanes(self) -> np.ndarray:
        """The lanes whose episode ended (one step's [N] host arrays)."""
        return np.flatnonzero(self.ended)


class LaneState(NamedTuple):
    """Per-lane bookkeeping between env steps, as numpy (host loop) or jax (compiled loop) arrays."""

    obs: np.ndarray  # [N, C, H, W] uint8: the newest observation
    obs_is_final: np.ndarray  # [N] bool: obs ends an episode, so the next step is ALE's reset step
    obs_is_first: np.ndarray  # [N] bool: obs starts an episode
    lives: np.ndarray  # [N] int32
    episode_return: np.ndarray  # [N] raw score so far
    episode_length: np.ndarray  # [N] agent steps so far


def initial_lanes(xp, obs, lives) -> LaneState:
    """Lanes right after a reset; `xp` is numpy or jax.numpy."""
    n = obs.shape[0]
    return LaneState(
        obs,
        xp.zeros(n, bool),
        xp.ones(n, bool),
        xp.asarray(lives, xp.int32),
        xp.zeros(n, xp.float32),
        xp.zeros(n, xp.int32),
    )


def advance_lanes(
    xp, c: Config, training: bool, lanes: LaneState, actions, obs, reward, terminated, truncated, lives
) -> tuple[LaneState, StepRow, Finished]:
    """One ALE step's outputs -> (lanes after it, the replay row for the obs acted from, the episodes it ended).

    Array-library agnostic (`xp` is numpy or jax.numpy), so the host loop and the compiled loop share
    one definition of what a transition is.
    """
    reward = xp.asarray(reward, xp.float32)
    live_step = ~lanes.obs_is_final  # on a reset step the action is ignored and nothing happens
    lost_life = (lives < lanes.lives) & live_step
    learn_done = terminated | (lost_life & (training and c.terminal_on_life_loss))
    learn_reward = xp.clip(reward, -1.0, 1.0) if c.clip_rewards else reward
    row = StepRow(
        frame=lanes.obs[:, -1],
        action=actions,
        reward=learn_reward,
        done=learn_done,
        valid=live_step,
        first=lanes.obs_is_first,
    )
    episode_return = lanes.episode_return + xp.where(live_step, reward, 0.0)
    episode_length = lanes.episode_length + live_step
    ended = terminated | truncated
    after = LaneState(
        obs,
        ended,
        lanes.obs_is_final,
        xp.asarray(lives, xp.int32),
        xp.where(ended, 0.0, episode_return).astype(xp.float32),
        xp.where(ended, 0, episode_length).astype(xp.int32),
    )
    return after, row, Finished(ended, episode_return, episode_length)


def crop_plan(c: Config) -> tuple[int, int]:
    """(height ALE resizes to, first row kept): cropping after the resize keeps ALE's C++ resize, and
    the kept `screen_size` rows cover the native rows [crop_top, 210 - crop_bottom)."""
    kept = NATIVE_HEIGHT - c.crop_top - c.crop_bottom
    height = round(c.screen_size * NATIVE_HEIGHT / kept)
    return height, min(round(c.crop_top * height / NATIVE_HEIGHT), height - c.screen_size)


def crop_frames(c: Config, obs):
    """The `screen_size` rows of ALE's frames [N, stack, height, W] that the crop keeps (numpy or jax)."""
    height, first = crop_plan(c)
    return obs if height == c.screen_size else obs[:, :, first : first + c.screen_size]


def make_vector_env(
    c: Config,
    num_envs: int,
    *,
    sticky_action_prob: float | None = None,
    noop_max: int | None = None,
    rgb_native: bool = False,
) -> AtariVectorEnv:
    """ALE's vector env; its grayscale frames are `crop_plan(c)[0]` rows high (`screen_size` without a crop)."""
    screen = (
        dict(img_height=NATIVE_HEIGHT, img_width=NATIVE_WIDTH, grayscale=False, stack_num=1)
        if rgb_native
        else dict(img_height=crop_plan(c)[0], img_width=c.screen_size, grayscale=True, stack_num=c.frame_stack)
    )
    return AtariVectorEnv(
        check_game(c.game),
        num_envs,
        num_threads=min(c.num_env_threads, num_envs),
        frameskip=c.frame_skip,
        noop_max=c.noop_max if noop_max is None else noop_max,
        repeat_action_probability=c.sticky_action_prob if sticky_action_prob is None else sticky_action_prob,
        max_num_frames_per_episode=c.max_episode_frames,
        # Raw scores come out; clipping for learning happens here so both can be logged.
        reward_clipping=False,
        # Life loss is handled here as a learning terminal only, so the game goes on.
        episodic_life=False,
        **screen,
    )


class AtariEnvs:
    """Steps a batch of ALE envs and turns each step into a replay row, with no per-env Python loop."""

    def __init__(
        self,
        c: Config,
        num_envs: int,
        seed: int,
        *,
        training: bool,
        sticky_action_prob: float | None = None,
        noop_max: int | None = None,
        env=None,
    ):
        """`env`: an already-made vector env to step (the training loop's, or a scripted one in tests)."""
        self.config = c
        self.num_envs = num_envs
        self.training = training
        self.env = env or make_vector_env(c, num_envs, sticky_action_prob=sticky_action_prob, noop_max=noop_max)
        self.n_actions = int(self.env.single_action_space.n)
        self.action_meanings = (
            [a.name for a in self.env.ale.get_action_set()]
            if hasattr(self.env, "ale")
            else [str(i) for i in range(self.n_actions)]
        )
        self.seed = seed

    def _crop(self, obs: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(crop_frames(self.config, obs))

    def reset(self) -> np.ndarray:
        obs, info = self.env.reset(seed=self.seed)
        self.lanes = initial_lanes(np, self._crop(obs), info["lives"])
        return self.lanes.obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, StepRow, Finished]:
        """Act in every lane; returns the new obs, the replay row for the obs acted from, and ended episodes."""
        obs, reward, terminated, truncated, info = self.env.step(actions.astype(np.int32))
        self.lanes, row, finished = advance_lanes(
            np,
            self.config,
            self.training,
            self.lanes,
            actions,
            self._crop(obs),
            reward,
            terminated,
            truncated,
            info["lives"],
        )
        return self.lanes.obs, row, finished

    def close(self) -> None:
        self.env.close()
