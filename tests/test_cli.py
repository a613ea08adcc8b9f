"""The real CLI on real Pong, end to end: train, resume, evaluate, video, and the errors users see."""

from __future__ import annotations

import fcntl
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from jax_ddqn import checkpoint, run_lock
from jax_ddqn.config import Config, preset
from jax_ddqn.evaluate import load_agent
from jax_ddqn.learner import make_learner
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--preset", "tiny", "--no-progress"]


def run(*args, check=True, timeout=300, **kw):
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def test_help_lists_every_setting_with_defaults():
    out = run("train.py", "--help").stdout
    import dataclasses

    for field in dataclasses.fields(Config):
        assert "--" + field.name.replace("_", "-") in out, field.name
    for alias in ("--total-steps", "--eval-every", "--checkpoint-every", "--resume"):
        assert alias in out or alias == "--resume"
    assert "default: pong" in out


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("cli") / "pong-tiny"
    out = run(
        "train.py", *TINY, "--run-dir", str(run_dir), "--total-steps", "2000", "--checkpoint-every", "1000"
    ).stdout
    (run_dir.parent / "train-stdout.txt").write_text(out)  # beside the run dir, so the run's own files are as written
    return run_dir


def test_train_first_lines_say_where_and_how_to_watch_evaluate_and_resume(trained_run):
    out = (trained_run.parent / "train-stdout.txt").read_text()
    head = out[: out.index("resume:")]  # the start-up lines, before any training output
    assert f"run dir {trained_run}: fresh run" in head
    assert "preset tiny, game pong, crop rows 0 top / 0 bottom" in head and "2,000 agent steps" in head
    assert f"tensorboard --logdir {trained_run}/tb" in head
    # tiny never evaluates, so there is no best/: the command names the run dir (its latest checkpoint)
    assert f"python -m jax_ddqn.evaluate {trained_run} --episodes 10 --eps 0.01" in head
    assert f"python train.py --resume {trained_run}" in out


def test_train_writes_run_directory(trained_run):
    cfg = json.loads((trained_run / "config.json").read_text())
    assert cfg["config"]["preset"] == "tiny" and cfg["config"]["game"] == "pong"
    assert {"jax", "flax", "ale-py"} <= set(cfg["versions"]) and "git_commit" in cfg
    assert cfg["machine"]["cpu_model"] and cfg["machine"]["logical_cores"] >= 1
    assert checkpoint.read_meta(checkpoint.resolve(trained_run))["machine"] == cfg["machine"]
    records = read_metrics(trained_run)
    kinds = {r["kind"] for r in records}
    assert {"start", "episode", "train", "end"} <= kinds
    train = [r for r in records if r["kind"] == "train" and "loss" in r][-1]
    for key in ("loss", "td_abs", "q_taken", "lr", "epsilon", "buffer_fill", "steps_per_s"):
        assert np.isfinite(train[key]), key
    episode = next(r for r in records if r["kind"] == "episode")
    assert -21 <= episode["score"] <= 21 and episode["length"] > 0 and "rolling100" in episode
    assert list((trained_run / "tb").glob("events.out.tfevents.*"))
    assert [p.name for p in checkpoint.list_checkpoints(trained_run)] == ["step_000000001000", "step_000000002000"]
    assert all((p / "replay.npz").exists() for p in checkpoint.list_checkpoints(trained_run))  # saved by default


def test_resume_continues_step_count_and_appends_metrics(trained_run, tmp_path):
    resumed = tmp_path / "resumed"
    import shutil

    shutil.copytree(trained_run, resumed)
    first_leg = json.loads((resumed / "config.json").read_text())
    first_leg["git_commit"] = "0" * 40  # as if the first leg ran at another commit
    (resumed / "config.json").write_text(json.dumps(first_leg))
    # The run trained on the compiled loop; the host loop continues the same learner.
    out = run("train.py", "--resume", str(resumed), "--total-steps", "3000", "--loop", "host", "--no-progress").stdout
    config = json.loads((resumed / "config.json").read_text())
    assert config["earlier_legs"] == [{k: first_leg[k] for k in ("versions", "git_commit", "machine")}]
    assert config["git_commit"] != "0" * 40 and config["machine"] == first_leg["machine"]
    assert "resumed at 2000 env steps with the replay buffer restored" in out  # saved by default
    records = read_metrics(resumed)
    starts = [r for r in records if r["kind"] == "start"]
    assert [r["env_step"] for r in starts] == [0, 2000]
    assert [r["loop"] for r in starts] == ["compiled", "host"]
    assert records[-1]["kind"] == "end" and records[-1]["env_step"] == 3000
    lines = (resumed / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == len(set(lines)) == len(records)
    meta = checkpoint.read_meta(checkpoint.resolve(resumed))
    assert meta["env_steps"] == 3000 and meta["counters"]["iteration"] == 750


def test_resume_refuses_a_setting_it_cannot_change(trained_run):
    proc = run(
        "train.py",
        "--resume",
        str(trained_run),
        "--learning-rate",
        "0.001",
        "--total-steps",
        "3000",
        check=False,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "learning_rate=0.001 cannot apply (the run has learning_rate=" in proc.stderr, proc.stderr
    assert "only total_env_steps, progress, loop may change" in proc.stderr
    proc = run("train.py", "--resume", str(trained_run), "--preset", "cleanrl", check=False, timeout=60)
    assert proc.returncode == 2 and "preset='cleanrl' cannot apply (the run has preset='tiny')" in proc.stderr, (
        proc.stderr
    )
    assert checkpoint.read_meta(checkpoint.resolve(trained_run))["env_steps"] == 2000  # nothing ran


def test_resume_refuses_a_run_directory_another_process_is_training_in(trained_run):
    """Two processes in one run directory would interleave its metrics and checkpoints: the second stops at once,
    naming the holder, and the first's files are as they were. A lock left by a run that exited does not count:
    trained_run's own .lock is free, and the resume test above resumes a copy of it."""
    before = (trained_run / "metrics.jsonl").read_text()
    with open(trained_run / run_lock.LOCK_FILE, "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a live training process holds it
        held.truncate(0)
        held.write("pid 4242 on trainer-host\n")
        held.flush()
        proc = run("train.py", "--resume", str(trained_run), "--total-steps", "3000", check=False, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert (
        f"run directory {trained_run} is in use by another training process (pid 4242 on trainer-host)" in proc.stderr
    ), proc.stderr
    assert (trained_run / "metrics.jsonl").read_text() == before
    assert checkpoint.read_meta(checkpoint.resolve(trained_run))["env_steps"] == 2000


def test_evaluate_cli_and_video(trained_run, tmp_path):
    gif = tmp_path / "agent.gif"
    out = run(
        "-m",
        "jax_ddqn.evaluate",
        str(trained_run),
        "--episodes",
        "2",
        "--eps",
        "0.5",
        "--video",
        str(gif),
        "--json-out",
        str(tmp_path / "eval.json"),
    ).stdout
    assert "+-" in out and "actions:" in out and "at eps 0.5, online net" in out
    result = json.loads((tmp_path / "eval.json").read_text())
    assert result["policy"] == "online" and result["env_steps"] == 2000  # the latest checkpoint's agent steps
    assert result["episodes"] == 2 and len(result["returns"]) == 2
    assert abs(sum(result["action_distribution"].values()) - 1.0) < 1e-6
    assert result["min"] <= result["mean"] <= result["max"] and result["mean_length"] > 0
    import imageio.v2 as imageio

    frames = imageio.mimread(gif)
    assert frames[0].shape[:2] == (210, 160)


def test_evaluate_refuses_the_averaged_net_of_a_run_that_kept_none(trained_run):
    proc = run("-m", "jax_ddqn.evaluate", str(trained_run), "--policy", "averaged", check=False, timeout=120)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "keeps no averaged net (its run trained with policy_average_tau 0)" in proc.stderr
    assert "policy 'online'" in proc.stderr


def test_checkpoint_roundtrip_gives_identical_q_values(trained_run):
    c, params, ckpt = load_agent(trained_run)
    obs = np.random.default_rng(0).integers(0, 256, (5,) + c.obs_shape, dtype=np.uint8)
    learner = make_learner(c, 6)
    state = checkpoint.restore_learner(ckpt, learner.init(jax.random.PRNGKey(1)))
    np.testing.assert_array_equal(learner.q_values(params, obs), learner.q_values(state.params, obs))
    assert int(state.update_count) > 0


def test_corrupt_and_mismatched_checkpoints_are_refused(trained_run, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(checkpoint.resolve(trained_run), bad)
    data = (bad / "learner.msgpack").read_bytes()
    (bad / "learner.msgpack").write_bytes(data[: len(data) // 2])
    c = preset("tiny")
    template = make_learner(c, 6).init(jax.random.PRNGKey(0))
    with pytest.raises(checkpoint.CheckpointError, match="corrupt learner.msgpack"):
        checkpoint.restore_learner(bad, template)
    other = make_learner(preset("tiny", screen_size=84), 6).init(jax.random.PRNGKey(0))
    with pytest.raises(checkpoint.CheckpointError, match="different network"):
        checkpoint.restore_learner(trained_run, other)
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.resolve(tmp_path / "nothing-here")
    proc = run("-m", "jax_ddqn.evaluate", str(tmp_path / "nothing-here"), check=False)
    assert proc.returncode != 0 and "no checkpoint" in proc.stderr


def test_refuses_to_overwrite_a_different_run(trained_run):
    proc = run("train.py", *TINY, "--run-dir", str(trained_run), "--total-steps", "100", "--seed", "5", check=False)
    assert proc.returncode == 2
    assert "already holds a run" in proc.stderr and "seed" in proc.stderr


@pytest.mark.parametrize(
    "args,message",
    [
        (["--game", "pongg"], "unknown game 'pongg'"),
        (["--gamma", "1.5"], "invalid gamma=1.5: must be in [0, 1]"),
        (["--learning-rate", "-1"], "invalid learning_rate=-1.0"),
        (["--batch-size", "512", "--warmup-env-steps", "256"], "invalid batch_size=512"),
        (["--warmup-env-steps", "9000"], "invalid warmup_env_steps=9000: must be <= replay_capacity=4000"),
        (["--replay-capacity", "4001"], "must be a multiple of num_envs=4"),
        (["--target-tau", "0"], "invalid target_tau=0.0: must be in (0, 1]"),
        (["--eps-end", "0.5", "--eps-start", "0.2"], "invalid eps_end=0.5: must be <= eps_start=0.2"),
        (["--env-steps-per-update", "3"], "invalid env_steps_per_update=3"),
        (["--preset", "turbo"], "invalid preset='turbo'"),
        (["--preset", "default"], "invalid preset='default': preset 'default' is now named 'ddqn'"),
        (["--crop-top", "100", "--crop-bottom", "100"], "invalid crop_bottom=100: crop_top + crop_bottom must leave"),
        (["--crop-top", "300"], "invalid crop_top=300: crop_top + crop_bottom must leave at least 50 of the 210"),
    ],
)
def test_bad_input_fails_early_naming_the_field(args, message, tmp_path):
    proc = run("train.py", *TINY, "--run-dir", str(tmp_path / "r"), *args, check=False, timeout=60)
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr
    assert not (tmp_path / "r").exists()  # nothing was started
