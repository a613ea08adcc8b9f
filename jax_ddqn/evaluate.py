"""Evaluation (report sections 6.2-6.3): score mean +- std, min/max, episode length, action distribution.

    python -m jax_ddqn.evaluate CHECKPOINT_OR_RUN_DIR --episodes 10 --eps 0.01 [--video agent.gif] [--json-out PATH]
    python -m jax_ddqn.evaluate CHECKPOINT_OR_RUN_DIR --policy averaged    # the Polyak average, where the run kept one
    python -m jax_ddqn.evaluate CHECKPOINT_OR_RUN_DIR --protocols --episodes 30    # the four standard protocols

`--protocols` plays `--episodes` episodes under each of eps 0.01 and 0.05, with and without sticky actions
(p = 0.25, Machado et al. 2018), no-op starts as the run was configured, and prints a markdown table of them.

The JSON summary goes to --json-out when given. Otherwise a checkpoint of a run directory (RUN/checkpoints/step_N/
or RUN/best/, RUN holding config.json and metrics.jsonl) gets RUN/eval-<step_N or best>.json, and anything else
(a shipped agent under the repository's pretrained/, a loose checkpoint directory) is only printed: evaluating
never writes into a directory training did not make.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from jax_ddqn import checkpoint
from jax_ddqn.config import Config, PolicyNet, from_dict
from jax_ddqn.envs import AtariEnvs, make_vector_env
from jax_ddqn.learner import Learner, make_learner, policy_params
from jax_ddqn.run_log import METRICS_FILE

# Shipped agents (pretrained/pong) are committed files: evaluating one must leave them byte-for-byte as they are.
PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"


class Played(NamedTuple):
    """One step of `play`, every lane's: the obs it acted on, what it did, and what came of it."""

    obs: np.ndarray  # [E, C, H, W] uint8: the frames acted on
    actions: np.ndarray  # [E] int32
    playing: np.ndarray  # [E] bool: the lane's first episode goes on here (the step counts toward it)
    reward: np.ndarray  # [E] float32: the step's reward as the learner sees it (clipped if training clips)
    returns: np.ndarray  # [E] float64: each lane's first episode's return once it ended, NaN before
    lengths: np.ndarray  # [E] int64: those episodes' lengths in agent steps, 0 before


def play(learner: Learner, params, envs: AtariEnvs, *, eps: float, seed: int) -> Iterator[Played]:
    """Step `envs` (one eval episode per lane, no life-loss terminals) with `learner`'s net at `params`,
    epsilon-greedy at `eps`, its key `seed` folded with the step, until every lane's first episode has ended:
    `evaluate` summarises these steps, and a probe can read them one by one."""
    act = jax.jit(learner.act)
    key = jax.random.PRNGKey(seed)
    obs = envs.reset()
    returns = np.full(envs.num_envs, np.nan)
    lengths = np.zeros(envs.num_envs, np.int64)
    step = 0
    while np.isnan(returns).any():
        actions = np.asarray(act(params, jnp.asarray(obs), jax.random.fold_in(key, step), eps))
        playing = np.isnan(returns) & ~envs.lanes.obs_is_final
        acted_on = obs
        obs, row, finished = envs.step(actions)
        first_time = np.isnan(returns[finished.lanes])
        new = finished.lanes[first_time]
        returns[new], lengths[new] = finished.returns[new], finished.lengths[new]
        yield Played(acted_on, actions, playing, np.asarray(row.reward), returns.copy(), lengths.copy())
        step += 1


def evaluate(
    c: Config,
    params,
    *,
    episodes: int,
    eps: float,
    seed: int,
    noop_max: int | None = None,
    sticky_action_prob: float | None = None,
    value_estimates: bool = False,
) -> dict:
    """Play `episodes` episodes in parallel (one per lane, no life-loss terminals) and summarise them.

    With `value_estimates`, also what the network predicted against what it got (van Hasselt et al. 2016, fig. 1):
    `q_taken_mean`, the mean over every step of every episode of Q(s_t, a_t) for the action played, and
    `return_mean`, the mean of the realised discounted return G_t = sum_k gamma^k r_{t+k} of the same steps (the
    learner's rewards, clipped if training clips them, and gamma; no bootstrap after an episode's end), and
    `overestimation` = their difference. Q is the mean network's (no weight noise)."""
    envs = AtariEnvs(c, episodes, seed, training=False, sticky_action_prob=sticky_action_prob, noop_max=noop_max)
    learner = make_learner(c, envs.n_actions)
    q_of_actions = jax.jit(lambda p, o, a: jnp.take_along_axis(learner.q_values(p, o), a[:, None], axis=-1)[:, 0])
    action_counts = np.zeros(envs.n_actions, np.int64)
    q_taken, rewards, playing_steps = [], [], []  # per step, [episodes] each: only with value_estimates
    for step in play(learner, params, envs, eps=eps, seed=seed):
        action_counts += np.bincount(step.actions[step.playing], minlength=envs.n_actions)
        if value_estimates:
            q_taken.append(np.asarray(q_of_actions(params, jnp.asarray(step.obs), jnp.asarray(step.actions))))
            playing_steps.append(step.playing)
            rewards.append(step.reward)
    envs.close()
    returns, lengths = step.returns, step.lengths
    total = max(action_counts.sum(), 1)
    result = dict(
        game=c.game,
        episodes=episodes,
        eps=eps,
        seed=seed,
        noop_max=c.noop_max if noop_max is None else noop_max,
        sticky_action_prob=c.sticky_action_prob if sticky_action_prob is None else sticky_action_prob,
        mean=float(returns.mean()),
        std=float(returns.std()),
        min=float(returns.min()),
        max=float(returns.max()),
        returns=returns.tolist(),
        mean_length=float(lengths.mean()),
        lengths=lengths.tolist(),
        action_distribution={name: float(n / total) for name, n in zip(envs.action_meanings, action_counts)},
    )
    if value_estimates:
        result.update(value_vs_return(np.array(q_taken), np.array(rewards), np.array(playing_steps), c.gamma))
    return result


def value_vs_return(q_taken: np.ndarray, rewards: np.ndarray, playing: np.ndarray, gamma: float) -> dict:
    """Mean predicted Q(s_t, a_t) and mean realised G_t over the steps each lane played ([T, lanes] each; a lane's
    True steps are its one episode, in order, ending at its terminal)."""
    predicted, realised = [], []
    for lane in range(playing.shape[1]):
        steps = playing[:, lane]
        lane_rewards = rewards[steps, lane]
        terminal_at_end = np.zeros(len(lane_rewards))
        terminal_at_end[-1:] = 1.0
        predicted.append(q_taken[steps, lane])
        realised.append(discounted_returns(lane_rewards, terminal_at_end, gamma))
    predicted, realised = np.concatenate(predicted), np.concatenate(realised)
    return dict(
        q_taken_mean=float(predicted.mean()),
        return_mean=float(realised.mean()),
        overestimation=float(predicted.mean() - realised.mean()),
        value_steps=int(len(predicted)),
    )


def q_trace(c: Config, params, *, eps: float, seed: int, max_steps: int = 27_000) -> dict:
    """One episode on an eval env (no life-loss terminals), with Q(s_t, .) at every step: what value-vs-return
    analysis reads. `tail_value` is max Q of the last obs if the episode was cut before it ended, else 0."""
    envs = AtariEnvs(c, 1, seed, training=False)
    learner = make_learner(c, envs.n_actions)
    act, q_values = jax.jit(learner.act), jax.jit(learner.q_values)
    key = jax.random.PRNGKey(seed)
    obs, qs, rewards, dones = envs.reset(), [], [], []
    for t in range(max_steps):
        qs.append(np.asarray(q_values(params, obs))[0])
        obs, row, finished = envs.step(np.asarray(act(params, obs, jax.random.fold_in(key, t), eps)))
        rewards.append(float(row.reward[0]))
        dones.append(bool(row.done[0]))
        if len(finished.lanes):
            break
    tail_value = 0.0 if dones[-1] else float(np.asarray(q_values(params, obs)).max())
    envs.close()
    return dict(q=np.array(qs), rewards=np.array(rewards), dones=np.array(dones), tail_value=tail_value)


def discounted_returns(rewards: np.ndarray, dones: np.ndarray, gamma: float, tail_value: float = 0.0) -> np.ndarray:
    """G_t = r_t + gamma * (1 - done_t) * G_{t+1}, bootstrapped from `tail_value` after the last step."""
    returns, g = np.zeros(len(rewards)), tail_value
    for t in reversed(range(len(rewards))):
        g = rewards[t] + gamma * g * (1.0 - dones[t])
        returns[t] = g
    return returns


def record_video(
    c: Config, params, path: str | Path, *, eps: float, seed: int, max_steps: int = 27_000, fps: int = 30
) -> dict:
    """One episode at native 210x160 RGB: a second env in lockstep (same seed, same actions) renders it."""
    import imageio.v2 as imageio

    agent_env = AtariEnvs(c, 1, seed, training=False)
    screen_env = make_vector_env(c, 1, rgb_native=True)
    learner = make_learner(c, agent_env.n_actions)
    act = jax.jit(learner.act)
    key = jax.random.PRNGKey(seed)
    obs = agent_env.reset()
    screen, _ = screen_env.reset(seed=seed)
    frames = [screen[0, -1]]
    score = 0.0
    for step in range(max_steps):
        actions = np.asarray(act(params, jnp.asarray(obs), jax.random.fold_in(key, step), eps))
        obs, _, finished = agent_env.step(actions)
        screen, *_ = screen_env.step(actions)
        frames.append(screen[0, -1])
        if len(finished.lanes):
            score = float(finished.returns[0])
            break
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Every other agent step keeps gifs small; the game still reads clearly at 15 agent steps/s.
    imageio.mimsave(
        path, frames[::2], **({"duration": 2000 / fps, "loop": 0} if path.suffix == ".gif" else {"fps": fps // 2})
    )
    agent_env.close()
    screen_env.close()
    return dict(video=str(path), score=score, steps=len(frames) - 1)


def load_agent(path: str | Path, policy: PolicyNet | None = None):
    """(config, params, checkpoint path) from a checkpoint or run directory, e.g. pretrained/pong; the params are
    the net `policy` names (the online net, or the Polyak average a run with policy_average_tau > 0 keeps), by
    default the one the run evaluates (its eval_policy)."""
    ckpt = checkpoint.resolve(path)
    meta = checkpoint.read_meta(ckpt)
    c = from_dict(meta["config"])
    learner = make_learner(c, meta["n_actions"])
    state = checkpoint.restore_learner(ckpt, learner.init(jax.random.PRNGKey(0)))
    policy = policy or c.eval_policy
    if policy == "averaged" and state.averaged_params is None:
        raise checkpoint.CheckpointError(
            f"{ckpt} keeps no averaged net (its run trained with policy_average_tau 0); its online net plays with "
            "policy 'online' (evaluate --policy online)"
        )
    return c, policy_params(state, policy), ckpt


def default_json_out(ckpt: Path, prefix: str = "eval") -> Path | None:
    """RUN/<prefix>-<checkpoint name>.json when `ckpt` is RUN/checkpoints/step_*/ or RUN/best/ of a run directory
    outside pretrained/; None (print only) for anything else."""
    ckpt = Path(ckpt).resolve()
    if ckpt.parent.name == "checkpoints" and ckpt.name.startswith("step_"):
        run_dir = ckpt.parent.parent
    elif ckpt.name == checkpoint.BEST:
        run_dir = ckpt.parent
    else:
        return None
    if not ((run_dir / "config.json").is_file() and (run_dir / METRICS_FILE).is_file()):
        return None
    if run_dir.is_relative_to(PRETRAINED):
        return None
    return run_dir / f"{prefix}-{ckpt.name}.json"


def provenance(ckpt: Path, policy: PolicyNet) -> dict:
    """What was evaluated: the checkpoint, the agent steps its learner had trained for, and the net that played."""
    return dict(checkpoint=str(ckpt), env_steps=checkpoint.read_meta(ckpt)["env_steps"], policy=policy)


def write_json(result: dict, json_out: str, ckpt: Path, prefix: str = "eval") -> Path | None:
    """`result` to `json_out` if given, else where `default_json_out` puts it; the path written, or None."""
    out = Path(json_out) if json_out else default_json_out(ckpt, prefix)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))
    return out


@dataclasses.dataclass
class EvalArgs:
    path: tyro.conf.Positional[str]
    """Checkpoint directory, or a run directory (its latest checkpoint is used)."""
    episodes: int = 10
    """Episodes to play (in parallel, one per env)."""
    eps: float = 0.01
    """Exploration rate."""
    seed: int = 1000
    """Seed of the evaluation envs and exploration (apart from training seeds)."""
    noop_max: int | None = None
    """Override the run's no-op starts."""
    sticky_action_prob: float | None = None
    """Override the run's sticky-action probability (0.25 for the Machado et al. protocol)."""
    json_out: str = ""
    """Where to write the JSON summary (default: RUN/eval-<checkpoint>.json for a checkpoint of a run directory;
    nothing, only printed, for a shipped agent under pretrained/ or a loose checkpoint)."""
    video: str = ""
    """Also record one episode to this .gif or .mp4 path."""
    policy: PolicyNet | None = None
    """The net that plays: the online net, or the Polyak average of it (runs with policy_average_tau > 0 keep one;
    a run that acts with it, act_policy averaged, is best judged by it). Default: the run's eval_policy."""
    protocols: bool = False
    """Evaluate under eps 0.01 and 0.05, each with and without sticky actions (p = 0.25), --episodes each (ignores
    --eps and --sticky-action-prob), and print the table."""


# (eps, sticky-action probability): the easy protocol this project tuned for, the Nature DQN / CleanRL eps, and
# both under Machado et al.'s sticky actions, as Dopamine and ALE's v5 envs play.
PROTOCOLS = ((0.01, 0.0), (0.05, 0.0), (0.01, 0.25), (0.05, 0.25))


def protocol_table(rows: list[dict]) -> str:
    """Markdown: one row per protocol, with everything a score needs to be read."""
    lines = [
        "| eval eps | sticky actions | no-op starts | episodes | mean +- std | min | max |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {r['eps']} | {'p = ' + str(r['sticky_action_prob']) if r['sticky_action_prob'] else 'no'} | "
        f"up to {r['noop_max']} | {r['episodes']} | {r['mean']:.2f} +- {r['std']:.2f} | {r['min']:.0f} | "
        f"{r['max']:.0f} |"
        for r in rows
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(EvalArgs, args=argv, description=__doc__)
    if not 0.0 <= args.eps <= 1.0 or args.episodes < 1:
        raise SystemExit(f"error: need eps in [0, 1] and episodes >= 1, got eps={args.eps}, episodes={args.episodes}")
    try:
        c, params, ckpt = load_agent(args.path, args.policy)
    except checkpoint.CheckpointError as e:
        raise SystemExit(f"error: {e}") from None
    policy = args.policy or c.eval_policy
    if args.protocols:
        return _protocols(args, c, params, ckpt, policy)
    result = evaluate(
        c,
        params,
        episodes=args.episodes,
        eps=args.eps,
        seed=args.seed,
        noop_max=args.noop_max,
        sticky_action_prob=args.sticky_action_prob,
    )
    result.update(provenance(ckpt, policy))
    if args.video:
        result["video"] = record_video(c, params, args.video, eps=args.eps, seed=args.seed)
    out = write_json(result, args.json_out, ckpt)
    dist = ", ".join(f"{k} {v:.1%}" for k, v in sorted(result["action_distribution"].items(), key=lambda kv: -kv[1]))
    print(
        f"{c.game}: {result['mean']:.2f} +- {result['std']:.2f} over {args.episodes} episodes "
        f"(min {result['min']:.0f}, max {result['max']:.0f}, mean length {result['mean_length']:.0f} steps) "
        f"at eps {args.eps}, {policy} net"
    )
    print(f"actions: {dist}")
    if out is None:
        print(json.dumps(result))
        print(f"nothing written ({ckpt} is not in a run directory training made); --json-out PATH saves the JSON")
    else:
        print(f"wrote {out}")
    return result


def _protocols(args: EvalArgs, c: Config, params, ckpt: Path, policy: PolicyNet) -> dict:
    """`main --protocols`: every protocol on the same seeds, the table printed, the JSON where main writes it."""
    rows = [
        evaluate(
            c,
            params,
            episodes=args.episodes,
            eps=eps,
            seed=args.seed,
            noop_max=args.noop_max,
            sticky_action_prob=sticky,
        )
        for eps, sticky in PROTOCOLS
    ]
    result = dict(provenance(ckpt, policy), seed=args.seed, protocols=rows, table=protocol_table(rows))
    out = write_json(result, args.json_out, ckpt, prefix="eval-protocols")
    print(f"{c.game}, {ckpt}, {policy} net: evaluation returns (not training returns), seed {args.seed}:")
    print(result["table"])
    print(
        f"wrote {out}"
        if out is not None
        else f"nothing written ({ckpt} is not in a run directory training made); --json-out PATH saves the JSON"
    )
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
