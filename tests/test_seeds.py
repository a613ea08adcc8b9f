"""`--num-seeds S`: S runs side by side in one compiled program, each an ordinary run in RUN_DIR/s<seed>/.

Seed 1 of a 2-seed run against a single run with seed 1 (the tiny preset on real Pong, stopped half-way and
resumed through the CLI): the same episodes and the same replay buffer, bit for bit, and the same learner to a
float tolerance. Why not bit for bit: the seed axis is vmapped, so each matmul of the network is one batched
XLA dot over both seeds, whose CPU kernel may sum in another order than the unbatched one; we saw relative
differences of 1e-7 to 1e-5 after a few hundred updates. They do not flip a greedy action in a run this short
(the episodes and the replay, which record every action, are compared exactly); in a long run they would,
and from then on the two runs are two samples of the same seed's distribution rather than one trajectory.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

import train as train_cli
from jax_ddqn import checkpoint
from jax_ddqn.config import SHARED_EVAL_SEED, ConfigError, preset, seed_configs
from jax_ddqn.learner import make_learner
from jax_ddqn.loop import train
from jax_ddqn.run_dir import RunDirError, load_run_config
from jax_ddqn.run_log import read_metrics

# 100-step episodes (400 frames): every lane ends one in each segment, and resets happen mid-chunk. Each segment
# ends with an evaluation under two protocols (the second: eps 0.05 with sticky actions, config second_eval_eps).
TINY = dict(
    max_episode_frames=400,
    log_every_env_steps=100,
    checkpoint_every_env_steps=0,
    progress=False,
    eval_every_env_steps=600,
    eval_episodes=2,
    second_eval_eps=0.05,
)
FIRST, TOTAL = 600, 1_200
RTOL, ATOL = 1e-4, 1e-6


@pytest.fixture(scope="module")
def first_legs(tmp_path_factory):
    """A 2-seed run (seeds 0 and 1) and a single run of seed 1, each trained to FIRST: {name: (config, what
    `train` returned)}."""
    root = tmp_path_factory.mktemp("seeds")
    multi = preset("tiny", seed=0, num_seeds=2, total_env_steps=FIRST, run_dir=str(root / "multi"), **TINY)
    single = preset("tiny", seed=1, total_env_steps=FIRST, run_dir=str(root / "single"), **TINY)
    return {name: (c, train(c)) for name, c in (("multi", multi), ("single", single))}


@pytest.fixture(scope="module")
def runs(first_legs):
    """The two runs of `first_legs`, each resumed to TOTAL by the CLI (the multi-seed one through its top
    directory)."""
    for c, _ in first_legs.values():
        assert train_cli.main(["--resume", c.run_dir, "--total-steps", str(TOTAL), "--no-progress"]) == 0
    return tuple(Path(first_legs[name][0].run_dir) for name in ("multi", "single"))


def test_train_returns_one_shape_for_one_seed_or_many(first_legs):
    """The same keys at the top and for each seed, whatever num_seeds is. Catches: a single run's summary returned
    bare (no "seeds"), or a multi-seed one without the agent steps and reason its seeds share."""
    (multi_config, multi), (single_config, single) = first_legs["multi"], first_legs["single"]
    assert multi.keys() == single.keys() == {"run_dir", "env_steps", "reason", "seeds"}
    assert (multi["run_dir"], single["run_dir"]) == (multi_config.run_dir, single_config.run_dir)
    assert multi["env_steps"] == single["env_steps"] == FIRST and multi["reason"] == single["reason"] == "done"
    assert [s["run_dir"] for s in multi["seeds"]] == [f"{multi_config.run_dir}/s{k}" for k in (0, 1)]
    assert [s["run_dir"] for s in single["seeds"]] == [single_config.run_dir]
    assert multi["seeds"][0].keys() == single["seeds"][0].keys()
    assert all(s["env_steps"] == FIRST and s["reason"] == "done" for s in multi["seeds"] + single["seeds"])


def episodes(run_dir) -> list[tuple]:
    return [(r["env_step"], r["score"], r["length"]) for r in read_metrics(run_dir) if r["kind"] == "episode"]


def latest(run_dir):
    return checkpoint.list_checkpoints(run_dir)[-1]


def test_seed_k_of_a_multi_seed_run_is_the_single_run_of_seed_k(runs):
    multi, single = runs
    seed1 = multi / "s1"
    assert len(episodes(single)) >= 8 and episodes(seed1) == episodes(single)
    c = preset("tiny", **TINY)
    for ckpt in (latest(seed1), latest(single)):
        assert checkpoint.read_meta(ckpt)["env_steps"] == TOTAL
    template = make_learner(c, 6).init(jax.random.PRNGKey(0))
    a, b = (jax.device_get(checkpoint.restore_learner(latest(d), template)) for d in (seed1, single))
    assert int(a.update_count) == int(b.update_count) > 0
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=RTOL, atol=ATOL), a.params, b.params)
    jax.tree.map(np.testing.assert_array_equal, a.rng, b.rng)
    with np.load(latest(seed1) / "replay.npz") as ra, np.load(latest(single) / "replay.npz") as rb:
        assert sorted(ra.files) == sorted(rb.files)
        for name in ra.files:
            np.testing.assert_array_equal(ra[name], rb[name], err_msg=name)
    with np.load(latest(multi / "s0") / "replay.npz") as r0, np.load(latest(seed1) / "replay.npz") as r1:
        written = TOTAL // 4  # rows each lane has written
        assert (r0["action"][:written] != r1["action"][:written]).mean() > 0.5  # the other seed is another run
    losses = [[r["loss"] for r in read_metrics(d) if r["kind"] == "train" and "loss" in r] for d in (seed1, single)]
    assert len(losses[0]) >= 5
    np.testing.assert_allclose(*losses, rtol=RTOL, atol=ATOL)


def test_each_seed_is_an_ordinary_run_directory(runs):
    multi, _ = runs
    top = json.loads((multi / "config.json").read_text())["config"]
    assert top["num_seeds"] == 2 and top["total_env_steps"] == TOTAL
    for seed in (0, 1):
        c = load_run_config(multi / f"s{seed}")
        assert (c.seed, c.num_seeds, c.total_env_steps) == (seed, 1, TOTAL)
        kinds = [r["kind"] for r in read_metrics(multi / f"s{seed}")]
        assert kinds.count("start") == 2 and kinds[-1] == "end"  # started, resumed, finished
        assert [int(p.name.split("_")[1]) for p in checkpoint.list_checkpoints(multi / f"s{seed}")] == [FIRST, TOTAL]


def test_each_seed_evaluates_under_both_protocols(runs):
    multi, single = runs
    for run_dir in (multi / "s0", multi / "s1", single):
        records = read_metrics(run_dir)
        first = [r for r in records if r["kind"] == "eval"]
        second = [r for r in records if r["kind"] == "eval2"]
        assert [(r["env_step"], r["eps"], r["sticky_action_prob"], r["episodes"]) for r in first] == [
            (FIRST, 0.01, 0.0, 2),
            (TOTAL, 0.01, 0.0, 2),
        ]
        assert [(r["env_step"], r["eps"], r["sticky_action_prob"], r["episodes"]) for r in second] == [
            (FIRST, 0.05, 0.25, 2),
            (TOTAL, 0.05, 0.25, 2),
        ]
        # Each pair plays from one seed (the same no-op draws); only the first records value estimates.
        assert [r["seed"] for r in first] == [r["seed"] for r in second]
        assert all("q_taken_mean" in r for r in first) and not any("q_taken_mean" in r for r in second)


def test_every_run_evaluates_on_the_games_of_the_agent_step(runs):
    """eval_seeds shared: seed 0, seed 1 and a single run evaluate at a step on the same env seeds and no-op draws,
    so the difference between two runs' evaluations there is the runs', not the games' (studies/compare.py)."""
    multi, single = runs
    seeds = [
        [(r["env_step"], r["seed"]) for r in read_metrics(d) if r["kind"] == "eval"]
        for d in (multi / "s0", multi / "s1", single)
    ]
    assert seeds[0] == seeds[1] == seeds[2] == [(FIRST, SHARED_EVAL_SEED + FIRST), (TOTAL, SHARED_EVAL_SEED + TOTAL)]


def test_seed_configs_name_each_seeds_directory():
    c = preset("tiny", seed=3, num_seeds=3, run_dir="runs/x")
    assert [(s.seed, s.num_seeds, s.run_dir) for s in seed_configs(c)] == [
        (3, 1, "runs/x/s3"),
        (4, 1, "runs/x/s4"),
        (5, 1, "runs/x/s5"),
    ]
    assert [s.run_dir for s in seed_configs(preset("tiny", seed=0, num_seeds=2))] == [
        "runs/pong-tiny-s0-1/s0",
        "runs/pong-tiny-s0-1/s1",
    ]


@pytest.mark.parametrize(
    "overrides,message",
    [
        (dict(num_seeds=0), "invalid num_seeds=0: must be >= 1"),
        (dict(num_seeds=2, loop="host", eps_schedule="linear"), "invalid num_seeds=2: must be 1 with loop='host'"),
    ],
)
def test_bad_num_seeds_is_refused(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        preset("tiny", **overrides)


def test_resume_refuses_seeds_checkpointed_at_different_steps(runs, tmp_path):
    import shutil

    multi, _ = runs
    copy = tmp_path / "multi"
    shutil.copytree(multi, copy)
    shutil.rmtree(latest(copy / "s1"))  # seed 1 now ends at FIRST, seed 0 at TOTAL
    c = preset("tiny", seed=0, num_seeds=2, total_env_steps=TOTAL + 400, run_dir=str(copy), **TINY)
    with pytest.raises(RunDirError, match="different steps"):
        train(c, resume=True)
