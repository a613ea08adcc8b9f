"""How the training loop moves: the RL step (act, replay add, learn, env step), and the compiled loop's chunk of it.

One env step of every lane over one run's `RunState` is, in this order:
  1. act on the newest obs with the newest params (config act_policy's net), and write the previous step's row
     into replay;
  2. when due, learn (K updates sampled inside jit);
  3. step the envs, and turn their outputs into the lanes' bookkeeping and the next row.

`--loop host` takes that step once per call from Python (jax_ddqn/host_loop.py). `--loop compiled` runs a chunk of
`chunk_step`s inside one jitted `lax.scan`, stepping ALE through its XLA FFI call (`AtariVectorEnv.xla()`): no host
round trip per step, and no overlap of env and learner either. The two share the pieces (`act`, `replay.add`,
`learner.learn`, `envs.advance_lanes`), each with its own branches, and tests/test_compiled_loop.py keeps them
equal. The chunk is one run's (`make_chunk`); many seeds are `over_seeds` of it (vmap over a leading seed axis,
one env of S x N lanes), many devices `over_devices` (shard_map). Both loops' steppers take and return the same
`Stepped`: one list entry per run, whatever the mode.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from ale_py.vector_env import AtariVectorEnv
from jax.custom_batching import custom_vmap
from jax.sharding import Mesh

from jax_ddqn import parallel, replay
from jax_ddqn.config import Config, env_steps_per_iteration, updates_per_iteration
from jax_ddqn.envs import Finished, LaneState, advance_lanes, crop_frames, initial_lanes
from jax_ddqn.learner import Learner, LearnerState, make_learner, policy_params
from jax_ddqn.run_dir import RunStart


def epsilon(c: Config, env_steps: int, episodes_learning: int) -> float:
    """Exploration rate; 1.0 (uniform random) during warm-up."""
    if env_steps < c.warmup_env_steps:
        return 1.0
    if c.eps_schedule == "per-episode":
        return max(c.eps_end, c.eps_start * c.eps_decay_factor**episodes_learning)
    progress = min(1.0, (env_steps - c.warmup_env_steps) / max(c.eps_decay_env_steps, 1))
    return c.eps_start + (c.eps_end - c.eps_start) * progress


def learning_due(c: Config, env_steps, rows_in_buffer, iteration):
    """Whether the iteration that has just added its row runs `learn` (numpy-vectorisable)."""
    _, learn_every = updates_per_iteration(c)
    return (
        (env_steps >= c.warmup_env_steps)
        & (rows_in_buffer * env_steps_per_iteration(c) >= c.warmup_env_steps)
        & (iteration % learn_every == 0)
    )


def compiled_chunk_iterations(c: Config, max_env_steps: int = 1000) -> int:
    """Iterations per compiled chunk: the most, up to `max_env_steps` env steps (so the progress bar and Ctrl-C
    answer within seconds), that still land on every log, eval and checkpoint boundary."""
    intervals = [n for n in (c.log_every_env_steps, c.eval_every_env_steps, c.checkpoint_every_env_steps) if n]
    aligned = max(1, math.gcd(*intervals) // env_steps_per_iteration(c))
    cap = max(1, max_env_steps // env_steps_per_iteration(c))
    return max(d for d in range(1, min(aligned, cap) + 1) if aligned % d == 0)


class StepPlan(NamedTuple):
    """Per-step inputs, all known on the host in advance: [T] each for T steps."""

    iteration: np.ndarray  # int32
    epsilon: np.ndarray  # float32
    add_prev: np.ndarray  # bool: write the previous step's row (false only for a segment's first step)
    learn: np.ndarray  # bool: run the K updates after the add
    active: np.ndarray  # bool: false past total_env_steps (the tail of the last chunk does nothing)


def plan_steps(
    c: Config, iteration: int, env_steps: int, count: int, rows_in_buffer: int, first: bool, episodes_learning: int
) -> tuple[StepPlan, np.ndarray]:
    """The next `count` steps' plan from the loop's counters, and the rows per lane after each step's add [T].
    `first`: the segment's first step (nothing to add yet)."""
    t = np.arange(count)
    iterations, steps = iteration + t, env_steps + t * env_steps_per_iteration(c)
    active = steps < c.total_env_steps
    add_prev = active.copy()
    add_prev[0] &= not first
    rows = np.minimum(rows_in_buffer + np.cumsum(add_prev), c.replay_capacity // c.num_envs)
    eps = np.array([epsilon(c, int(s), episodes_learning) for s in steps], np.float32)
    learn = add_prev & learning_due(c, steps, rows, iterations)
    return StepPlan(iterations.astype(np.int32), eps, add_prev, learn, active), rows


class RunState(NamedTuple):
    """One run's whole training state between env steps: a pytree (of numpy lanes on the host loop)."""

    learner: LearnerState
    replay: replay.ReplayState
    lanes: LaneState
    prev_row: replay.StepRow  # the newest obs's row, written into replay by the next step
    metrics: dict  # the latest learner metrics (zeros before the first update)
    act_key: jax.Array


def act(learner: Learner, params, obs, key: jax.Array, iteration, eps):
    """Both loops' acting: epsilon-greedy on `obs`, with the run's acting key folded with the iteration."""
    return learner.act(params, obs, jax.random.fold_in(key, iteration), eps)


def chunk_step(c: Config, learner: Learner, env_step: Callable, handle, state: RunState, x: StepPlan):
    """-> (handle, RunState, Finished): one env step of every lane inside a chunk (the module doc's three steps),
    its branches `lax.cond`s; `x` is this step's plan entry and `env_step` steps the env `handle` names."""
    params = policy_params(state.learner, c.act_policy)
    actions = act(learner, params, state.lanes.obs, state.act_key, x.iteration, x.epsilon)
    add = partial(replay.add, frame_stack=c.frame_stack)
    buffer = jax.lax.cond(x.add_prev, add, lambda b, _: b, state.replay, state.prev_row)
    learner_state, buffer, metrics = jax.lax.cond(
        x.learn, learner.learn, lambda s, b: (s, b, state.metrics), state.learner, buffer
    )
    handle, (obs, reward, terminated, truncated, info) = env_step(handle, actions)
    outputs = (crop_frames(c, obs), reward, terminated, truncated, info["lives"])
    lanes, row, finished = advance_lanes(jnp, c, True, state.lanes, actions, *outputs)
    return handle, RunState(learner_state, buffer, lanes, row, metrics, state.act_key), finished


def make_chunk(c: Config, learner: Learner, env_step: Callable) -> Callable:
    """(handle, ReplayState, RunState, StepPlan [T]) -> (handle, RunState, Finished [T, N]): T `chunk_step`s of
    one run in a scan; a step past the plan's end (inactive) does nothing. The replay comes apart from the state
    (whose own is None), so the jitted call can donate it and not the learner, which the NaN guard keeps."""
    step = partial(chunk_step, c, learner, env_step)

    def idle(handle, state, x):
        lanes = state.lanes.episode_length.shape
        return (
            handle,
            state,
            Finished(jnp.zeros(lanes, bool), jnp.zeros(lanes, jnp.float32), jnp.zeros(lanes, jnp.int32)),
        )

    def chunk(handle, buffer: replay.ReplayState, state: RunState, plan: StepPlan):
        def body(carry, x):
            *carry, out = jax.lax.cond(x.active, step, idle, *carry, x)
            return tuple(carry), out

        (handle, state), out = jax.lax.scan(body, (handle, state._replace(replay=buffer)), plan)
        return handle, state, out

    return chunk


def seeds_env_step(xla_step: Callable, num_seeds: int) -> Callable:
    """`xla_step` for a chunk vmapped over S seeds that share one env of S x N lanes: under vmap, the seeds'
    [S, N] actions go to the env as its S * N lanes (seed k's lanes k*N..), and its outputs come back [S, N, ...].
    An FFI call steps the one env its handle names, so it cannot itself be vmapped. Unbatched (only traced for
    shapes, never run: a seeds chunk is always vmapped), it answers for seed 0's lanes."""

    @custom_vmap
    def env_step(handle, actions):
        handle, out = xla_step(handle, jnp.tile(actions, num_seeds))
        return handle, jax.tree.map(lambda x: x[: actions.shape[0]], out)

    @env_step.def_vmap
    def over_lanes(axis_size, in_batched, handle, actions):
        if in_batched[0] or not in_batched[1]:
            raise ValueError("the seeds' env step takes one env handle and per-seed actions")
        handle, out = xla_step(handle, actions.reshape(-1))
        out = jax.tree.map(lambda x: x.reshape((axis_size, -1) + x.shape[1:]), out)
        return (handle, out), (False, jax.tree.map(lambda _: True, out))

    return env_step


def stack(trees: list):
    """Per-seed pytrees -> one pytree with a leading seed axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def unstack(tree, num_seeds: int) -> list:
    return [jax.tree.map(lambda leaf, k=k: leaf[k], tree) for k in range(num_seeds)]


def over_seeds(chunk: Callable, num_seeds: int) -> Callable:
    """A run's chunk as one over S > 1 seeds, vmapped over a stacked leading axis (stacked and unstacked inside the
    jitted call, so each run keeps ordinary arrays of its own, at the cost of copying the replays in and out once
    per chunk), their replays passed apart as the chunk's are. The plan is shared: every seed is at the same step,
    so `learn` stays a real branch, not a select of both. (handle, [ReplayState], [RunState], plan) -> (handle,
    [RunState], Finished [S, ...])."""
    vmapped = jax.vmap(chunk, in_axes=(None, 0, 0, None), out_axes=(None, 0, 0))

    def seeds(handle, buffers, states, plan):
        handle, state, out = vmapped(handle, stack(buffers), stack(states), plan)
        return handle, unstack(state, num_seeds), out

    return seeds


def over_devices(chunk: Callable, mesh: Mesh) -> Callable:
    """A run's chunk on every device of `mesh` inside `shard_map`: the learner replicated (made with
    `data_axis=parallel.DATA_AXIS`, so every device takes the same update), everything a device's lanes own (replay,
    lanes, row, acting key, env handle, episodes) SHARDED, one slice each."""
    rep, sharded = parallel.REPLICATED, parallel.SHARDED
    state = RunState(rep, sharded, sharded, sharded, rep, sharded)  # metrics are the global batch's, as the learner
    return parallel.on_devices(chunk, mesh, (sharded, sharded, state, rep), (sharded, state, sharded))


def zero_row(lanes: LaneState) -> replay.StepRow:
    """The row before a segment's first step: never added (its plan's add_prev is false), only shaped."""
    lead, xp = lanes.episode_length.shape, jnp if isinstance(lanes.obs, jax.Array) else np
    return replay.StepRow(
        xp.zeros(lead + lanes.obs.shape[-2:], xp.uint8),
        xp.zeros(lead, xp.int32),
        xp.zeros(lead, xp.float32),
        xp.zeros(lead, bool),
        xp.zeros(lead, bool),
        xp.zeros(lead, bool),
    )


def zero_metrics(c: Config, n_actions: int, state: LearnerState) -> dict:
    """Zeros shaped as the learner's metrics: a one-device learner's, whose shapes the data-parallel one's share."""
    shapes = jax.eval_shape(make_learner(c, n_actions).learn, state, jax.eval_shape(lambda: replay.for_config(c)))[2]
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def reset_lanes(c: Config, xla_reset: Callable, handle: jax.Array, seed) -> tuple[jax.Array, LaneState]:
    """One env reset through its XLA handle -> (handle, its lanes); `seed` as `AtariVectorEnv.reset` takes it (an
    int: lane i gets seed + i)."""
    handle, (obs, info) = xla_reset(handle, seed=seed)
    return handle, initial_lanes(jnp, crop_frames(c, obs), info["lives"])


def lane_seeds(env_seeds: list[int], num_envs: int) -> np.ndarray:
    """ALE's seeds for the lanes of an env that steps several runs' lanes side by side: run k's lanes get what
    a single run's env gives its lanes for `reset(seed=env_seeds[k])`, consecutive seeds from it."""
    return np.concatenate([np.arange(s, s + num_envs) for s in env_seeds]).astype(np.int32)


class Stepped(NamedTuple):
    """What one stepper call did, the same in every mode: one entry per run in `states` and `finished`."""

    states: list[RunState]
    finished: list[Finished]  # [T, L] host arrays: what the run's L lanes ended at each of the call's T steps
    epsilons: np.ndarray  # [T] each step's exploration rate
    iterations: int  # steps taken: the first `iterations` of the T


class CompiledSteps:
    """`chunk` `chunk_step`s of every run per `advance` call, inside one jitted scan (see the module doc).

    `run_chunk` is `make_chunk`'s chunk composed for the mode (`over_devices`, `over_seeds`): one run's takes its
    replay and state as they are, S seeds' take lists of them; `handle` the env's (SHARDED [D, 8] over a mesh, one
    env per device). Each run's Finished comes back [R, D, T, N] and is read as [R, T, D * N]: a mesh's run has
    every device's lanes, device by device."""

    def __init__(self, c: Config, envs: list[AtariVectorEnv], run_chunk: Callable, handle, rows_in_buffer: int):
        self.config, self.envs, self.chunk = c, envs, compiled_chunk_iterations(c)

        self.run_chunk = jax.jit(run_chunk, donate_argnums=1)  # the replays only: the NaN guard keeps the learner
        self.handle, self.rows_in_buffer, self.first = handle, rows_in_buffer, True

    def advance(self, states: list[RunState], iteration: int, env_steps: int, episodes_learning: int) -> Stepped:
        c = self.config
        plan, rows = plan_steps(c, iteration, env_steps, self.chunk, self.rows_in_buffer, self.first, 0)
        buffers, rest = [s.replay for s in states], [s._replace(replay=None) for s in states]
        if len(states) == 1:
            self.handle, state, out = self.run_chunk(self.handle, buffers[0], rest[0], plan)
            states = [state]
        else:
            self.handle, states, out = self.run_chunk(self.handle, buffers, rest, plan)
        done = int(plan.active.sum())
        self.rows_in_buffer, self.first = int(rows[done - 1]), False
        runs, t = len(states), self.chunk  # every process's lanes, [R, D, T, N] -> [R, T, D * N]
        out = jax.tree.map(lambda x: parallel.to_host(x).reshape(runs, -1, t, c.num_envs).swapaxes(1, 2), out)
        out = jax.tree.map(lambda x: x.reshape(runs, t, -1), out)
        finished = [jax.tree.map(lambda x, k=k: x[k], out) for k in range(runs)]
        return Stepped(states, finished, plan.epsilon, done)

    def close(self) -> None:
        """Closes the envs once (the runs of a num_seeds program share this stepper)."""
        for env in self.envs:
            env.close()
        self.envs = []


def compiled_steps(
    c: Config, envs: list, learner: Learner, starts: list[RunStart], metrics: dict, mesh: Mesh | None, rows: int
) -> tuple[CompiledSteps, list[RunState]]:
    """The compiled stepper, its chunk composed for the mode (over devices, then over seeds), and each run's first
    state: its lanes reset through the env's XLA handle (device d's lanes seeded after device d-1's, as one env of
    D x num_envs lanes would seed them; seed k's as its single run's, `lane_seeds`)."""
    (_, xla_reset, xla_step), *_ = handles = [env.xla() for env in envs]
    env_step = xla_step if c.num_seeds == 1 else seeds_env_step(xla_step, c.num_seeds)
    chunk = make_chunk(c, learner, env_step)
    if mesh is not None:
        chunk = over_devices(chunk, mesh)
    if c.num_seeds > 1:
        chunk = over_seeds(chunk, c.num_seeds)
    if mesh is None:  # one env: a run's lanes, or every seed's side by side
        seed = starts[0].env_seed if c.num_seeds == 1 else lane_seeds([s.env_seed for s in starts], c.num_envs)
        handle, lanes = reset_lanes(c, xla_reset, handles[0][0], seed)
        per_run = [
            jax.tree.map(lambda x, k=k: x[k * c.num_envs : (k + 1) * c.num_envs], lanes) for k in range(len(starts))
        ]
        states = [
            RunState(s.learner, s.replay, one, zero_row(one), metrics, s.act_key) for s, one in zip(starts, per_run)
        ]
        return CompiledSteps(c, envs, chunk, handle, rows), states
    (start,) = starts  # seeds and devices do not combine (config.validate)
    devices = parallel.local_indices(mesh)
    resets = [
        reset_lanes(c, reset, handle, start.env_seed + d * c.num_envs)
        for d, (handle, reset, _) in zip(devices, handles)
    ]
    lanes = [one for _, one in resets]
    act_keys = [jax.random.fold_in(start.act_key, d) for d in devices]  # each device explores its own way
    state = RunState(
        start.learner,
        start.replay,
        parallel.shard(lanes, mesh),
        parallel.shard([zero_row(one) for one in lanes], mesh),
        parallel.replicate(metrics, mesh),
        parallel.shard(act_keys, mesh),
    )
    handle = parallel.shard([h for h, _ in resets], mesh)
    return CompiledSteps(c, envs, chunk, handle, rows), [state]
