"""Nothing lost: SIGKILL at random moments, SIGTERM, a full disk, a non-finite loss; runs reproducible."""

from __future__ import annotations

import errno
import json
import math
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jax_ddqn import checkpoint, replay
from jax_ddqn.config import preset
from jax_ddqn.evaluate import load_agent
from jax_ddqn.learner import make_learner
from jax_ddqn.loop import NonFiniteError, next_on_grid, train
from jax_ddqn.run_log import read_metrics

ROOT = Path(__file__).resolve().parents[1]
TINY = [sys.executable, "train.py", "--preset", "tiny", "--no-progress"]


def start(args, **kw):
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def wait_for_checkpoint(run_dir: Path, proc, timeout=300):  # a fresh process compiles first: minutes under load
    deadline = time.time() + timeout
    while not checkpoint.list_checkpoints(run_dir):
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "no checkpoint appeared"
        time.sleep(0.2)


def assert_metrics_clean(run_dir: Path):
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]  # every line parses: none is torn
    episodes = [(r["env_step"], r["episode"]) for r in records if r["kind"] == "episode"]
    assert len(episodes) == len(set(episodes)), "duplicated episode records"
    numbers = [e for _, e in episodes]
    assert numbers == sorted(numbers), "episode numbers went backwards"
    return records


def test_sigkill_at_random_points_then_resume(tmp_path):
    run_dir = tmp_path / "killed"
    rng = np.random.default_rng(0)
    args = ["--run-dir", str(run_dir), "--total-steps", "2400", "--checkpoint-every", "400"]
    proc = start(TINY + args)
    wait_for_checkpoint(run_dir, proc)
    for _ in range(2):
        time.sleep(float(rng.uniform(0.0, 2.0)))
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        last = checkpoint.list_checkpoints(run_dir)[-1]
        saved_steps = checkpoint.read_meta(last)["env_steps"]
        template = make_learner(preset("tiny"), 6).init(jax.random.PRNGKey(0))
        checkpoint.restore_learner(last, template)  # whole and loadable
        proc = start([sys.executable, "train.py", "--resume", str(run_dir), "--no-progress"])
        out_line = proc.stdout.readline()
        assert f"resumed at {saved_steps} env steps" in out_line, out_line
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    records = assert_metrics_clean(run_dir)
    assert records[-1]["kind"] == "end" and records[-1]["env_step"] == 2400


@pytest.mark.parametrize("loop", ["host", "compiled"])
def test_sigterm_writes_final_checkpoint_and_exits_cleanly(tmp_path, loop):
    run_dir = tmp_path / "term"
    proc = start(
        TINY + ["--run-dir", str(run_dir), "--total-steps", "200000", "--checkpoint-every", "100000", "--loop", loop]
    )
    deadline = time.time() + 300  # as wait_for_checkpoint's: the wait ends when the record appears
    while not [r for r in read_metrics(run_dir) if r["kind"] == "train"]:
        assert time.time() < deadline and proc.poll() is None
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "stopped (SIGTERM)" in out
    meta = checkpoint.read_meta(checkpoint.resolve(run_dir))
    assert 0 < meta["env_steps"] < 200000
    assert read_metrics(run_dir)[-1] == {
        "kind": "end",
        "env_step": meta["env_steps"],
        "reason": "SIGTERM",
        "episodes": meta["counters"]["episodes"],
    }


def tiny(tmp_path, **kw):
    return preset(
        "tiny",
        **{
            **dict(run_dir=str(tmp_path / "run"), progress=False, total_env_steps=1200, checkpoint_every_env_steps=400),
            **kw,
        },
    )


def test_full_disk_keeps_previous_checkpoint_and_metrics(tmp_path, monkeypatch):
    real_write = checkpoint._write
    calls = {"n": 0}

    def flaky_write(path, data):
        calls["n"] += 1
        if calls["n"] > 2:  # the first checkpoint (learner + meta) lands, later ones hit a full disk
            raise OSError(errno.ENOSPC, "No space left on device")
        real_write(path, data)

    monkeypatch.setattr(checkpoint, "_write", flaky_write)
    with pytest.raises(checkpoint.CheckpointError, match="final checkpoint could not be written"):
        train(tiny(tmp_path))
    run_dir = tmp_path / "run"
    kept = checkpoint.list_checkpoints(run_dir)
    assert [p.name for p in kept] == ["step_000000000400"]
    assert not list((run_dir / "checkpoints").glob(".tmp-*"))
    records = assert_metrics_clean(run_dir)
    warnings = [r for r in records if r["kind"] == "warning"]
    assert warnings and "No space left on device" in warnings[0]["message"]


@pytest.fixture
def poisoned_after_150_updates(monkeypatch):
    """The training loop's learner, made to turn its params and metrics NaN once it passes 150 updates."""
    import jax_ddqn.loop as loop_module

    real = loop_module.make_learner

    def poisoned(c, n_actions, **kw):
        learner = real(c, n_actions, **kw)

        def learn(state, buffer):
            state, buffer, metrics = learner.learn(state, buffer)
            bad = state.update_count > 150
            params = jax.tree.map(lambda p: jax.numpy.where(bad, jax.numpy.nan, p), state.params)
            return (
                state._replace(params=params),
                buffer,
                {k: jax.numpy.where(bad, jax.numpy.nan, v) for k, v in metrics.items()},
            )

        return learner._replace(learn=learn)

    monkeypatch.setattr(loop_module, "make_learner", poisoned)


@pytest.mark.parametrize("loop", ["host", "compiled"])
def test_nonfinite_loss_stops_with_last_good_checkpoint(tmp_path, poisoned_after_150_updates, loop):
    with pytest.raises(NonFiniteError, match="Last good checkpoint kept: .*step_") as info:
        train(tiny(tmp_path, log_every_env_steps=100, loop=loop))
    errors = [r for r in read_metrics(tmp_path / "run") if r["kind"] == "error"]
    assert errors and "non-finite" in errors[0]["message"]
    kept = checkpoint.list_checkpoints(tmp_path / "run")[-1]
    assert kept.name in str(info.value)
    # Updates pass 150 (the poison) at about env step 860: the step-800 checkpoint is the last good one.
    assert checkpoint.read_meta(kept)["env_steps"] == 800 and errors[0]["env_step"] == 900


def metrics_of(tmp_path, name, seed):
    # Logging every 100 steps gives the compiled loop chunks of 25 iterations, as tiny() above (gcd of its 500-step
    # log and 400-step checkpoint intervals): at seed 0 the chunk program is the one the tests above compiled, read
    # from the compilation cache. Every other log interval compiles one more (about 16 s on 2 cores).
    c = preset(
        "tiny",
        run_dir=str(tmp_path / name),
        progress=False,
        total_env_steps=800,
        seed=seed,
        checkpoint_every_env_steps=0,
        log_every_env_steps=100,
    )
    train(c)
    drop = {"steps_per_s", "wall_s"}
    return [
        {k: v for k, v in r.items() if k not in drop}
        for r in read_metrics(tmp_path / name)
        if r["kind"] in ("train", "episode")
    ]


def test_same_seed_same_numbers_different_seed_different(tmp_path):
    a, b = metrics_of(tmp_path, "a", 0), metrics_of(tmp_path, "b", 0)
    assert a == b and any("loss" in r for r in a)
    c = metrics_of(tmp_path, "c", 1)
    assert c != a
    init = lambda s: make_learner(preset("tiny"), 6).init(jax.random.PRNGKey(s)).params
    kernels = lambda s: [x for x in jax.tree.leaves(init(s)) if x.ndim > 1]
    assert all(not np.array_equal(a, b) for a, b in zip(kernels(0), kernels(1)))


class _Payload:
    """Unpickling this writes a file: a loader that unpickles would run it."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path(self.marker).touch, ())


def test_loading_refuses_a_pickled_replay_and_never_runs_it(tmp_path):
    """Catches: np.load(..., allow_pickle=True) in restore_replay (the payload would run); a text search of the
    source, which this replaces, cannot see a loader that unpickles through a library call."""
    c = preset("tiny")
    learner = make_learner(c, 6)
    buffer = replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack)
    ckpt = checkpoint.save(tmp_path / "run", 0, learner.init(jax.random.PRNGKey(0)), dict(config={}), buffer)
    marker = tmp_path / "payload-ran"
    arrays = {name: np.asarray(x) for name, x in buffer._asdict().items()}
    arrays["reward"] = np.array([_Payload(marker)], dtype=object)  # np.savez pickles object arrays
    np.savez(ckpt / "replay.npz", **arrays)
    with pytest.raises(checkpoint.CheckpointError, match="missing or corrupt replay.npz"):
        checkpoint.restore_replay(ckpt, buffer)
    assert not marker.exists()
    assert pickle.loads(pickle.dumps(_Payload(marker))) is None and marker.exists()  # the payload is live


def test_checkpoint_round_trip_returns_the_state_that_was_saved(tmp_path):
    """Every part of the learner and the buffer comes back as it was before saving, not merely as another
    restore would give it. Catches: a restore that keeps the template's optimizer state, target params, update
    count or RNG (only params loaded); a replay field restored from the template."""
    c = preset("tiny", target_update_every_updates=3)
    learner = make_learner(c, 6)
    state = learner.init(jax.random.PRNGKey(1))
    buffer = replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack)
    rng = np.random.default_rng(0)
    for i in range(30):
        buffer = replay.add(
            buffer,
            replay.StepRow(
                jax.numpy.asarray(rng.integers(0, 256, (4, 42, 42), dtype=np.uint8)),
                rng.integers(0, 6, 4),
                rng.choice([-1.0, 1.0], 4).astype(np.float32),
                rng.random(4) < 0.2,
                rng.random(4) < 0.9,
                np.full(4, i == 0),
            ),
        )
    learn = jax.jit(learner.learn)
    for _ in range(4):
        state, _, _ = learn(state, buffer)
    assert not all(
        np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(state.target_params))
    )
    ckpt = checkpoint.save(tmp_path / "run", 120, state, dict(config={}), buffer)
    template = learner.init(jax.random.PRNGKey(2))  # another init: nothing may leak through from it
    restored = checkpoint.restore_learner(ckpt, template)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(restored), jax.device_get(state))
    back = checkpoint.restore_replay(ckpt, replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack))
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(back), jax.device_get(buffer))


def test_nonfinite_without_stop_rolls_back_and_finishes(tmp_path, poisoned_after_150_updates):
    """stop_on_nonfinite=False: a learner that goes NaN is rolled back to its last finite state and the run
    goes on to its end. Catches: a rollback that keeps the NaN state (the final checkpoint would hold NaNs);
    a rollback that stops the run anyway."""
    result = train(tiny(tmp_path, log_every_env_steps=100, stop_on_nonfinite=False))
    assert result["reason"] == "done" and result["env_steps"] == 1200
    warnings = [r for r in read_metrics(tmp_path / "run") if r["kind"] == "warning"]
    assert warnings and all("rolled back" in w["message"] for w in warnings)
    final = checkpoint.restore_learner(
        checkpoint.resolve(tmp_path / "run"), make_learner(preset("tiny"), 6).init(jax.random.PRNGKey(0))
    )
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(final.params))
    assert int(final.update_count) <= 150


def test_resume_without_checkpointed_buffer_refills_it(tmp_path, capsys):
    c = tiny(tmp_path, checkpoint_buffer=False, total_env_steps=800)
    train(c)
    ckpt = checkpoint.resolve(tmp_path / "run")
    assert not (ckpt / "replay.npz").exists() and not checkpoint.read_meta(ckpt)["has_replay"]
    import dataclasses

    train(dataclasses.replace(c, total_env_steps=1200), resume=True)
    assert "resumed at 800 env steps; replay buffer refilling from empty" in capsys.readouterr().out
    start = [r for r in read_metrics(tmp_path / "run") if r["kind"] == "start"][-1]
    assert start["env_step"] == 800


def test_best_eval_learner_is_kept_and_loadable(tmp_path, monkeypatch):
    import jax_ddqn.loop as loop

    scores = iter([-5.0, -2.0, -9.0])  # the second evaluation is the best
    monkeypatch.setattr(
        loop,
        "evaluate",
        lambda *a, **k: dict(mean=next(scores), std=0.0, min=0.0, max=0.0, eps=k["eps"], sticky_action_prob=0.0),
    )
    train(tiny(tmp_path, eval_every_env_steps=400))
    run_dir = tmp_path / "run"
    evals = [r for r in read_metrics(run_dir) if r["kind"] == "eval"]
    assert [r["mean"] for r in evals] == [-5.0, -2.0, -9.0]
    meta = checkpoint.read_meta(run_dir / checkpoint.BEST)
    assert meta["env_steps"] == evals[1]["env_step"] and meta["counters"]["best_eval_mean"] == -2.0
    assert not list(run_dir.glob(".tmp-best-*")) and not list(run_dir.glob(".old-best-*"))
    config, params, ckpt = load_agent(run_dir / checkpoint.BEST)
    assert config.preset == "tiny" and jax.tree.leaves(params) and ckpt == run_dir / checkpoint.BEST


def test_a_run_resumed_off_the_grid_evaluates_and_checkpoints_on_a_fresh_runs_grid():
    """A SIGTERM checkpoint at 236k resumes with its next evaluation (and checkpoint) at 250k, as a fresh run has
    it, not at 261k. Caught: the schedule counted from the resume step (the n-step study run evaluated at 135k)."""
    assert [next_on_grid(at, 25_000) for at in (0, 24_999, 25_000, 236_000)] == [25_000, 25_000, 50_000, 250_000]
    assert next_on_grid(236_000, 0) == math.inf  # 0 turns evaluation (or checkpoints) off
