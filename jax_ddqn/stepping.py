"""How the training loop moves: acting, env steps, replay adds and updates, in one of two shapes.

`HostSteps` (`--loop host`) steps ale-py's AtariVectorEnv from Python, one env step per call:
  1. dispatch `act_and_add`: actions for the newest obs with the newest params, and the
     previous step's row written into replay (donated buffer, in place), in one call;
  2. when due, dispatch `learn` (K updates sampled inside jit);
  3. fetch the actions (waits only for step 1) and step the envs on the host, while
     XLA runs the updates: JAX's async dispatch overlaps env and learner.

`CompiledSteps` (`--loop compiled`) runs the same three steps, in the same order and with
the same random keys, for a whole chunk of env steps inside one jitted `lax.scan`, stepping
ALE through its XLA FFI call (`AtariVectorEnv.xla()`): no host round trip per step, and no
overlap of env and learner either. Both return what the loop logs: the episodes that ended.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
from ale_py.vector_env import AtariVectorEnv
from jax.sharding import Mesh

from jax_ddqn import parallel, replay
from jax_ddqn.config import Config, env_steps_per_iteration, updates_per_iteration
from jax_ddqn.envs import AtariEnvs, LaneState, advance_lanes, crop_frames, initial_lanes
from jax_ddqn.learner import Learner, LearnerState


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


class Episode(NamedTuple):
    env_step: int  # the loop's env-step count after the step that ended it
    epsilon: float
    score: float  # raw game score
    length: int  # agent steps


class Actor(NamedTuple):
    """The device half of one env step, jitted."""

    act: Callable  # (params, obs, iteration, eps) -> actions: the first step, nothing to add yet
    act_and_add: Callable  # (params, buffer, obs, row, iteration, eps) -> (actions, buffer); buffer donated


def make_actor(learner: Learner, act_key: jax.Array, frame_stack: int) -> Actor:
    """Acting and the replay add as one dispatch per step instead of three (key fold, act, add):
    per-call overhead is a large share of an env step that raw ALE takes ~1-2 ms for."""

    def act(params, obs, iteration, eps):
        return learner.act(params, obs, jax.random.fold_in(act_key, iteration), eps)

    def act_and_add(params, buffer, obs, row, iteration, eps):
        return act(params, obs, iteration, eps), replay.add(buffer, row, frame_stack=frame_stack)

    return Actor(jax.jit(act), jax.jit(act_and_add, donate_argnums=1))


class HostSteps:
    """One env step of every lane per `advance` call, the envs stepped from Python."""

    def __init__(
        self, c: Config, env: AtariVectorEnv, learner: Learner, act_key: jax.Array, env_seed: int, rows_in_buffer: int
    ):
        self.config = c
        self.envs = AtariEnvs(c, c.num_envs, env_seed, training=True, env=env)
        self.actor = make_actor(learner, act_key, c.frame_stack)
        # Donated: learn returns the buffer (its sum tree updated under PER), and an undonated jit copies it.
        self.learn = jax.jit(learner.learn, donate_argnums=1)
        self.obs = self.envs.reset()
        self.prev_row = None
        self.rows_in_buffer = rows_in_buffer  # host mirror of buffer.size: the hot loop never waits on it

    def advance(
        self, state: LearnerState, buffer: replay.ReplayState, iteration: int, env_steps: int, episodes_learning: int
    ):
        """-> (state, buffer, learner metrics or None, iterations done, epsilon used, [Episode])."""
        c, metrics = self.config, None
        eps = epsilon(c, env_steps, episodes_learning)
        if self.prev_row is None:
            actions = self.actor.act(state.params, self.obs, iteration, eps)
        else:
            actions, buffer = self.actor.act_and_add(state.params, buffer, self.obs, self.prev_row, iteration, eps)
            self.rows_in_buffer = min(self.rows_in_buffer + 1, c.replay_capacity // c.num_envs)
            if learning_due(c, env_steps, self.rows_in_buffer, iteration):
                state, buffer, metrics = self.learn(state, buffer)
        self.obs, self.prev_row, finished = self.envs.step(np.asarray(actions))
        episodes = [
            Episode(env_steps + c.num_envs, eps, score, length)
            for score, length in zip(finished.returns.tolist(), finished.lengths.tolist())
        ]
        return state, buffer, metrics, 1, eps, episodes

    def close(self) -> None:
        self.envs.close()


class ChunkPlan(NamedTuple):
    """Per-iteration inputs of one compiled chunk, all known on the host in advance: [T] each."""

    iteration: jax.Array  # int32
    epsilon: jax.Array  # float32
    add_prev: jax.Array  # bool: write the previous step's row (false only for a segment's first step)
    learn: jax.Array  # bool: run the K updates after the add
    active: jax.Array  # bool: false past total_env_steps (the tail of the last chunk does nothing)


class ChunkCarry(NamedTuple):
    handle: jax.Array  # [8] uint8: ale-py's vector-env handle, threaded so the FFI calls stay in order
    lanes: LaneState
    prev_row: replay.StepRow
    metrics: dict  # the latest learner metrics


class SeedAxis(NamedTuple):
    """How one compiled step treats seeds: identity maps for a single run; for S seeds, per-seed functions
    vmapped over a leading seed axis, and the env's S x N lanes folded to and from [S, N]."""

    per_seed: Callable  # (function, in_axes=0) -> the function over the seed axis
    act_keys: Callable  # (act_key(s), iteration) -> per-step acting key(s)
    to_env: Callable  # [S, N, ...] -> [S * N, ...]
    from_env: Callable  # [S * N, ...] -> [S, N, ...]


def seed_axis(num_seeds: int | None) -> SeedAxis:
    if num_seeds is None:

        def same(x):
            return x

        return SeedAxis(lambda f, in_axes=0: f, jax.random.fold_in, same, same)
    return SeedAxis(
        jax.vmap,
        jax.vmap(jax.random.fold_in, (0, None)),
        lambda x: x.reshape((-1,) + x.shape[2:]),
        lambda x: x.reshape((num_seeds, -1) + x.shape[1:]),
    )


def make_chunk(
    c: Config,
    learner: Learner,
    act_key: jax.Array,
    xla_step: Callable,
    num_seeds: int | None = None,
    data_axis: str | None = None,
) -> Callable:
    """(state, buffer, carry, plan) -> (state, buffer, carry, (ended, returns, lengths) [T, N] each).

    With `num_seeds` S, state, buffer, act_key and lanes carry a leading seed axis and the outputs are
    [T, S, N]: act, the replay add, learn and the lane bookkeeping are vmapped over it, and one env of S x N
    lanes steps every seed (an FFI call steps the one env its handle names, so it cannot be vmapped). The plan
    is shared: every seed is at the same step, so `learn` stays a real branch, not a select of both.

    With `data_axis`, the chunk is one device's, run inside `shard_map` over that mesh axis (`CompiledSteps`
    with a mesh): `learner` must be made with the same `data_axis`, so every device takes the same update, and
    each device acts with its own keys (act_key folded with its index), so its lanes explore on their own."""
    seeds = seed_axis(num_seeds)
    act = seeds.per_seed(learner.act, (0, 0, 0, None))  # one epsilon for every seed
    add = seeds.per_seed(functools.partial(replay.add, frame_stack=c.frame_stack))
    learn = seeds.per_seed(learner.learn)
    lanes_after = seeds.per_seed(functools.partial(advance_lanes, jnp, c, True))

    def env_step(state, buffer, carry: ChunkCarry, x: ChunkPlan):
        key = act_key if data_axis is None else jax.random.fold_in(act_key, jax.lax.axis_index(data_axis))
        actions = act(state.params, carry.lanes.obs, seeds.act_keys(key, x.iteration), x.epsilon)
        buffer = jax.lax.cond(x.add_prev, add, lambda b, _: b, buffer, carry.prev_row)
        state, buffer, metrics = jax.lax.cond(x.learn, learn, lambda s, b: (s, b, carry.metrics), state, buffer)
        handle, (obs, reward, terminated, truncated, info) = xla_step(carry.handle, seeds.to_env(actions))
        outputs = (crop_frames(c, obs), reward, terminated, truncated, info["lives"])
        lanes, row, ended, returns, lengths = lanes_after(carry.lanes, actions, *map(seeds.from_env, outputs))
        return state, buffer, ChunkCarry(handle, lanes, row, metrics), (ended, returns, lengths)

    def idle(state, buffer, carry, x):
        lanes = carry.lanes.episode_length.shape
        return (
            state,
            buffer,
            carry,
            (jnp.zeros(lanes, bool), jnp.zeros(lanes, jnp.float32), jnp.zeros(lanes, jnp.int32)),
        )

    def chunk(state, buffer, carry, plan: ChunkPlan):
        def body(loop, x):
            *loop, out = jax.lax.cond(x.active, env_step, idle, *loop, x)
            return tuple(loop), out

        (state, buffer, carry), out = jax.lax.scan(body, (state, buffer, carry), plan)
        return state, buffer, carry, out

    return chunk


def stack(trees: list):
    """Per-seed pytrees -> one pytree with a leading seed axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def unstack(tree, num_seeds: int) -> list:
    return [jax.tree.map(lambda leaf, k=k: leaf[k], tree) for k in range(num_seeds)]


def lane_seeds(env_seeds: list[int], num_envs: int) -> np.ndarray:
    """ALE's seeds for the lanes of an env that steps several runs' lanes side by side: run k's lanes get what
    a single run's env gives its lanes for `reset(seed=env_seeds[k])`, consecutive seeds from it."""
    return np.concatenate([np.arange(s, s + num_envs) for s in env_seeds]).astype(np.int32)


def reset_lanes(c: Config, seeds: SeedAxis, xla_reset: Callable, handle: jax.Array, seed):
    """One env reset through its XLA handle -> (handle, its lanes as a chunk carries them, an all-zero previous
    row); `seed` as `AtariVectorEnv.reset` takes it (an int: lane i gets seed + i)."""
    handle, (obs, info) = xla_reset(handle, seed=seed)
    lanes = jax.tree.map(seeds.from_env, initial_lanes(jnp, crop_frames(c, obs), info["lives"]))
    lead, frame = lanes.episode_length.shape, lanes.obs.shape[-2:]
    prev_row = replay.StepRow(
        jnp.zeros(lead + frame, jnp.uint8),
        jnp.zeros(lead, jnp.int32),
        jnp.zeros(lead, jnp.float32),
        jnp.zeros(lead, bool),
        jnp.zeros(lead, bool),
        jnp.zeros(lead, bool),
    )
    return handle, lanes, prev_row


class CompiledSteps:
    """`chunk` env steps of every lane per `advance` call, inside one jitted scan (see the module doc).

    With `num_seeds` S, one call advances S independent runs side by side in one program (`make_chunk`): it
    takes and returns lists of S learner states and buffers (stacked and unstacked inside the jitted call, so
    each run keeps ordinary arrays of its own, at the cost of copying the buffers in and out once per chunk),
    `act_key` is the S keys stacked, `env_seed` the lanes' seeds (`lane_seeds`), and the metrics and episodes
    come back per run.

    With a `mesh` of D devices (`--num-devices`), the same chunk runs on every device inside `shard_map`
    (`make_chunk` with `parallel.DATA_AXIS`): `env` is D AtariVectorEnvs, one per device, device d's lanes seeded
    after device d-1's (`env_seed + d * num_envs`, as one env of D x num_envs lanes would seed them); `learner` is
    made with `data_axis=parallel.DATA_AXIS`; the state is `REPLICATED` and the buffer the D replay shards,
    `SHARDED` (`parallel.init_replay`). Episodes come back from every device's lanes, device by device. A mesh
    over several processes takes on each only its own devices' envs, in mesh order (`parallel.local_indices`)."""

    def __init__(
        self,
        c: Config,
        env: AtariVectorEnv | list[AtariVectorEnv],
        learner: Learner,
        act_key: jax.Array,
        env_seed,
        rows_in_buffer: int,
        state,
        buffer,
        chunk: int,
        num_seeds: int | None = None,
        mesh: Mesh | None = None,
    ):
        self.config, self.chunk, self.num_seeds, self.mesh = c, chunk, num_seeds, mesh
        self.envs = [env] if mesh is None else list(env)
        seeds = seed_axis(num_seeds)
        handles = [one.xla() for one in self.envs]
        xla_step = handles[0][2]  # an FFI call steps the env its handle names: one function serves every device's
        devices = [0] if mesh is None else parallel.local_indices(mesh)
        starts = [
            reset_lanes(c, seeds, xla_reset, handle, env_seed + d * c.num_envs)
            for d, (handle, xla_reset, _) in zip(devices, handles)
        ]
        chunk_fn = make_chunk(c, learner, act_key, xla_step, num_seeds, None if mesh is None else parallel.DATA_AXIS)
        learn = seeds.per_seed(learner.learn)
        if num_seeds is not None:
            state, buffer, one_chunk = stack(state), stack(buffer), chunk_fn

            def chunk_fn(states, buffers, carry, plan):
                state, buffer, carry, out = one_chunk(stack(states), stack(buffers), carry, plan)
                return unstack(state, num_seeds), unstack(buffer, num_seeds), carry, out

        if mesh is not None:
            rep, sharded = parallel.REPLICATED, parallel.SHARDED
            carry = ChunkCarry(sharded, sharded, sharded, rep)  # the metrics are the global batch's, as the state
            chunk_fn = parallel.on_devices(chunk_fn, mesh, (rep, sharded, carry, rep), (rep, sharded, carry, sharded))
            learn = parallel.on_devices(learner.learn, mesh, (rep, sharded), (rep, sharded, rep))
        metric_shapes = jax.eval_shape(learn, state, buffer)[2]
        metrics = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes)
        if mesh is None:
            self.carry = ChunkCarry(*starts[0], metrics)
        else:
            self.carry = ChunkCarry(*parallel.shard(starts, mesh), parallel.replicate(metrics, mesh))
        self.run_chunk = jax.jit(chunk_fn, donate_argnums=1)
        self.rows_in_buffer = rows_in_buffer
        self.first_step_done = False

    def plan(self, iteration: int, env_steps: int) -> tuple[ChunkPlan, np.ndarray]:
        """The chunk's per-step inputs, and the rows per lane after each step's add [T]."""
        c, t = self.config, np.arange(self.chunk)
        iterations, steps = iteration + t, env_steps + t * env_steps_per_iteration(c)
        active = steps < c.total_env_steps
        add_prev = active.copy()
        add_prev[0] &= self.first_step_done
        rows = np.minimum(self.rows_in_buffer + np.cumsum(add_prev), c.replay_capacity // c.num_envs)
        eps = np.array([epsilon(c, int(s), 0) for s in steps], np.float32)
        learn = add_prev & learning_due(c, steps, rows, iterations)
        return ChunkPlan(iterations.astype(np.int32), eps, add_prev, learn, active), rows

    def advance(self, state, buffer, iteration: int, env_steps: int, episodes_learning: int):
        """-> (state, buffer, learner metrics or None, iterations done, last epsilon, [Episode]); with seeds,
        the states, buffers, metrics and episode lists are per run."""
        c = self.config
        plan, rows = self.plan(iteration, env_steps)
        state, buffer, self.carry, (ended, returns, lengths) = self.run_chunk(state, buffer, self.carry, plan)
        done = int(plan.active.sum())
        self.rows_in_buffer = int(rows[done - 1])
        self.first_step_done = True
        ended, returns, lengths = map(parallel.to_host, (ended, returns, lengths))  # every process's lanes
        if self.mesh is not None:  # [D, T, N] -> [T, D, N], as a seed axis would be; the lanes are [D, N]
            ended, returns, lengths = (np.moveaxis(x, 0, 1) for x in (ended, returns, lengths))
        chex.assert_shape(ended, (self.chunk,) + self.carry.lanes.episode_length.shape)

        def episodes(ended, returns, lengths):
            return [
                Episode(
                    env_steps + (int(t) + 1) * env_steps_per_iteration(c),
                    float(plan.epsilon[t]),
                    float(returns[t, lane]),
                    int(lengths[t, lane]),
                )
                for t, lane in zip(*np.nonzero(ended[:done]))
            ]

        metrics = self.carry.metrics if plan.learn.any() else None
        if self.num_seeds is None:  # a mesh's [T, D, N] as [T, D * N]: every device's lanes, device by device
            flat = (x.reshape(self.chunk, -1) for x in (ended, returns, lengths))
            return state, buffer, metrics, done, float(plan.epsilon[done - 1]), episodes(*flat)
        per_run = [episodes(ended[:, k], returns[:, k], lengths[:, k]) for k in range(self.num_seeds)]
        metrics = [None] * self.num_seeds if metrics is None else unstack(metrics, self.num_seeds)
        return state, buffer, metrics, done, float(plan.epsilon[done - 1]), per_run

    def close(self) -> None:
        """Closes the envs once (the runs of a num_seeds program share this stepper, and each one closes it)."""
        for env in self.envs:
            env.close()
        self.envs = []
