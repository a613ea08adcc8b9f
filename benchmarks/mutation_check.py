"""Apply each plausible wrong implementation to a copy of the tree and run the test that must catch it.

Every row is one bug: a one-line edit of the package and the test(s) that must fail with it in. The script copies
the tracked and untracked (not ignored) files to a scratch folder, applies one edit at a time, runs pytest on the
named tests, and records whether they failed (caught) or passed (missed). A mutation whose text no longer occurs
exactly once is reported as stale rather than silently skipped. Writes docs/update-tests.md.

    python benchmarks/mutation_check.py              # every mutation (about 30 pytest runs)
    python benchmarks/mutation_check.py --only clip  # the mutations whose name contains "clip"
    python benchmarks/mutation_check.py --only Munchausen --add  # those rows run and merged into the page
    python benchmarks/mutation_check.py --from-json  # runs nothing: the page again from its JSON
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jax_ddqn.machine import describe, machine_info  # noqa: E402

DEFAULT_OUT = str(ROOT / "docs" / "update-tests.md")
REF = "tests/test_update_reference.py::"
EXT = "tests/test_extensions.py::"
PER = "tests/test_prioritized_replay.py::"
RST = "tests/test_resets.py::"
HOR = "tests/test_horizon.py::"
AVG = "tests/test_policy_average.py::"
QNT = "tests/test_quantile.py::"
HLG = "tests/test_hl_gauss.py::"


class Mutation(NamedTuple):
    name: str  # the wrong implementation, as a reviewer would name it
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


MUTATIONS = [
    Mutation(
        "online and target nets swapped in the double-Q target",
        "jax_ddqn/learner.py",
        "q_next_online=q_t,\n                q_next_target=q_t_target,",
        "q_next_online=q_t_target,\n                q_next_target=q_t,",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "q_t (the online selection) computed from obs_tm1",
        "jax_ddqn/learner.py",
        "q_t = q_of(network.apply(jax.lax.stop_gradient(params), batch.obs_t, k_t))",
        "q_t = q_of(network.apply(jax.lax.stop_gradient(params), batch.obs_tm1, k_t))",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "the greedy action gathered instead of the action taken",
        "jax_ddqn/learner.py",
        "jnp.take_along_axis(q_tm1, batch.action_tm1[:, None], axis=-1)",
        "jnp.take_along_axis(q_tm1, jnp.argmax(q_tm1, axis=-1)[:, None], axis=-1)",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "MSE instead of Huber",
        "jax_ddqn/learner.py",
        "per_item = huber(td, c.huber_delta)",
        "per_item = 0.5 * td**2",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "masked mean divided by B instead of the mask's sum",
        "jax_ddqn/learner.py",
        "weight = batch.mask / jnp.maximum(psum(batch.mask.sum()), 1.0)",
        "weight = batch.mask / batch.mask.shape[0]",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "gradient clipping removed",
        "jax_ddqn/learner.py",
        "optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(",
        "optax.chain(optax.adam(",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "Adam at the base lr, the schedule ignored",
        "jax_ddqn/learner.py",
        "optax.adam(lr_schedule(c), eps=c.adam_eps)",
        "optax.adam(c.learning_rate, eps=c.adam_eps)",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "lr metric one update ahead of the step Adam applied",
        "jax_ddqn/learner.py",
        "lr=schedule(state.update_count)",
        "lr=schedule(state.update_count + 1)",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "Polyak step drops (1 - tau) * target",
        "jax_ddqn/learner.py",
        "polyak = optax.incremental_update(online, target, c.target_tau)",
        "polyak = jax.tree.map(lambda p: c.target_tau * p, online)",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "target update counted before the increment (hard copy one update early)",
        "jax_ddqn/learner.py",
        "target_params = update_target(params, state.target_params, update_count, c)",
        "target_params = update_target(params, state.target_params, state.update_count, c)",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "gamma dropped from the bootstrap",
        "jax_ddqn/learner.py",
        "return (jnp.asarray(rewards, jnp.float32) + gamma * not_done * next_value)",
        "return (jnp.asarray(rewards, jnp.float32) + not_done * next_value)",
        (REF + "test_update_matches_the_reference_over_several_steps",),
    ),
    Mutation(
        "learn's K updates all draw one batch (rng not carried)",
        "jax_ddqn/learner.py",
        "state = state._replace(rng=rng)",
        "state = state._replace(rng=state.rng)",
        (REF + "test_learn_advances_the_rng_once_per_update",),
    ),
    Mutation(
        "rewards clipped to [0, 1]",
        "jax_ddqn/envs.py",
        "xp.clip(reward, -1.0, 1.0)",
        "xp.clip(reward, 0.0, 1.0)",
        ("tests/test_replay.py::test_sampled_actions_rewards_and_terminals_are_what_the_env_produced",),
    ),
    Mutation(
        "done_t read one slot late (done[t+1])",
        "jax_ddqn/replay.py",
        "done_t=state.done[(bootstrap - 1) % slots, lane]",
        "done_t=state.done[bootstrap % slots, lane]",
        ("tests/test_replay.py::test_sampled_actions_rewards_and_terminals_are_what_the_env_produced",),
    ),
    Mutation(
        "action_tm1 taken from the next slot",
        "jax_ddqn/replay.py",
        "action_tm1=state.action[t, lane]",
        "action_tm1=state.action[(t + 1) % slots, lane]",
        ("tests/test_replay.py::test_sampled_actions_rewards_and_terminals_are_what_the_env_produced",),
    ),
    Mutation(
        "uniform sampler draws lane 0 only",
        "jax_ddqn/replay.py",
        "lanes_drawn = jax.random.randint(k_lane, shape, 0, lanes)",
        "lanes_drawn = jnp.zeros(shape, jnp.int32)",
        ("tests/test_replay.py::test_uniform_sampling_is_uniform_over_valid_transitions",),
    ),
    Mutation(
        "restore keeps the template's optimizer state",
        "jax_ddqn/checkpoint.py",
        "return jax.tree.map(jax.numpy.asarray, restored)",
        "return jax.tree.map(jax.numpy.asarray, restored._replace(opt_state=jax.device_get(template.opt_state)))",
        ("tests/test_reliability.py::test_checkpoint_round_trip_returns_the_state_that_was_saved",),
    ),
    Mutation(
        "restore keeps the template's target params and rng",
        "jax_ddqn/checkpoint.py",
        "return jax.tree.map(jax.numpy.asarray, restored)",
        "return jax.tree.map(jax.numpy.asarray, restored._replace(target_params=jax.device_get("
        "template.target_params), rng=jax.device_get(template.rng)))",
        ("tests/test_reliability.py::test_checkpoint_round_trip_returns_the_state_that_was_saved",),
    ),
    Mutation(
        "replay loaded with allow_pickle=True",
        "jax_ddqn/checkpoint.py",
        'np.load(ckpt / "replay.npz", allow_pickle=False)',
        'np.load(ckpt / "replay.npz", allow_pickle=True)',
        ("tests/test_reliability.py::test_loading_refuses_a_pickled_replay_and_never_runs_it",),
    ),
    Mutation(
        "skip-and-continue keeps the non-finite learner",
        "jax_ddqn/loop.py",
        "run.state._replace(learner=run.last_finite)",
        "run.state._replace(learner=run.state.learner)",
        ("tests/test_reliability.py::test_nonfinite_without_stop_rolls_back_and_finishes",),
    ),
    Mutation(
        "resume restarts the update count",
        "jax_ddqn/run_dir.py",
        "state = checkpoint.restore_learner(ckpts[-1], state)",
        "state = checkpoint.restore_learner(ckpts[-1], state)._replace(update_count=state.update_count)",
        ("tests/test_compiled_loop.py::test_compiled_loop_matches_host_loop_across_a_resume[every-2nd-step]",),
    ),
    Mutation(
        "evaluate records a lane's later episode",
        "jax_ddqn/evaluate.py",
        "first_time = np.isnan(returns[finished.lanes])",
        "first_time = np.ones(len(finished.lanes), bool)",
        ("tests/test_evaluate.py::test_evaluate_reports_each_lanes_first_episode",),
    ),
    Mutation(
        "evaluate counts the actions of lanes already done",
        "jax_ddqn/evaluate.py",
        "playing = np.isnan(returns) & ~envs.lanes.obs_is_final",
        "playing = ~envs.lanes.obs_is_final",
        ("tests/test_evaluate.py::test_evaluate_reports_each_lanes_first_episode",),
    ),
    Mutation(
        "q_trace bootstraps a tail value after a terminal",
        "jax_ddqn/evaluate.py",
        "tail_value = 0.0 if dones[-1] else float(",
        "tail_value = 0.0 if False else float(",
        ("tests/test_evaluate.py::test_q_trace_and_discounted_returns_on_a_terminal_and_a_truncated_episode",),
    ),
    Mutation(
        "discounted returns run across terminals",
        "jax_ddqn/evaluate.py",
        "g = rewards[t] + gamma * g * (1.0 - dones[t])",
        "g = rewards[t] + gamma * g",
        ("tests/test_evaluate.py::test_discounted_returns_stop_at_each_terminal",),
    ),
    Mutation(
        "target=max still computes the double-Q target",
        "jax_ddqn/learner.py",
        'if c.target == "max":\n            target = max_q_targets(',
        'if c.target == "never":\n            target = max_q_targets(',
        (EXT + "test_learner_target_follows_the_rule_and_the_batch_discount",),
    ),
    Mutation(
        "Munchausen bonus left unclipped below",
        "jax_ddqn/learner.py",
        "MUNCHAUSEN_LOG_PI_MIN = -1.0",
        "MUNCHAUSEN_LOG_PI_MIN = -jnp.inf",
        (
            EXT + "test_munchausen_targets_match_the_papers_formula",
            EXT + "test_munchausen_by_hand_and_its_limit_is_the_max_target",
        ),
    ),
    Mutation(
        "Munchausen soft value replaced by the max over Q_target(s')",
        "jax_ddqn/learner.py",
        "soft_value = tau * jax.nn.logsumexp(q_next_target / tau, axis=-1)",
        "soft_value = jnp.max(q_next_target, axis=-1)",
        (
            EXT + "test_munchausen_targets_match_the_papers_formula",
            EXT + "test_munchausen_by_hand_and_its_limit_is_the_max_target",
        ),
    ),
    Mutation(
        "Munchausen log-policy from the online net at s",
        "jax_ddqn/learner.py",
        "q_target_tm1=network.apply(target_params, batch.obs_tm1, k_target)",
        "q_target_tm1=network.apply(params, batch.obs_tm1, k_target)",
        (EXT + "test_learner_target_follows_the_rule_and_the_batch_discount",),
    ),
    Mutation(
        "Munchausen log-policy taken at s' instead of s",
        "jax_ddqn/learner.py",
        "q_target_tm1=network.apply(target_params, batch.obs_tm1, k_target)",
        "q_target_tm1=network.apply(target_params, batch.obs_t, k_target)",
        (EXT + "test_learner_target_follows_the_rule_and_the_batch_discount",),
    ),
    Mutation(
        "Munchausen bootstraps with the config's gamma, not the batch's gamma^k",
        "jax_ddqn/learner.py",
        "gamma=batch.discount_t,\n                alpha=c.munchausen_alpha,",
        "gamma=c.gamma,\n                alpha=c.munchausen_alpha,",
        (EXT + "test_learner_target_follows_the_rule_and_the_batch_discount",),
    ),
    Mutation(
        "Munchausen alpha and tau swapped in the learner",
        "jax_ddqn/learner.py",
        "alpha=c.munchausen_alpha,\n                tau=c.munchausen_tau,",
        "alpha=c.munchausen_tau,\n                tau=c.munchausen_alpha,",
        (EXT + "test_learner_target_follows_the_rule_and_the_batch_discount",),
    ),
    Mutation(
        "reset: shrink and perturb weights swapped",
        "jax_ddqn/resets.py",
        "shrink * old + (1.0 - shrink) * new if kept else new",
        "(1.0 - shrink) * old + shrink * new if kept else new",
        (
            RST + "test_shrink_and_perturb_matches_numpy",
            RST + "test_learner_resets_on_the_due_update_as_computed_by_hand",
        ),
    ),
    Mutation(
        "reset: dense layers kept instead of re-initialised",
        "jax_ddqn/resets.py",
        "shrink * old + (1.0 - shrink) * new if kept else new",
        "shrink * old + (1.0 - shrink) * new if kept else old",
        (
            RST + "test_shrink_and_perturb_matches_numpy",
            RST + "test_learner_resets_on_the_due_update_as_computed_by_hand",
        ),
    ),
    Mutation(
        "reset: every layer treated as the encoder (nothing re-initialised)",
        "jax_ddqn/resets.py",
        'ENCODER_PREFIX = "conv_"',
        'ENCODER_PREFIX = ""',
        (RST + "test_encoder_mask_keeps_the_convs_and_resets_every_dense_layer",),
    ),
    Mutation(
        "reset: the dense layers' Adam moments kept",
        "jax_ddqn/resets.py",
        "lambda old, new, is_kept: old if is_kept else new",
        "lambda old, new, is_kept: old if is_kept or old.ndim else new",
        (RST + "test_learner_resets_on_the_due_update_as_computed_by_hand",),
    ),
    Mutation(
        "reset: the optimizer's counts kept (no fresh bias correction)",
        "jax_ddqn/resets.py",
        "transform_non_params=lambda _: False,",
        "transform_non_params=lambda _: True,",
        (RST + "test_learner_resets_on_the_due_update_as_computed_by_hand",),
    ),
    Mutation(
        "reset: the target net left as it was",
        "jax_ddqn/learner.py",
        "target_params = resets.shrink_and_perturb(target_params, fresh_params(target_key), keep, c.reset_shrink)",
        "target_params = target_params",
        (RST + "test_learner_resets_on_the_due_update_as_computed_by_hand",),
    ),
    Mutation(
        "reset: the target net reset with the online net's draw",
        "jax_ddqn/learner.py",
        "fresh_params(target_key), keep, c.reset_shrink)",
        "fresh_params(online_key), keep, c.reset_shrink)",
        (RST + "test_learner_resets_on_the_due_update_as_computed_by_hand",),
    ),
    Mutation(
        "reset: one update late",
        "jax_ddqn/learner.py",
        "due = update_count % c.reset_every_updates == 0",
        "due = update_count % c.reset_every_updates == 1",
        (
            RST + "test_learner_resets_on_the_due_update_as_computed_by_hand",
            RST + "test_resets_fire_inside_the_fused_learn",
        ),
    ),
    Mutation(
        "horizon: annealed linearly, not log-spaced",
        "jax_ddqn/horizon.py",
        "n_step = jnp.round(n_from * (n_to / n_from) ** progress).astype(jnp.int32)",
        "n_step = jnp.round(n_from + (n_to - n_from) * progress).astype(jnp.int32)",
        (HOR + "test_annealed_is_bbfs_schedule",),
    ),
    Mutation(
        "horizon: gamma log-spaced itself, not 1 - gamma",
        "jax_ddqn/horizon.py",
        "gamma = 1.0 - (1.0 - gamma_from) * ((1.0 - gamma_to) / (1.0 - gamma_from)) ** progress",
        "gamma = gamma_from * (gamma_to / gamma_from) ** progress",
        (
            HOR + "test_annealed_is_bbfs_schedule",
            HOR + "test_bbfs_anneal_ends_where_it_says_and_passes_through_its_midpoint",
        ),
    ),
    Mutation(
        "horizon: n floored, not rounded",
        "jax_ddqn/horizon.py",
        "n_step = jnp.round(",
        "n_step = jnp.floor(",
        (
            HOR + "test_annealed_is_bbfs_schedule",
            HOR + "test_bbfs_anneal_ends_where_it_says_and_passes_through_its_midpoint",
        ),
    ),
    Mutation(
        "horizon: the anneal not restarted at a reset",
        "jax_ddqn/horizon.py",
        "since = update_count % c.reset_every_updates if c.reset_every_updates else update_count",
        "since = update_count",
        (
            HOR + "test_the_anneal_restarts_at_every_reset_and_runs_once_without_resets",
            HOR + "test_each_update_samples_at_its_own_horizon",
        ),
    ),
    Mutation(
        "horizon: the next update's, not the one sampled",
        "jax_ddqn/horizon.py",
        "since = update_count % c.reset_every_updates if c.reset_every_updates else update_count",
        "since = (update_count + 1) % c.reset_every_updates if c.reset_every_updates else update_count + 1",
        (
            HOR + "test_the_anneal_restarts_at_every_reset_and_runs_once_without_resets",
            HOR + "test_each_update_samples_at_its_own_horizon",
        ),
    ),
    Mutation(
        "horizon: windows not ended at it (anneal_n_step_from throughout)",
        "jax_ddqn/replay.py",
        "k = jnp.minimum(k, horizon)",
        "k = k",
        (
            "tests/test_nstep.py::test_a_traced_horizon_ends_windows_as_that_n_step_would",
            HOR + "test_each_update_samples_at_its_own_horizon",
        ),
    ),
    Mutation(
        "horizon: the config's gamma bootstrapped, not the annealed one",
        "jax_ddqn/learner.py",
        "return dict(n_step=window_steps(c), gamma=now.gamma, horizon=now.n_step)",
        "return dict(n_step=window_steps(c), gamma=c.gamma, horizon=now.n_step)",
        (HOR + "test_each_update_samples_at_its_own_horizon",),
    ),
    Mutation(
        "horizon: ignored by the prioritized sampler",
        "jax_ddqn/learner.py",
        "replay.sample_prioritized(buffer, sample_rng, c.batch_size, c.frame_stack, **windows(now))",
        "replay.sample_prioritized(buffer, sample_rng, c.batch_size, c.frame_stack, **windows(None))",
        (HOR + "test_each_update_samples_at_its_own_horizon",),
    ),
    Mutation(
        "average: stepped toward the params before the update",
        "jax_ddqn/learner.py",
        "averaged = optax.incremental_update(params, averaged, c.policy_average_tau)",
        "averaged = optax.incremental_update(state.params, averaged, c.policy_average_tau)",
        (AVG + "test_the_average_follows_polyaks_rule_and_training_is_unchanged",),
    ),
    Mutation(
        "average: tau and 1 - tau swapped",
        "jax_ddqn/learner.py",
        "averaged = optax.incremental_update(params, averaged, c.policy_average_tau)",
        "averaged = optax.incremental_update(params, averaged, 1.0 - c.policy_average_tau)",
        (AVG + "test_the_average_follows_polyaks_rule_and_training_is_unchanged",),
    ),
    Mutation(
        "average: the online net played where the average is named",
        "jax_ddqn/learner.py",
        'return state.averaged_params if policy == "averaged" else state.params',
        "return state.params",
        (
            AVG + "test_policy_params_names_the_net_an_evaluation_plays",
            AVG + "test_each_evaluation_plays_the_net_its_config_names",
        ),
    ),
    Mutation(
        "average: the second evaluation plays the first's net",
        "jax_ddqn/loop.py",
        "played(run, c.second_eval_policy)",
        "played(run, c.eval_policy)",
        (AVG + "test_each_evaluation_plays_the_net_its_config_names",),
    ),
    Mutation(
        "average: an old checkpoint's missing average not filled in",
        "jax_ddqn/checkpoint.py",
        'raw.setdefault("averaged_params", None)',
        'raw.get("averaged_params")',
        (AVG + "test_checkpoints_keep_the_average_and_old_ones_without_it_still_load",),
    ),
    Mutation(
        "act: the host loop acts with the online net whatever act_policy names",
        "jax_ddqn/host_loop.py",
        "params = policy_params(state.learner, c.act_policy)",
        'params = policy_params(state.learner, "online")',
        (AVG + "test_acting_uses_the_net_act_policy_names_on_both_loops",),
    ),
    Mutation(
        "act: the compiled loop acts with the average whatever act_policy names",
        "jax_ddqn/stepping.py",
        "params = policy_params(state.learner, c.act_policy)",
        'params = policy_params(state.learner, "averaged")',
        (AVG + "test_acting_uses_the_net_act_policy_names_on_both_loops",),
    ),
    Mutation(
        "act: the compiled loop acts with the online params, act_policy unread",
        "jax_ddqn/stepping.py",
        "params = policy_params(state.learner, c.act_policy)",
        "params = state.learner.params",
        (
            AVG + "test_acting_uses_the_net_act_policy_names_on_both_loops",
            AVG + "test_a_run_acting_with_the_average_trains_on_other_data",
        ),
    ),
    Mutation(
        "eval: `evaluate --policy` ignored, the run's eval_policy always plays",
        "jax_ddqn/evaluate.py",
        "    policy = policy or c.eval_policy\n",
        "    policy = c.eval_policy\n",
        (AVG + "test_each_evaluation_plays_the_net_its_config_names",),
    ),
    Mutation(
        "updates_per_env_step ignored (one update per agent step at most)",
        "jax_ddqn/config.py",
        "return c.num_envs * c.updates_per_env_step // c.env_steps_per_update, 1",
        "return c.num_envs // c.env_steps_per_update, 1",
        ("tests/test_learner.py::test_fused_learn_compiles_once_and_samples_inside_jit",),
    ),
    Mutation(
        "the learner bootstraps with the config's gamma, not the batch's gamma^k",
        "jax_ddqn/learner.py",
        "q_next_online=q_t,\n                q_next_target=q_t_target,\n                gamma=batch.discount_t,",
        "q_next_online=q_t,\n                q_next_target=q_t_target,\n                gamma=c.gamma,",
        (EXT + "test_learner_target_follows_the_rule_and_the_batch_discount",),
    ),
    Mutation(
        "dueling without centring the advantage",
        "jax_ddqn/networks.py",
        "return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)",
        "return value + advantage",
        (EXT + "test_dueling_combines_value_and_mean_centred_advantage",),
    ),
    Mutation(
        "dueling centred on max_a A instead of the mean",
        "jax_ddqn/networks.py",
        "return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)",
        "return value + advantage - jnp.max(advantage, axis=-1, keepdims=True)",
        (EXT + "test_dueling_combines_value_and_mean_centred_advantage",),
    ),
    Mutation(
        "noisy layer with independent (unfactorised) weight noise",
        "jax_ddqn/networks.py",
        "w, b = w + sigma_w * jnp.outer(e_in, e_out), b + sigma_b * e_out",
        "w, b = w + sigma_w * jax.random.normal(k_in, w.shape), b + sigma_b * e_out",
        (EXT + "test_noisy_dense_is_factorised_and_mean_without_a_key",),
    ),
    Mutation(
        "noisy layer without bias noise",
        "jax_ddqn/networks.py",
        "w, b = w + sigma_w * jnp.outer(e_in, e_out), b + sigma_b * e_out",
        "w, b = w + sigma_w * jnp.outer(e_in, e_out), b",
        (EXT + "test_noisy_dense_is_factorised_and_mean_without_a_key",),
    ),
    Mutation(
        "noisy f(x) = x instead of sign(x) sqrt|x|",
        "jax_ddqn/networks.py",
        "f = lambda e: jnp.sign(e) * jnp.sqrt(jnp.abs(e))",
        "f = lambda e: e",
        (EXT + "test_noisy_dense_is_factorised_and_mean_without_a_key",),
    ),
    Mutation(
        "noisy update with one fixed noise key",
        "jax_ddqn/learner.py",
        "rng, noise_key = jax.random.split(state.rng) if c.noisy else (state.rng, None)",
        "rng, noise_key = (state.rng, jax.random.PRNGKey(0)) if c.noisy else (state.rng, None)",
        (EXT + "test_noisy_learner_draws_fresh_noise_per_update_and_per_acting_step",),
    ),
    Mutation(
        "noisy acting with the mean network",
        "jax_ddqn/learner.py",
        "            key, noise_key = jax.random.split(key)\n",
        "            pass\n",
        (EXT + "test_noisy_learner_draws_fresh_noise_per_update_and_per_acting_step",),
    ),
    Mutation(
        "the noise key split even with noisy off (moves every default run)",
        "jax_ddqn/learner.py",
        "rng, noise_key = jax.random.split(state.rng) if c.noisy else (state.rng, None)",
        "rng, noise_key = jax.random.split(state.rng) if True else (state.rng, None)",
        (
            EXT + "test_with_switches_off_the_rng_is_left_for_sampling",
            REF + "test_with_every_switch_off_the_update_is_the_recorded_one",
        ),
    ),
    Mutation(
        "PER auto-reset steps given priority (valid ignored by add)",
        "jax_ddqn/replay.py",
        "ok = _is_sampleable(state, t, lane, frame_stack)",
        "ok = _is_sampleable(state._replace(valid=jnp.ones_like(state.valid)), t, lane, frame_stack)",
        (PER + "test_after_every_add_leaves_are_positive_exactly_where_sampleable",),
    ),
    Mutation(
        "PER newest row (successor unwritten) given priority",
        "jax_ddqn/replay.py",
        "ok = _is_sampleable(state, t, lane, frame_stack)",
        "ok = _is_sampleable(state, t, lane, frame_stack) | (t == w)",
        (PER + "test_after_every_add_leaves_are_positive_exactly_where_sampleable",),
    ),
    Mutation(
        "PER slot losing its full stack at the oldest end not zeroed",
        "jax_ddqn/replay.py",
        "rows = jnp.stack([w, (w - 1) % slots, (oldest + frame_stack - 2) % slots])",
        "rows = jnp.stack([w, (w - 1) % slots, (w - 1) % slots])",
        (PER + "test_after_every_add_leaves_are_positive_exactly_where_sampleable",),
    ),
    Mutation(
        "PER new rows at 1.0, not the running max priority",
        "jax_ddqn/replay.py",
        "jnp.where(ok, state.max_priority, 0.0)",
        "jnp.where(ok, 1.0, 0.0)",
        (PER + "test_after_every_add_leaves_are_positive_exactly_where_sampleable",),
    ),
    Mutation(
        "PER leaf read as lane * T + t instead of t * N + lane",
        "jax_ddqn/replay.py",
        "state, leaves // lanes, leaves % lanes, frame_stack,",
        "state, leaves % slots, leaves // slots, frame_stack,",
        (PER + "test_sampling_draws_in_proportion_to_priority",),
    ),
    Mutation(
        "PER priorities never updated after a learner update",
        "jax_ddqn/learner.py",
        "priority=prioritized.update(buffer.priority, leaves, new_priority),",
        "priority=buffer.priority,",
        (PER + "test_per_update_weights_the_loss_and_sets_priorities_from_abs_td",),
    ),
    Mutation(
        "PER importance weights not applied to the loss",
        "jax_ddqn/learner.py",
        "new_state, metrics, td = weighted_update(state, batch, is_weight)",
        "new_state, metrics, td = weighted_update(state, batch, None)",
        (PER + "test_per_update_weights_the_loss_and_sets_priorities_from_abs_td",),
    ),
    Mutation(
        "PER beta not annealed (per_beta_start throughout)",
        "jax_ddqn/learner.py",
        "return jnp.float32(c.per_beta_start) + (1.0 - c.per_beta_start) * progress",
        "return jnp.float32(c.per_beta_start)",
        (PER + "test_per_update_weights_the_loss_and_sets_priorities_from_abs_td",),
    ),
    Mutation(
        "PER priorities from td before abs",
        "jax_ddqn/learner.py",
        "(jnp.abs(td) + c.per_eps) ** c.per_alpha",
        "(td + c.per_eps) ** c.per_alpha",
        (PER + "test_per_update_weights_the_loss_and_sets_priorities_from_abs_td",),
    ),
    Mutation(
        "PER checkpoint restores the template's tree, not the saved one",
        "jax_ddqn/checkpoint.py",
        'arrays["priority"] = SumTree(arrays.pop("priority_nodes"))',
        'arrays.pop("priority_nodes")\n        arrays["priority"] = template.priority',
        (PER + "test_prioritized_buffer_survives_a_checkpoint_and_an_old_uniform_one_still_loads",),
    ),
    # The quantile head's functions have their planted versions in tests/test_quantile.py itself; these are the
    # learner's and network's wiring of them.
    Mutation(
        "quantile: online and target nets swapped in the double target",
        "jax_ddqn/learner.py",
        "double_quantile_targets(batch.reward_t, batch.done_t, theta_t, theta_t_target, batch.discount_t)",
        "double_quantile_targets(batch.reward_t, batch.done_t, theta_t_target, theta_t, batch.discount_t)",
        (QNT + "test_an_update_matches_the_loop_reference_under_jit[double]",),
    ),
    Mutation(
        "quantile: target=max still computes the double target",
        "jax_ddqn/learner.py",
        'if c.target == "max":\n            target = max_quantile_targets(',
        'if c.target == "never":\n            target = max_quantile_targets(',
        (QNT + "test_an_update_matches_the_loop_reference_under_jit[max]",),
    ),
    Mutation(
        "quantile: bootstraps with the config's gamma, not the batch's gamma^k",
        "jax_ddqn/learner.py",
        "max_quantile_targets(batch.reward_t, batch.done_t, theta_t_target, batch.discount_t)",
        "max_quantile_targets(batch.reward_t, batch.done_t, theta_t_target, c.gamma)",
        (QNT + "test_an_update_matches_the_loop_reference_under_jit[max]",),
    ),
    Mutation(
        "quantile: huber_delta read for kappa",
        "jax_ddqn/learner.py",
        "quantile_huber_loss(theta_taken, target, c.quantile_kappa)",
        "quantile_huber_loss(theta_taken, target, c.huber_delta)",
        (QNT + "test_an_update_matches_the_loop_reference_under_jit[double]",),
    ),
    Mutation(
        "quantile: the first action's quantiles gathered, not the action taken's",
        "jax_ddqn/learner.py",
        "jnp.take_along_axis(theta_tm1, batch.action_tm1[:, None, None], axis=1)[:, 0]",
        "theta_tm1[:, 0]",
        (QNT + "test_an_update_matches_the_loop_reference_under_jit[double]",),
    ),
    Mutation(
        "quantile: PER priority from the mean TD, not the item's quantile loss",
        "jax_ddqn/learner.py",
        "return loss, (aux, per_item)",
        "return loss, (aux, q_target - q_taken)",
        (QNT + "test_prioritized_replay_takes_its_priorities_from_each_items_quantile_loss",),
    ),
    Mutation(
        "quantile: Q-values from the first quantile, not the mean",
        "jax_ddqn/learner.py",
        "return jnp.mean(out, axis=-1)",
        "return out[..., 0]",
        (QNT + "test_q_values_and_acting_read_the_mean_over_quantiles",),
    ),
    Mutation(
        "quantile: dueling's advantage centred over the quantiles, not the actions",
        "jax_ddqn/networks.py",
        "return per_atom(value.reshape(-1, 1, n), self._per_atom(advantage))",
        "advantage = self._per_atom(advantage)\n"
        "        return value.reshape(-1, 1, n) + advantage - jnp.mean(advantage, axis=-1, keepdims=True)",
        (QNT + "test_dueling_quantiles_are_value_plus_mean_centred_advantage_per_quantile",),
    ),
    Mutation(
        "hl_gauss: Huber of the mean's td instead of the cross-entropy",
        "jax_ddqn/learner.py",
        "per_item = hl_gauss.cross_entropy(logits_taken, hl_gauss.target_probs(target, edges, sigma))",
        "per_item = huber(td, c.huber_delta)",
        (HLG + "test_an_update_matches_the_loop_reference_under_jit",),
    ),
    Mutation(
        "hl_gauss: the first action's logits instead of the action taken's",
        "jax_ddqn/learner.py",
        "jnp.take_along_axis(out_tm1, batch.action_tm1[:, None, None], axis=1)[:, 0]",
        "out_tm1[:, 0]",
        (HLG + "test_an_update_matches_the_loop_reference_under_jit",),
    ),
    Mutation(
        "hl_gauss: Q-values the mean of the logits, not of the histogram",
        "jax_ddqn/learner.py",
        "return hl_gauss.histogram_mean(out, edges)",
        "return jnp.mean(out, axis=-1)",
        (HLG + "test_q_values_and_acting_read_the_histograms_mean",),
    ),
]


# In the scratch copy only: hypothesis does not shrink a failing example (a verdict needs the failure, not the
# smallest one, and shrinking a mutant's failure took minutes).
NO_SHRINK = """

from hypothesis import Phase, settings as _settings

_settings.register_profile("mutants", phases=[Phase.explicit, Phase.reuse, Phase.generate])
_settings.load_profile("mutants")
"""


def copy_tree(dest: Path) -> None:
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    for name in files:
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    with open(dest / "tests" / "conftest.py", "a") as f:
        f.write(NO_SHRINK)


def run_tests(tree: Path, tests: tuple[str, ...]) -> tuple[bool, float, str]:
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
        cwd=tree,
        capture_output=True,
        text=True,
    )
    tail = [line for line in proc.stdout.splitlines() if line.strip()][-1:] or [proc.stderr[-200:]]
    return proc.returncode == 0, time.perf_counter() - start, tail[0]


def page(result: dict) -> str:
    """docs/update-tests.md from the results JSON alone (it records no date, so the page gives none)."""
    rows, machine = result["rows"], result["machine"]
    lines = [
        "# Tests that fail on a wrong update",
        "",
        f"Each row is one plausible wrong implementation, applied alone to a copy of the tree, and the test that must "
        f"fail with it in. `python benchmarks/mutation_check.py` at commit `{result['commit']}`"
        f"{' (with local changes)' if result['dirty'] else ''}, on {machine['cpu_model']} "
        f"(family/model {machine['cpu_family_model']}, {machine['logical_cores']} cores). "
        f"Caught {sum(r['verdict'] == 'caught' for r in rows)} of {len(rows)}.",
        "",
        "| wrong implementation | where | test that must fail | verdict |",
        "| --- | --- | --- | --- |",
    ]
    for r in rows:
        tests = "<br>".join(f"`{t.split('::', 1)[1]}`" for t in r["tests"])
        added = f" (added at `{r['added']['commit']}`)" if "added" in r else ""
        lines.append(f"| {r['name']} | `{r['path']}` | {tests} | {r['verdict']}{added} |")
    added = {(r["added"]["commit"], r["added"]["cpu"]) for r in rows if "added" in r}
    if added:
        lines += ["", *(f"Rows added at `{commit}` (`--add`) ran on {cpu}." for commit, cpu in sorted(added))]
    lines += [
        "",
        "The edits themselves (old and new text) are in `benchmarks/mutation_check.py`; its JSON output, "
        "with each run's last pytest line, is `benchmarks/results/mutation-check.json`.",
        "",
    ]
    return "\n".join(lines)


def results_path(out: str) -> Path:
    """The JSON beside a page written elsewhere than the default, else benchmarks/results/mutation-check.json."""
    return (
        Path(out).with_suffix(".json")
        if out != DEFAULT_OUT
        else ROOT / "benchmarks" / "results" / "mutation-check.json"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", default="", help="run only the mutations whose name contains this text")
    parser.add_argument("--out", default=DEFAULT_OUT, help="markdown page (its JSON goes beside it unless default)")
    parser.add_argument("--from-json", action="store_true", help="run nothing: rewrite --out from its JSON")
    parser.add_argument(
        "--add",
        action="store_true",
        help="merge the chosen rows into the existing JSON (each keeps its own commit and CPU) instead of replacing it",
    )
    args = parser.parse_args()
    if args.from_json:  # the same verdicts, the text from this commit's template
        Path(args.out).write_text(page(json.loads(results_path(args.out).read_text())))
        print(f"wrote {args.out}")
        return
    chosen = [m for m in MUTATIONS if args.only in m.name]
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    rows = []
    with tempfile.TemporaryDirectory(prefix="mutants-") as scratch:
        tree = Path(scratch)
        copy_tree(tree)
        clean_ok, seconds, tail = run_tests(tree, tuple(sorted({t for m in chosen for t in m.tests})))
        print(f"unmutated: {'pass' if clean_ok else 'FAIL'} ({seconds:.0f} s) {tail}", flush=True)
        if not clean_ok:
            raise SystemExit("the named tests fail without any mutation; fix that first")
        for m in chosen:
            path = tree / m.path
            original = path.read_text()
            if original.count(m.old) != 1:
                rows.append(dict(m._asdict(), verdict="stale", seconds=0.0, tail="mutation text not found once"))
                print(f"STALE   {m.name}", flush=True)
                continue
            path.write_text(original.replace(m.old, m.new))
            passed, seconds, tail = run_tests(tree, m.tests)
            path.write_text(original)
            verdict = "missed" if passed else "caught"
            rows.append(dict(m._asdict(), verdict=verdict, seconds=seconds, tail=tail))
            print(f"{verdict.upper():7} {m.name} ({seconds:.0f} s): {tail}", flush=True)
    result = dict(commit=commit, dirty=bool(dirty), machine=machine_info(), rows=rows)
    if args.add:  # the old run's header (commit, machine) stays; the new rows say where they ran
        for row in rows:
            row["added"] = dict(commit=commit + ("+" if dirty else ""), cpu=describe(result["machine"]))
        result = json.loads(results_path(args.out).read_text())
        order, names = [m.name for m in MUTATIONS], {row["name"] for row in rows}
        for row in result["rows"]:
            if row["name"] not in order:  # renamed or removed since: its verdict no longer names a planted bug
                print(f"dropped {row['name']!r}: no such mutation now", flush=True)
        kept = [row for row in result["rows"] if row["name"] in order and row["name"] not in names]
        result["rows"] = sorted(kept + rows, key=lambda row: order.index(row["name"]))
    Path(args.out).write_text(page(result))
    results = results_path(args.out)
    results.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out} and {results}")
    if any(r["verdict"] != "caught" for r in rows):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
