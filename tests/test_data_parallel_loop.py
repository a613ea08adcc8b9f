"""`--num-devices D`: the compiled loop data parallel over D devices (CompiledSteps with a mesh, jax_ddqn/loop.py).

The tiny preset on real Pong with num_devices=2 on two simulated CPU devices, run to FIRST agent steps and resumed
through the CLI to TOTAL. As in tests/test_parallel.py, JAX fixes its device count when its backend starts and the
rest of the suite runs on one device, so the run happens in a subprocess (`python -m tests.test_data_parallel_loop
OUT`), which saves each device's copy of the learner and of its replay shard where a segment ends and where the
resumed one starts; the tests below compare those in numpy, and read the run directory it leaves.
Mutations each test was run against and caught are named in its docstring.
"""

from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from jax_ddqn import checkpoint
from jax_ddqn.config import ConfigError, preset
from jax_ddqn.loop import train
from jax_ddqn.run_log import read_metrics
from tests.simulated_devices import run_on_simulated_devices

DEVICES = 2
# Global agent steps (8 lanes per iteration: 4 per device); warm-up is the preset's 256. 50-step episodes (200
# frames): every lane ends one in each segment. An evaluation at the end of each segment plays device 0's params.
FIRST, TOTAL = 512, 1_024
TINY = {
    "max_episode_frames": 200,
    "log_every_env_steps": 128,
    "checkpoint_every_env_steps": 0,
    "eval_every_env_steps": 512,
    "eval_episodes": 2,
    "progress": False,
}


# --- the two-device run (runs in the subprocess) -------------------------------------------------------------


def two_device_run(out: Path) -> dict[str, np.ndarray]:
    import train as train_cli
    from jax_ddqn import loop, stepping
    from tests.test_parallel import per_device

    assert jax.device_count() == DEVICES, jax.devices()
    results = {}
    real_advance, real_finish = stepping.CompiledSteps.advance, loop.finish
    segment = iter(range(2))
    current = {}

    def advance(self, states, *args):  # what each segment's first chunk starts from
        if not getattr(self, "_recorded", False):
            self._recorded, current["k"] = True, next(segment)
            results.update(per_device(f"start{current['k']}", (states[0].learner, states[0].replay)))
        return real_advance(self, states, *args)

    def finish(run, reason):  # what each segment ends with (and checkpoints)
        results.update(per_device(f"end{current['k']}", (run.state.learner, run.state.replay)))
        return real_finish(run, reason)

    stepping.CompiledSteps.advance, loop.finish = advance, finish
    run_dir = out / "run"
    train(preset("tiny", num_devices=DEVICES, total_env_steps=FIRST, run_dir=str(run_dir), **TINY))
    results["resume_rc"] = np.array(
        train_cli.main(["--resume", str(run_dir), "--total-steps", str(TOTAL), "--no-progress"])
    )
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        rc = train_cli.main(
            ["--preset", "tiny", "--num-devices", "3", "--run-dir", str(out / "three"), "--no-progress"]
        )
    results["three_rc"], results["three_stderr"] = np.array(rc), np.array(stderr.getvalue())
    results["three_made_run_dir"] = np.array((out / "three").exists())
    return results


# --- the tests (this process, numpy only) --------------------------------------------------------------------


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    out = tmp_path_factory.mktemp("data-parallel")
    run_on_simulated_devices("tests.test_data_parallel_loop", out, DEVICES)
    return out / "run", dict(np.load(out / "results.npz"))


def group(results, prefix: str) -> dict[str, np.ndarray]:
    return {k[len(prefix) + 1 :]: v for k, v in results.items() if k.startswith(prefix + "/")}


def learner_and_shards(results, prefix: str, device: int) -> tuple[dict, dict]:
    """One device's copy of the (state, buffer) saved under `prefix`: the learner's leaves and its replay shard's."""
    leaves = group(results, f"{prefix}/device{device}")
    return (
        {k: v for k, v in leaves.items() if k.startswith("[0]")},
        {k: v for k, v in leaves.items() if k.startswith("[1]")},
    )


def test_every_device_ends_with_the_same_learner(run):
    """Params, target params, Adam's state, update count and rng: bit for bit the same on both devices, and learned.

    Caught: the learner made without data_axis (each device steps on its own batch: the params part after the
    first update)."""
    _, results = run
    for k in range(2):
        state0, _ = learner_and_shards(results, f"end{k}", 0)
        state1, _ = learner_and_shards(results, f"end{k}", 1)
        assert sorted(state0) == sorted(state1) and any(".params" in name for name in state0)
        for name, value in state0.items():
            np.testing.assert_array_equal(state1[name], value, err_msg=f"segment {k}: {name}")
    start, _ = learner_and_shards(results, "start0", 0)
    end, _ = learner_and_shards(results, "end1", 0)
    assert int(end["[0].update_count"]) > 0
    assert all(not np.array_equal(end[name], start[name]) for name in start if name.startswith("[0].params"))


def test_the_devices_replay_shards_hold_different_experience(run):
    """Each device steps its own env with its own acting keys, so the two shards of the final checkpoint differ
    in frames and in most actions (random actions during warm-up agree 1 time in 6 by chance).

    Caught: act_key not folded with the device index (both devices take the same actions: the action check)."""
    run_dir, _ = run
    with np.load(checkpoint.list_checkpoints(run_dir)[-1] / "replay.npz") as shards:
        frames, action, size = shards["frames"], shards["action"], shards["size"]
    assert frames.shape[0] == DEVICES and size[0] == size[1] > 0  # each device added a row per lane per step
    rows = int(size[0])
    assert not np.array_equal(frames[0, :rows], frames[1, :rows])
    assert (action[0, :rows] != action[1, :rows]).mean() > 0.5


def test_resume_restores_the_learner_and_each_devices_replay_shard_exactly(run):
    """The resumed segment's first chunk starts, on each device, from the learner and the replay shard that
    device ended the first segment with (saved as one learner and shards stacked [D, ...], re-sharded).

    Caught: the restored shards placed in reverse (device 0 given device 1's shard)."""
    _, results = run
    for d in range(DEVICES):
        end_state, end_shard = learner_and_shards(results, "end0", d)
        start_state, start_shard = learner_and_shards(results, "start1", d)
        assert sorted(start_state) == sorted(end_state) and sorted(start_shard) == sorted(end_shard)
        for name in end_state:
            np.testing.assert_array_equal(start_state[name], end_state[name], err_msg=f"device {d}: {name}")
        for name in end_shard:
            np.testing.assert_array_equal(start_shard[name], end_shard[name], err_msg=f"device {d}: {name}")
    _, shard0 = learner_and_shards(results, "end0", 0)
    _, shard1 = learner_and_shards(results, "end0", 1)
    assert not np.array_equal(shard0["[1].frames"], shard1["[1].frames"])  # so a swap would show


def test_the_run_logs_every_devices_episodes_a_finite_loss_and_device_0s_evaluations(run):
    """Caught: only device 0's lanes' episodes logged (4, not 8, episodes end in the first segment)."""
    run_dir, results = run
    assert int(results["resume_rc"]) == 0
    assert [checkpoint.read_meta(p)["env_steps"] for p in checkpoint.list_checkpoints(run_dir)] == [FIRST, TOTAL]
    metrics = read_metrics(run_dir)
    first_segment = [m for m in metrics if m["kind"] == "episode" and m["env_step"] <= FIRST]
    assert len(first_segment) >= 8 and all(m["env_step"] % 8 == 0 for m in first_segment)
    losses = [m["loss"] for m in metrics if m["kind"] == "train" and "loss" in m]
    assert len(losses) >= 5 and np.isfinite(losses).all()
    with np.load(checkpoint.list_checkpoints(run_dir)[-1] / "replay.npz") as shards:
        rows = int(shards["size"][0])
    fills = [m["buffer_fill"] for m in metrics if m["kind"] == "train"]
    assert fills[-1] == rows * 8  # every device's transitions: rows per lane x 4 lanes x 2 devices
    evals = [m for m in metrics if m["kind"] == "eval"]
    assert [m["env_step"] for m in evals] == [FIRST, TOTAL] and all(np.isfinite(m["mean"]) for m in evals)


def test_more_devices_than_there_are_is_a_clean_error(run):
    """train.py exits 2 with a message naming the device count, before touching the run directory."""
    _, results = run
    assert int(results["three_rc"]) == 2
    message = str(results["three_stderr"])
    assert "error: invalid num_devices=3" in message and "2 devices there are" in message, message
    assert "Traceback" not in message and not bool(results["three_made_run_dir"])


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"num_devices": 0}, "invalid num_devices=0: must be >= 1"),
        ({"num_devices": 2, "loop": "host"}, "invalid num_devices=2: must be 1 with loop='host'"),
        ({"num_devices": 2, "num_seeds": 2}, "invalid num_devices=2: must be 1 with num_seeds=2"),
    ],
)
def test_bad_num_devices_is_refused(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        preset("tiny", **overrides)


def test_two_devices_on_one_is_a_config_error(tmp_path):
    """This process has one device: set-up refuses before it makes an env or the run directory."""
    c = preset("tiny", num_devices=2, run_dir=str(tmp_path / "run"), progress=False)
    with pytest.raises(ConfigError, match="invalid num_devices=2: must be from 1 to the 1 devices there are"):
        train(c)
    assert not (tmp_path / "run").exists()


if __name__ == "__main__":
    out = Path(sys.argv[1])
    np.savez(out / "results.npz", **two_device_run(out))
