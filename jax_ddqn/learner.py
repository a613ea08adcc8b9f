"""Double-DQN learner: targets (double or max), loss, the pure update step and the fused sample-and-update step."""

from __future__ import annotations

from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from jax_ddqn import replay
from jax_ddqn.config import Config, updates_per_iteration
from jax_ddqn.networks import make_network


class LearnerState(NamedTuple):
    params: chex.ArrayTree
    target_params: chex.ArrayTree
    opt_state: optax.OptState
    update_count: jax.Array  # [] int32: gradient updates applied
    rng: chex.PRNGKey


def double_q_targets(rewards, dones, q_next_online, q_next_target, gamma):
    """y = r + gamma * (1 - done) * Q_target(s', argmax_a Q_online(s', a)).

    rewards [B], dones [B] (bool or float), q_next_online [B, A], q_next_target [B, A] -> [B] float32;
    gamma a scalar or [B] (an n-step batch's discount_t, gamma^k).
    """
    chex.assert_rank([rewards, dones, q_next_online, q_next_target], [1, 1, 2, 2])
    chex.assert_equal_shape([q_next_online, q_next_target])
    chex.assert_equal_shape_prefix([rewards, dones, q_next_online], 1)
    best_next = jnp.argmax(q_next_online, axis=-1)  # [B]: online net selects
    q_eval = jnp.take_along_axis(q_next_target, best_next[:, None], axis=-1)[:, 0]  # [B]: target net scores
    not_done = 1.0 - jnp.asarray(dones, jnp.float32)
    return (jnp.asarray(rewards, jnp.float32) + gamma * not_done * q_eval).astype(jnp.float32)


def max_q_targets(rewards, dones, q_next_target, gamma):
    """y = r + gamma * (1 - done) * max_a Q_target(s', a): plain DQN, the target net both selects and scores.

    rewards [B], dones [B] (bool or float), q_next_target [B, A] -> [B] float32; gamma a scalar or [B].
    """
    chex.assert_rank([rewards, dones, q_next_target], [1, 1, 2])
    chex.assert_equal_shape_prefix([rewards, dones, q_next_target], 1)
    not_done = 1.0 - jnp.asarray(dones, jnp.float32)
    return (jnp.asarray(rewards, jnp.float32) + gamma * not_done * jnp.max(q_next_target, axis=-1)).astype(jnp.float32)


def huber(x: jax.Array, delta: float) -> jax.Array:
    abs_x = jnp.abs(x)
    quadratic = jnp.minimum(abs_x, delta)
    return 0.5 * quadratic**2 + delta * (abs_x - quadratic)


def global_norm(tree) -> jax.Array:
    """L2 norm over all leaves (optax renames its helper between releases we support)."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def lr_schedule(c: Config) -> optax.Schedule:
    """Staircase step decay, as torch's StepLR: lr * factor ** (update // period)."""
    return optax.exponential_decay(c.learning_rate, c.lr_decay_every_updates, c.lr_decay_factor, staircase=True)


def make_optimizer(c: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(lr_schedule(c), eps=c.adam_eps))


def update_target(online, target, update_count: jax.Array, c: Config):
    """Polyak step every `target_update_every_updates`, plus an optional periodic hard copy."""
    polyak = optax.incremental_update(online, target, c.target_tau)
    target = jax.tree.map(lambda p, t: jnp.where(update_count % c.target_update_every_updates == 0, p, t),
                          polyak, target)
    if c.target_hard_copy_every_updates:
        copy_now = update_count % c.target_hard_copy_every_updates == 0
        target = jax.tree.map(lambda p, t: jnp.where(copy_now, p, t), online, target)
    return target


class Learner(NamedTuple):
    """Pure functions bound to one static config; jit them (the trainer does)."""

    init: Callable  # (rng) -> LearnerState
    q_values: Callable  # (params, obs [B, C, H, W] uint8) -> [B, A]
    update: Callable  # (LearnerState, Batch) -> (LearnerState, metrics)
    act: Callable  # (params, obs, key, eps) -> actions [B] int32
    sample_and_update: Callable  # (LearnerState, ReplayState) -> (LearnerState, metrics): one update on a fresh batch
    learn: Callable  # (LearnerState, ReplayState) -> (LearnerState, metrics averaged over K updates)


def make_learner(c: Config, n_actions: int) -> Learner:
    network = make_network(c.architecture, n_actions, c.conv_impl, c.compute_dtype, dueling=c.dueling,
                           noisy=c.noisy, noisy_sigma0=c.noisy_sigma0)
    optimizer = make_optimizer(c)
    schedule = lr_schedule(c)
    num_updates, _ = updates_per_iteration(c)

    def init(rng: chex.PRNGKey) -> LearnerState:
        rng, init_rng = jax.random.split(rng)
        params = network.init(init_rng, jnp.zeros((1,) + c.obs_shape, jnp.uint8))
        return LearnerState(params, params, optimizer.init(params), jnp.zeros((), jnp.int32), rng)

    def loss_fn(params, target_params, batch: replay.Batch, noise_key):
        # Noisy nets: independent noise for the online net at s, at s' and for the target net (None: no noise).
        k_tm1, k_t, k_target = jax.random.split(noise_key, 3) if c.noisy else (None, None, None)
        q_tm1 = network.apply(params, batch.obs_tm1, k_tm1)  # [B, A]
        q_t_target = network.apply(target_params, batch.obs_t, k_target)  # [B, A]
        if c.target == "max":
            target = max_q_targets(rewards=batch.reward_t, dones=batch.done_t, q_next_target=q_t_target,
                                   gamma=batch.discount_t)
        else:
            q_t = network.apply(jax.lax.stop_gradient(params), batch.obs_t, k_t)  # [B, A]: online net selects
            target = double_q_targets(rewards=batch.reward_t, dones=batch.done_t, q_next_online=q_t,
                                      q_next_target=q_t_target, gamma=batch.discount_t)
        target = jax.lax.stop_gradient(target)
        q_taken = jnp.take_along_axis(q_tm1, batch.action_tm1[:, None], axis=-1)[:, 0]  # [B]
        td = target - q_taken
        weight = batch.mask / jnp.maximum(batch.mask.sum(), 1.0)
        loss = jnp.sum(weight * huber(td, c.huber_delta))
        aux = dict(td_abs=jnp.sum(weight * jnp.abs(td)), q_taken=jnp.sum(weight * q_taken),
                   target=jnp.sum(weight * target))
        return loss, aux

    def update(state: LearnerState, batch: replay.Batch):
        chex.assert_rank(batch.obs_tm1, 4)
        chex.assert_type([batch.obs_tm1, batch.obs_t, batch.action_tm1], [jnp.uint8, jnp.uint8, jnp.int32])
        rng, noise_key = jax.random.split(state.rng) if c.noisy else (state.rng, None)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state.target_params, batch,
                                                                       noise_key)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        update_count = state.update_count + 1
        target_params = update_target(params, state.target_params, update_count, c)
        metrics = dict(loss=loss, grad_norm=global_norm(grads), lr=schedule(state.update_count), **aux)
        return LearnerState(params, target_params, opt_state, update_count, rng), metrics

    def act(params, obs, key, eps):
        noise_key = None
        if c.noisy:  # fresh weight noise at every acting step, shared by the lanes
            key, noise_key = jax.random.split(key)
        q = network.apply(params, obs, noise_key)
        greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
        k_explore, k_action = jax.random.split(key)
        explore = jax.random.uniform(k_explore, greedy.shape) < eps
        random_action = jax.random.randint(k_action, greedy.shape, 0, n_actions, jnp.int32)
        return jnp.where(explore, random_action, greedy)

    def sample_and_update(state: LearnerState, buffer: replay.ReplayState):
        rng, sample_rng = jax.random.split(state.rng)
        batch = replay.sample(buffer, sample_rng, c.batch_size, c.frame_stack, n_step=c.n_step, gamma=c.gamma)
        return update(state._replace(rng=rng), batch)

    def learn(state: LearnerState, buffer: replay.ReplayState):
        """`num_updates` updates on batches sampled inside jit: Python pays once per K updates.

        The buffer is read-only here and `add` is its own donated call: fused into one
        program, XLA copied the whole buffer on every call to keep the in-place add safe.
        A `lax.scan` compiles the update once and, at the default's K=8, ran faster than
        the same updates unrolled (benchmarks/throughput.py, "unrolled K=8"); XLA:CPU's own
        convolutions run far slower inside a while-loop body, so with those it is unrolled.
        """
        unroll = num_updates if c.conv_impl == "xla" else 1
        state, metrics = jax.lax.scan(lambda s, _: sample_and_update(s, buffer), state,
                                      length=num_updates, unroll=unroll)
        return state, jax.tree.map(jnp.mean, metrics)

    return Learner(init=init, q_values=network.apply, update=update, act=act,
                   sample_and_update=sample_and_update, learn=learn)
