"""What does a Pong policy do in the games it loses whole? One evaluation replayed, game by game.

    python studies/falls.py RUN/checkpoints/step_N --out studies/STUDY/probes/NAME.json [--seed S] [--eps E]

Plays the checkpoint's net as the run's evaluations do (its eval eps, no-op starts and sticky actions), one game
per lane, with `jax_ddqn.evaluate.play`. --seed defaults to the seed of the run's own evaluation at the
checkpoint's step (its metrics.jsonl), so the games are that evaluation's, and the JSON says whether their returns
came out as logged; --eps other than the run's plays the same no-op starts with other exploration. The JSON names
the checkpoint with the commit and machine that trained it (a lab run's live checkpoint is not committed: the run's
plan remakes it, bit for bit on a machine of the same ISA class, on as many cores).

Per game it keeps the return, the length, how often each action was played, the net's mean max_a Q and mean
action gap (best minus second best Q) beside the mean realised discounted return-to-go G_t of the same steps
(the learner's rewards and gamma), and where the agent's paddle stood: its row in the newest frame (the
right-hand paddle's columns), and the share of the game's steps it spent at the top or the bottom of its range
(within `EDGE_ROWS` rows of the highest and lowest rows it reached in any game of the probe). Where the
checkpoint was saved with its replay, it counts the replay's transitions the same way, by where the paddle stood,
with the points they lost and won: what the net was learning from when it played these games.

The figures `[[falls FILE]]` and `[[fallssplit FILE]]` (studies/figures.py) write the games as tables.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: `python studies/falls.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

from jax_ddqn import checkpoint, replay  # noqa: E402
from jax_ddqn.envs import AtariEnvs  # noqa: E402
from jax_ddqn.evaluate import discounted_returns, load_agent, play  # noqa: E402
from jax_ddqn.learner import make_learner  # noqa: E402
from jax_ddqn.run_dir import run_info  # noqa: E402
from jax_ddqn.run_log import read_metrics  # noqa: E402
from studies.plans import ROOT  # noqa: E402

# The agent's (right-hand) paddle in Pong's native 160-pixel-wide frame: columns 140-143.
PADDLE_COLUMNS = (140, 144)
EDGE_ROWS = 1  # a paddle row within this many rows of its range's end counts as at the edge


def paddle_rows(frames: np.ndarray, width_native: int = 160) -> np.ndarray:
    """[E, H, W] newest frames -> [E] the agent's paddle's centre row (NaN where none is drawn): the rows whose
    pixels in the paddle's columns differ from the frame's commonest value, a row that differs all across (a
    border) left out."""
    e, h, w = frames.shape
    lo, hi = (int(x * w / width_native) for x in PADDLE_COLUMNS)
    out = np.full(e, np.nan)
    for k, frame in enumerate(frames):
        values, counts = np.unique(frame, return_counts=True)
        background = values[counts.argmax()]
        drawn = frame != background
        rows = np.flatnonzero(drawn[:, lo : max(hi, lo + 1)].any(axis=1) & ~drawn.all(axis=1))
        if len(rows):
            out[k] = rows.mean()
    return out


def probe(path: Path, episodes: int, seed: int | None, eps: float | None = None) -> dict:
    c, params, ckpt = load_agent(path)
    eps = c.eval_eps if eps is None else eps
    if c.game != "pong":
        raise SystemExit(f"error: {ckpt} plays {c.game}; the paddle probe reads Pong's frames only")
    meta = checkpoint.read_meta(ckpt)
    step = meta["env_steps"]
    logged = logged_eval(ckpt, step)
    if seed is None:
        if logged is None:
            raise SystemExit(f"error: the run logged no evaluation at {step}; name the games with --seed")
        seed = logged["seed"]
    envs = AtariEnvs(c, episodes, seed, training=False)
    learner = make_learner(c, envs.n_actions)
    q_values = jax.jit(learner.q_values)
    actions, playing, rows, max_q, gap, rewards = [], [], [], [], [], []
    for played in play(learner, params, envs, eps=eps, seed=seed):
        q = np.sort(np.asarray(q_values(params, played.obs)), axis=-1)  # [E, A]
        actions.append(played.actions)
        playing.append(played.playing)
        rows.append(paddle_rows(played.obs[:, -1]))
        max_q.append(q[:, -1])
        gap.append(q[:, -1] - q[:, -2])
        rewards.append(played.reward)
    envs.close()
    actions, playing, rows, max_q, gap, rewards = map(np.array, (actions, playing, rows, max_q, gap, rewards))  # [T, E]
    seen = rows[playing & ~np.isnan(rows)]
    top, bottom = float(seen.min()), float(seen.max())
    games = []
    for k in range(episodes):
        on = playing[:, k]
        at = rows[on, k]
        games.append(
            dict(
                returned=float(played.returns[k]),
                length=int(played.lengths[k]),
                actions={name: int((actions[on, k] == a).sum()) for a, name in enumerate(envs.action_meanings)},
                mean_max_q=float(max_q[on, k].mean()),
                mean_action_gap=float(gap[on, k].mean()),
                mean_return_to_go=float(discounted_returns(rewards[on, k], np.zeros(on.sum()), c.gamma).mean()),
                paddle_at_top=float(np.mean(at <= top + EDGE_ROWS)),
                paddle_at_bottom=float(np.mean(at >= bottom - EDGE_ROWS)),
                paddle_mean_row=float(np.nanmean(at)),
            )
        )
    returns = [g["returned"] for g in games]
    replayed = logged is not None and logged["seed"] == seed and logged["eps"] == eps  # the logged games, replayed
    return dict(
        checkpoint=str(ckpt.relative_to(ROOT)) if ckpt.is_relative_to(ROOT) else str(ckpt),
        env_step=step,
        trained_at=dict(git_commit=meta.get("git_commit"), machine=meta.get("machine")),
        episodes=episodes,
        seed=seed,
        eps=eps,
        noop_max=c.noop_max,
        sticky_action_prob=c.sticky_action_prob,
        logged_returns=None if not replayed else logged["returns"],
        reproduced=None if not replayed else logged["returns"] == returns,
        paddle_range_rows=[top, bottom],
        replay=replay_regions(c, ckpt, top, bottom),
        games=games,
    )


def replay_regions(c, ckpt: Path, top: float, bottom: float) -> dict | None:
    """What the checkpoint's replay (where it was saved with one) held: by where the paddle stood in each slot's
    frame (the probe's edges), its transitions and the points they lost (reward < 0) and won (> 0) -> {region:
    {transitions, lost, won}}, or None without a replay."""
    if not checkpoint.read_meta(ckpt).get("has_replay"):
        return None
    buffer = checkpoint.restore_replay(ckpt, replay.for_config(c), put=np.asarray)
    frames, held = np.asarray(buffer.frames), np.asarray(buffer.valid, bool)
    held[int(buffer.size) :] = False  # slots never written
    rows = paddle_rows(frames.reshape((-1, *frames.shape[2:]))).reshape(held.shape)
    at_top, at_bottom = rows <= top + EDGE_ROWS, rows >= bottom - EDGE_ROWS
    middle = ~np.isnan(rows) & ~at_top & ~at_bottom
    reward = np.asarray(buffer.reward)
    return {
        name: dict(
            transitions=int((where & held).sum()),
            lost=int((where & held & (reward < 0)).sum()),
            won=int((where & held & (reward > 0)).sum()),
        )
        for name, where in (("top", at_top), ("middle", middle), ("bottom", at_bottom), ("all", np.ones_like(held)))
    }


def logged_eval(ckpt: Path, step: int) -> dict | None:
    """The run's own evaluation at `step` (RUN/metrics.jsonl, RUN two levels above a checkpoint), if it logged one."""
    hits = [r for r in read_metrics(ckpt.parent.parent) if r["kind"] == "eval" and r["env_step"] == step]
    return hits[-1] if hits else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="RUN/checkpoints/step_N (or any checkpoint directory)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=None, help="the games' seed (default: the run's evaluation's)")
    parser.add_argument("--eps", type=float, default=None, help="exploration (default: the run's eval eps)")
    parser.add_argument("--out", type=Path, required=True, help="the JSON to write")
    args = parser.parse_args()
    result = dict(
        command=" ".join(sys.argv), **run_info(), **probe(args.checkpoint.resolve(), args.episodes, args.seed, args.eps)
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}: returns {[g['returned'] for g in result['games']]}, reproduced {result['reproduced']}")


if __name__ == "__main__":
    main()
