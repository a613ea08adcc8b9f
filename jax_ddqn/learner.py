"""The learner: targets (double, max, Munchausen; QR-DQN's quantiles), losses (HL-Gauss's too), the pure update,
sample-and-update."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from jax_ddqn import augment, hl_gauss, horizon, prioritized, replay, resets
from jax_ddqn.config import Config, updates_per_iteration, window_steps
from jax_ddqn.networks import make_network


class LearnerState(NamedTuple):
    params: chex.ArrayTree
    target_params: chex.ArrayTree
    opt_state: optax.OptState
    update_count: jax.Array  # [] int32: gradient updates applied
    rng: chex.PRNGKey
    averaged_params: chex.ArrayTree | None = None  # Polyak average of params (config policy_average_tau); else None


def policy_params(state: LearnerState, policy: str) -> chex.ArrayTree:
    """The params a policy (config act_policy, eval_policy, second_eval_policy) plays: online or averaged."""
    return state.averaged_params if policy == "averaged" else state.params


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
    return _bootstrapped(rewards, dones, q_eval, gamma)


def max_q_targets(rewards, dones, q_next_target, gamma):
    """y = r + gamma * (1 - done) * max_a Q_target(s', a): plain DQN, the target net both selects and scores.

    rewards [B], dones [B] (bool or float), q_next_target [B, A] -> [B] float32; gamma a scalar or [B].
    """
    chex.assert_rank([rewards, dones, q_next_target], [1, 1, 2])
    chex.assert_equal_shape_prefix([rewards, dones, q_next_target], 1)
    return _bootstrapped(rewards, dones, jnp.max(q_next_target, axis=-1), gamma)


MUNCHAUSEN_LOG_PI_MIN = -1.0  # the paper's l0: a bonus below this is clipped (tau log pi is unbounded below)


def munchausen_targets(rewards, dones, actions, q_target_tm1, q_next_target, gamma, alpha, tau):
    """y = r + alpha * clip(tau log pi(a|s), -1, 0) + gamma * (1 - done) * tau logsumexp(Q_target(s') / tau).

    Munchausen DQN (Vieillard et al. 2020): pi = softmax(Q_target / tau) is the target net's soft policy, the
    bonus rewards the action taken by how likely that policy was to take it (an implicit KL penalty between
    successive policies, which is what damps a policy that swings between updates), and the bootstrap is the
    soft value sum_a' pi(a'|s') (Q_target(s', a') - tau log pi(a'|s')), written as tau * logsumexp. The clip at -1
    is the paper's l0 (Acme's and Dopamine's clip_value_min). With an n-step batch the bonus is the first
    action's only, added once to the summed reward, as Acme does; terminals keep it.

    rewards [B], dones [B] (bool or float), actions [B] int (taken at s), q_target_tm1 [B, A] (target net at s),
    q_next_target [B, A] (target net at s') -> [B] float32; gamma a scalar or [B].
    """
    chex.assert_rank([rewards, dones, actions, q_target_tm1, q_next_target], [1, 1, 1, 2, 2])
    chex.assert_equal_shape([q_target_tm1, q_next_target])
    chex.assert_equal_shape_prefix([rewards, dones, actions, q_target_tm1], 1)
    scaled_log_pi = tau * jax.nn.log_softmax(q_target_tm1 / tau, axis=-1)  # [B, A]
    bonus = jnp.clip(jnp.take_along_axis(scaled_log_pi, actions[:, None], axis=-1)[:, 0], MUNCHAUSEN_LOG_PI_MIN, 0.0)
    soft_value = tau * jax.nn.logsumexp(q_next_target / tau, axis=-1)  # [B]
    return _bootstrapped(jnp.asarray(rewards, jnp.float32) + alpha * bonus, dones, soft_value, gamma)


def quantile_midpoints(num_quantiles: int) -> jax.Array:
    """tau_i = (2i - 1) / 2N for i = 1..N, [N] float32: the quantile levels QR-DQN's N outputs learn (Dabney et al.
    2018, Lemma 2: the midpoints of N equal bins minimise the 1-Wasserstein distance to the true distribution)."""
    i = jnp.arange(1, num_quantiles + 1, dtype=jnp.float32)
    return (2 * i - 1) / (2 * num_quantiles)


def double_quantile_targets(rewards, dones, theta_next_online, theta_next_target, gamma):
    """y_j = r + gamma * (1 - done) * theta_target(s', a*)_j with a* = argmax_a mean_i theta_online(s', a, i).

    Double DQN's rule carried over to QR-DQN: the online net selects by its Q (the mean of its quantiles), the
    target net's N quantiles at that action are the target distribution's samples. rewards [B], dones [B] (bool or
    float), theta_next_online [B, A, N], theta_next_target [B, A, N] -> [B, N] float32; gamma a scalar or [B].
    """
    chex.assert_rank([rewards, dones, theta_next_online, theta_next_target], [1, 1, 3, 3])
    chex.assert_equal_shape([theta_next_online, theta_next_target])
    chex.assert_equal_shape_prefix([rewards, dones, theta_next_online], 1)
    best_next = jnp.argmax(jnp.mean(theta_next_online, axis=-1), axis=-1)  # [B]: online net selects
    theta_eval = jnp.take_along_axis(theta_next_target, best_next[:, None, None], axis=1)[:, 0]  # [B, N]
    column = lambda x: jnp.asarray(x, jnp.float32)[..., None]  # noqa: E731  ([B] or a scalar, against [B, N])
    return _bootstrapped(column(rewards), column(dones), theta_eval, column(gamma))


def max_quantile_targets(rewards, dones, theta_next_target, gamma):
    """QR-DQN as Dopamine builds it: the target net both selects (by its mean) and gives the quantiles.

    rewards [B], dones [B], theta_next_target [B, A, N] -> [B, N] float32; gamma a scalar or [B].
    """
    return double_quantile_targets(rewards, dones, theta_next_target, theta_next_target, gamma)


def quantile_huber_loss(theta, target, kappa):
    """Per item sum_i mean_j |tau_i - 1{u_ij < 0}| huber_kappa(u_ij) / kappa, with u_ij = target_j - theta_i.

    QR-DQN's loss (Dabney et al. 2018, eq. 10): theta [B, N], the predicted quantiles of the action taken, at the
    midpoints tau; target [B, M], the target distribution's samples (the caller stops their gradient) -> [B]
    float32. Summed over the predicted quantiles i and averaged over the target samples j, Dopamine's reduction;
    divided by kappa as the paper and Dopamine's IQN write it (its JAX QR-DQN does not: the same at kappa 1).
    """
    chex.assert_rank([theta, target], 2)
    chex.assert_equal_shape_prefix([theta, target], 1)
    tau = quantile_midpoints(theta.shape[-1])  # [N]
    u = target[:, None, :] - theta[:, :, None]  # [B, N, M]: every target sample against every quantile
    weight = jnp.abs(tau[None, :, None] - (u < 0).astype(jnp.float32))  # [B, N, M]: tau above, 1 - tau below
    return jnp.sum(jnp.mean(weight * huber(u, kappa) / kappa, axis=-1), axis=-1)


def _bootstrapped(rewards, dones, next_value, gamma):
    """r + gamma * (1 - done) * next_value [B], the tail the target rules share."""
    not_done = 1.0 - jnp.asarray(dones, jnp.float32)
    return (jnp.asarray(rewards, jnp.float32) + gamma * not_done * next_value).astype(jnp.float32)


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


def hard_copy_due(update_count: jax.Array, c: Config) -> jax.Array:
    """[] bool: whether the update numbered `update_count` ends with the online net copied whole into the target
    (a tau-1 update, or the extra hard copy): where adam_restart_on_sync restarts Adam."""
    due = jnp.zeros((), bool)
    if c.target_tau == 1.0:
        due = update_count % c.target_update_every_updates == 0
    if c.target_hard_copy_every_updates:
        due = due | (update_count % c.target_hard_copy_every_updates == 0)
    return due


def restart_if_due(
    due: jax.Array, optimizer: optax.GradientTransformation, opt_state: optax.OptState, params: chex.ArrayTree
) -> optax.OptState:
    """`optimizer.init(params)` (moments zero, counts 0) where `due`, else `opt_state`, under `lax.cond` as
    `reset_if_due`: the other updates skip the init."""
    return jax.lax.cond(due, lambda o: optimizer.init(params), lambda o: o, opt_state)


def update_target(online, target, update_count: jax.Array, c: Config):
    """Polyak step every `target_update_every_updates`, plus an optional periodic hard copy."""
    polyak = optax.incremental_update(online, target, c.target_tau)
    target = jax.tree.map(
        lambda p, t: jnp.where(update_count % c.target_update_every_updates == 0, p, t), polyak, target
    )
    if c.target_hard_copy_every_updates:
        copy_now = update_count % c.target_hard_copy_every_updates == 0
        target = jax.tree.map(lambda p, t: jnp.where(copy_now, p, t), online, target)
    return target


class Learner(NamedTuple):
    """Pure functions bound to one static config; jit them (the trainer does)."""

    init: Callable  # (rng) -> LearnerState
    q_values: Callable  # (params, obs [B, C, H, W] uint8) -> [B, A]
    update: Callable  # (LearnerState, Batch, is_weight [B] or None) -> (LearnerState, metrics)
    act: Callable  # (params, obs, key, eps) -> actions [B] int32
    sample_and_update: Callable  # (LearnerState, ReplayState) -> (LearnerState, ReplayState, metrics): one update
    learn: Callable  # (LearnerState, ReplayState) -> (LearnerState, ReplayState, metrics averaged over K updates)


def make_learner(c: Config, n_actions: int, data_axis: str | None = None) -> Learner:
    """The learner's pure functions; with `data_axis`, for use inside `shard_map` over that mesh axis.

    There each device passes its own slice of the global batch, and an update is the one-device update
    on the devices' slices concatenated: the loss's normalisation, the gradient (before the clip and
    Adam, so every device applies the same step) and the logged metrics are summed over `data_axis`,
    and PER's weights share the global batch's normalisation. The shard_map must not check replication
    (`parallel.shard_map`): with the check on, JAX's autodiff already sums a replicated parameter's
    gradient over the devices, and the sum here would count it D times.
    """
    psum, pmin = _over(data_axis, jax.lax.psum), _over(data_axis, jax.lax.pmin)
    network = make_network(
        c.architecture,
        n_actions,
        c.conv_impl,
        dueling=c.dueling,
        noisy=c.noisy,
        noisy_sigma0=c.noisy_sigma0,
        layer_norm=c.layer_norm,
        num_atoms={"quantile": c.num_quantiles, "hl_gauss": c.hl_gauss_bins}.get(c.head, 0),
    )
    edges = hl_gauss.bin_edges(c.hl_gauss_min, c.hl_gauss_max, c.hl_gauss_bins)
    sigma = c.hl_gauss_sigma_ratio * (c.hl_gauss_max - c.hl_gauss_min) / c.hl_gauss_bins
    optimizer = make_optimizer(c)
    schedule = lr_schedule(c)
    num_updates, _ = updates_per_iteration(c)
    # Beta reaches 1 at the run's last update. A resume that raises total_env_steps stretches the schedule,
    # so beta steps back down at the resume and climbs again to 1 at the new end. On D devices an update follows
    # env_steps_per_update agent steps of each device's (updates_per_env_step updates follow each one).
    learning_steps = (c.total_env_steps - c.warmup_env_steps) * c.updates_per_env_step
    total_updates = max(1, learning_steps // (c.env_steps_per_update * c.num_devices))

    def fresh_params(key: chex.PRNGKey) -> chex.ArrayTree:
        return network.init(key, jnp.zeros((1,) + c.obs_shape, jnp.uint8))

    def init(rng: chex.PRNGKey) -> LearnerState:
        rng, init_rng = jax.random.split(rng)
        params = fresh_params(init_rng)
        averaged = params if c.policy_average_tau else None
        return LearnerState(params, params, optimizer.init(params), jnp.zeros((), jnp.int32), rng, averaged)

    def reset(params, target_params, opt_state, rng: chex.PRNGKey, update_count: jax.Array):
        """resets.py's reset of the online and target nets (each toward its own fresh draw) and the optimizer; the
        draws' key is `rng` folded with the update count, so the state's own stream is left as it is."""
        online_key, target_key = jax.random.split(jax.random.fold_in(rng, update_count))
        keep = resets.encoder_mask(params)
        params = resets.shrink_and_perturb(params, fresh_params(online_key), keep, c.reset_shrink)
        target_params = resets.shrink_and_perturb(target_params, fresh_params(target_key), keep, c.reset_shrink)
        return params, target_params, resets.reset_optimizer_state(optimizer, opt_state, params, keep)

    def reset_if_due(params, target_params, opt_state, update_count: jax.Array, rng: chex.PRNGKey):
        """`reset` after every reset_every_updates-th update, under `lax.cond`: the other updates skip its work."""
        due = update_count % c.reset_every_updates == 0
        keep_all = lambda p, t, o, *_: (p, t, o)  # noqa: E731
        return jax.lax.cond(due, reset, keep_all, params, target_params, opt_state, rng, update_count)

    def weighted_loss(per_item, td, q_taken, target, batch: replay.Batch, is_weight):
        """The masked mean of `per_item` [B] over the global batch, PER-weighted, and the logged means."""
        weight = batch.mask / jnp.maximum(psum(batch.mask.sum()), 1.0)  # the global batch's mean
        aux = dict(
            td_abs=jnp.sum(weight * jnp.abs(td)), q_taken=jnp.sum(weight * q_taken), target=jnp.sum(weight * target)
        )
        if is_weight is not None:  # PER's importance weights scale the loss only, not the logged means above
            weight = weight * is_weight
        return jnp.sum(weight * per_item), aux

    def quantile_loss_fn(params, target_params, batch: replay.Batch, noise_key, is_weight):
        """loss_fn for the quantile head: the quantile Huber loss of theta(s, a) against the target quantiles."""
        k_tm1, k_t, k_target = jax.random.split(noise_key, 3) if c.noisy else (None, None, None)
        theta_tm1 = network.apply(params, batch.obs_tm1, k_tm1)  # [B, A, N]
        theta_t_target = network.apply(target_params, batch.obs_t, k_target)  # [B, A, N]
        if c.target == "max":
            target = max_quantile_targets(batch.reward_t, batch.done_t, theta_t_target, batch.discount_t)
        else:
            theta_t = network.apply(jax.lax.stop_gradient(params), batch.obs_t, k_t)  # [B, A, N]: online selects
            target = double_quantile_targets(batch.reward_t, batch.done_t, theta_t, theta_t_target, batch.discount_t)
        target = jax.lax.stop_gradient(target)  # [B, N]
        theta_taken = jnp.take_along_axis(theta_tm1, batch.action_tm1[:, None, None], axis=1)[:, 0]  # [B, N]
        per_item = quantile_huber_loss(theta_taken, target, c.quantile_kappa)  # [B]
        q_taken, q_target = jnp.mean(theta_taken, axis=-1), jnp.mean(target, axis=-1)  # [B]: the means, logged
        loss, aux = weighted_loss(per_item, q_target - q_taken, q_taken, q_target, batch, is_weight)
        # PER's priority reads |td|: here each item's quantile loss, as Dopamine's QR-DQN prioritises.
        return loss, (aux, per_item)

    def q_of(out: jax.Array) -> jax.Array:
        """[B, A] Q-values from the network's outputs: the scalar head's as they are, the mean of the quantile
        head's N quantiles per action, the mean of the histogram head's K bins per action."""
        if c.head == "quantile":
            return jnp.mean(out, axis=-1)
        if c.head == "hl_gauss":
            return hl_gauss.histogram_mean(out, edges)
        return out

    def loss_fn(params, target_params, batch: replay.Batch, noise_key, is_weight):
        """The masked mean loss and (logged means, td [B]). The scalar and histogram heads share the target rules,
        over Q-values (the histogram's means); the histogram head's loss is HL-Gauss's cross-entropy, its PER
        priority the scalar head's |td|."""
        if c.head == "quantile":
            return quantile_loss_fn(params, target_params, batch, noise_key, is_weight)
        # Noisy nets: independent noise for the online net at s, at s' and for the target net (None: no noise).
        k_tm1, k_t, k_target = jax.random.split(noise_key, 3) if c.noisy else (None, None, None)
        out_tm1 = network.apply(params, batch.obs_tm1, k_tm1)  # [B, A], or the histogram's logits [B, A, K]
        q_tm1 = q_of(out_tm1)  # [B, A]
        q_t_target = q_of(network.apply(target_params, batch.obs_t, k_target))  # [B, A]
        if c.target == "max":
            target = max_q_targets(
                rewards=batch.reward_t, dones=batch.done_t, q_next_target=q_t_target, gamma=batch.discount_t
            )
        elif c.target == "munchausen":
            target = munchausen_targets(
                rewards=batch.reward_t,
                dones=batch.done_t,
                actions=batch.action_tm1,
                q_target_tm1=network.apply(target_params, batch.obs_tm1, k_target),
                q_next_target=q_t_target,
                gamma=batch.discount_t,
                alpha=c.munchausen_alpha,
                tau=c.munchausen_tau,
            )
        else:
            q_t = q_of(network.apply(jax.lax.stop_gradient(params), batch.obs_t, k_t))  # [B, A]: online net selects
            target = double_q_targets(
                rewards=batch.reward_t,
                dones=batch.done_t,
                q_next_online=q_t,
                q_next_target=q_t_target,
                gamma=batch.discount_t,
            )
        target = jax.lax.stop_gradient(target)
        q_taken = jnp.take_along_axis(q_tm1, batch.action_tm1[:, None], axis=-1)[:, 0]  # [B]
        td = target - q_taken
        if c.head == "hl_gauss":  # the action taken's logits against the target spread over the bins
            logits_taken = jnp.take_along_axis(out_tm1, batch.action_tm1[:, None, None], axis=1)[:, 0]  # [B, K]
            per_item = hl_gauss.cross_entropy(logits_taken, hl_gauss.target_probs(target, edges, sigma))
        else:
            per_item = huber(td, c.huber_delta)
        loss, aux = weighted_loss(per_item, td, q_taken, target, batch, is_weight)
        return loss, (aux, td)

    def weighted_update(state: LearnerState, batch: replay.Batch, is_weight: jax.Array | None):
        """`update` with the loss weighted per item by `is_weight` [B] (None: unweighted); also returns td [B]."""
        chex.assert_rank(batch.obs_tm1, 4)
        chex.assert_type([batch.obs_tm1, batch.obs_t, batch.action_tm1], [jnp.uint8, jnp.uint8, jnp.int32])
        rng, noise_key = jax.random.split(state.rng) if c.noisy else (state.rng, None)
        (loss, (aux, td)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.target_params, batch, noise_key, is_weight
        )
        # Each device's terms of the global sums, summed: every device then takes the same optimizer step.
        loss, aux, grads = psum((loss, aux, grads))
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        update_count = state.update_count + 1
        target_params = update_target(params, state.target_params, update_count, c)
        if c.adam_restart_on_sync:
            opt_state = restart_if_due(hard_copy_due(update_count, c), optimizer, opt_state, params)
        if c.reset_every_updates:
            params, target_params, opt_state = reset_if_due(params, target_params, opt_state, update_count, rng)
        averaged = state.averaged_params
        if c.policy_average_tau:
            averaged = optax.incremental_update(params, averaged, c.policy_average_tau)
        metrics = dict(loss=loss, grad_norm=global_norm(grads), lr=schedule(state.update_count), **aux)
        return LearnerState(params, target_params, opt_state, update_count, rng, averaged), metrics, td

    def update(state: LearnerState, batch: replay.Batch, is_weight: jax.Array | None = None):
        state, metrics, _ = weighted_update(state, batch, is_weight)
        return state, metrics

    def q_values(params, obs, noise_key=None):
        """[B, A]: the head's Q-values (`q_of`), as acting and evaluation read them."""
        return q_of(network.apply(params, obs, noise_key))

    def act(params, obs, key, eps):
        noise_key = None
        if c.noisy:  # fresh weight noise at every acting step, shared by the lanes
            key, noise_key = jax.random.split(key)
        q = q_values(params, obs, noise_key)
        greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
        k_explore, k_action = jax.random.split(key)
        explore = jax.random.uniform(k_explore, greedy.shape) < eps
        random_action = jax.random.randint(k_action, greedy.shape, 0, n_actions, jnp.int32)
        return jnp.where(explore, random_action, greedy)

    def beta(update_count: jax.Array) -> jax.Array:
        """PER's importance-weight exponent: per_beta_start at the first update, linear to 1 at the last."""
        progress = jnp.minimum(1.0, update_count.astype(jnp.float32) / total_updates)
        return jnp.float32(c.per_beta_start) + (1.0 - c.per_beta_start) * progress

    def shifted(batch: replay.Batch, shift_key: chex.PRNGKey | None) -> replay.Batch:
        """DrQ's random shift of obs_tm1 and obs_t, each with its own shifts (no key: the batch as sampled)."""
        if shift_key is None:
            return batch
        k_tm1, k_t = jax.random.split(shift_key)
        return batch._replace(
            obs_tm1=augment.random_shift(k_tm1, batch.obs_tm1, c.augment_pad),
            obs_t=augment.random_shift(k_t, batch.obs_t, c.augment_pad),
        )

    def horizon_now(update_count: jax.Array) -> horizon.Horizon | None:
        """The annealed n-step and gamma of the next update (None: the config's, throughout)."""
        return horizon.horizon_at(c, update_count) if c.anneal_horizon_updates else None

    def windows(now: horizon.Horizon | None) -> dict:
        """The replay samplers' n-step window arguments at horizon `now`."""
        if now is None:
            return dict(n_step=c.n_step, gamma=c.gamma)
        return dict(n_step=window_steps(c), gamma=now.gamma, horizon=now.n_step)

    def with_horizon(metrics: dict, now: horizon.Horizon | None) -> dict:
        if now is None:
            return metrics
        return dict(metrics, horizon_n_step=now.n_step.astype(jnp.float32), horizon_gamma=now.gamma)

    def prioritized_sample_and_update(
        state: LearnerState,
        buffer: replay.ReplayState,
        sample_rng: chex.PRNGKey,
        shift_key: chex.PRNGKey | None,
        now: horizon.Horizon | None,
    ):
        batch, leaves = replay.sample_prioritized(buffer, sample_rng, c.batch_size, c.frame_stack, **windows(now))
        batch = shifted(batch, shift_key)
        drawn = prioritized.get(buffer.priority, leaves)  # [B]
        per_beta = beta(state.update_count)
        # Only an empty tree draws zero priorities (all masked): weights of 1 keep that batch finite.
        positive = jnp.where(drawn > 0, drawn, 1.0)
        # Normalised by the global batch's smallest priority (an empty shard's stand-in 1s count too: only before
        # warmup fills it); on one device, the batch's own.
        is_weight = prioritized.importance_weights(positive, per_beta, smallest=pmin(jnp.min(positive)))
        new_state, metrics, td = weighted_update(state, batch, is_weight)
        # Masked items keep their priority; a transition drawn twice has one td, so one value lands.
        new_priority = jnp.where(batch.mask > 0, (jnp.abs(td) + c.per_eps) ** c.per_alpha, drawn).astype(jnp.float32)
        buffer = buffer._replace(
            priority=prioritized.update(buffer.priority, leaves, new_priority),
            max_priority=jnp.maximum(buffer.max_priority, jnp.max(jnp.where(batch.mask > 0, new_priority, 0.0))),
        )
        metrics = dict(metrics, per_beta=per_beta, is_weight_min=pmin(jnp.min(is_weight)))
        return new_state, buffer, metrics

    def sample_and_update(state: LearnerState, buffer: replay.ReplayState):
        rng, sample_rng = jax.random.split(state.rng)
        state = state._replace(rng=rng)
        if data_axis is not None:  # each device draws its own batch; state.rng (and noisy nets' noise) stays shared
            sample_rng = jax.random.fold_in(sample_rng, jax.lax.axis_index(data_axis))
        # Split only with augmentation on: off, every key is the one drawn before augmentation existed. After the
        # fold_in, so each device shifts its own batch its own way.
        sample_rng, shift_key = jax.random.split(sample_rng) if c.augment_pad else (sample_rng, None)
        now = horizon_now(state.update_count)  # the update about to run's, for either sampler
        if c.per_alpha > 0:
            state, buffer, metrics = prioritized_sample_and_update(state, buffer, sample_rng, shift_key, now)
        else:
            batch = replay.sample(buffer, sample_rng, c.batch_size, c.frame_stack, **windows(now))
            state, metrics, _ = weighted_update(state, shifted(batch, shift_key), None)
        return state, buffer, with_horizon(metrics, now)

    def learn(state: LearnerState, buffer: replay.ReplayState):
        """`num_updates` updates on batches sampled inside jit: Python pays once per K updates.

        Only the sum tree and its running max change (prioritized replay; uniform replay
        returns the buffer as given), so only they ride in the scan's carry: the frames
        stay a closed-over read-only operand, never a loop-carried copy. The caller should
        donate the buffer: a jitted function that returns an input undonated copies it.
        `add` is its own donated call: fused into one program, XLA copied the whole buffer
        on every call to keep the in-place add safe. A `lax.scan` compiles the update once
        and, at the default's K=8, ran faster than the same updates unrolled
        (benchmarks/throughput.py, "unrolled K=8"); XLA:CPU's own convolutions run far
        slower inside a while-loop body, so with those it is unrolled.
        """

        def one_update(carry, _):
            state, (priority, max_priority) = carry
            state, after, metrics = sample_and_update(
                state, buffer._replace(priority=priority, max_priority=max_priority)
            )
            return (state, (after.priority, after.max_priority)), metrics

        unroll = num_updates if c.conv_impl == "xla" else 1
        (state, (priority, max_priority)), metrics = jax.lax.scan(
            one_update, (state, (buffer.priority, buffer.max_priority)), length=num_updates, unroll=unroll
        )
        return state, buffer._replace(priority=priority, max_priority=max_priority), jax.tree.map(jnp.mean, metrics)

    return Learner(
        init=init, q_values=q_values, update=update, act=act, sample_and_update=sample_and_update, learn=learn
    )


def _over(data_axis: str | None, collective: Callable) -> Callable:
    """`collective` (lax.psum, lax.pmin) over `data_axis` applied to a pytree; on one device, the identity."""
    if data_axis is None:
        return lambda tree: tree
    return partial(collective, axis_name=data_axis)
