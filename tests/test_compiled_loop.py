"""`--loop compiled` (act, ALE's XLA FFI step, add and learn in one lax.scan) is the host loop, moved.

Same seed, same config: the same episodes, the same replay buffer and the same learner, on real Pong.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jax_ddqn import checkpoint, replay
from jax_ddqn.config import ConfigError, preset
from jax_ddqn.learner import make_learner
from jax_ddqn.loop import train
from jax_ddqn.run_log import read_metrics


def _run(tmp_path, loop: str, **overrides):
    # 4 envs x 600 steps with 500-step truncation: episodes end (and reset steps happen) mid-chunk;
    # a 112-step log interval gives chunks of 28 steps, so the last one runs past total_env_steps.
    c = preset("tiny", loop=loop, total_env_steps=2_400, max_episode_frames=2_000, log_every_env_steps=112,
               checkpoint_every_env_steps=0, checkpoint_buffer=True, progress=False, run_dir=str(tmp_path / loop),
               **overrides)
    train(c)
    metrics = read_metrics(c.run_dir)
    ckpt = checkpoint.list_checkpoints(c.run_dir)[-1]
    learner = make_learner(c, 6)
    state = checkpoint.restore_learner(ckpt, learner.init(jax.random.PRNGKey(99)))
    buffer = checkpoint.restore_replay(ckpt, replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack))
    return metrics, state, buffer


def test_compiled_loop_matches_host_loop_on_a_fixed_seed(tmp_path):
    host_metrics, host_state, host_buffer = _run(tmp_path, "host")
    compiled_metrics, compiled_state, compiled_buffer = _run(tmp_path, "compiled")

    def episodes(metrics):
        return [(m["env_step"], m["score"], m["length"], round(m["epsilon"], 6)) for m in metrics
                if m["kind"] == "episode"]

    assert len(episodes(host_metrics)) >= 4
    assert episodes(compiled_metrics) == episodes(host_metrics)
    for kind in ("train", "end"):
        host_steps = [m["env_step"] for m in host_metrics if m["kind"] == kind]
        assert [m["env_step"] for m in compiled_metrics if m["kind"] == kind] == host_steps
    host_losses = [m["loss"] for m in host_metrics if m["kind"] == "train" and "loss" in m]
    compiled_losses = [m["loss"] for m in compiled_metrics if m["kind"] == "train" and "loss" in m]
    assert len(host_losses) > 10
    np.testing.assert_allclose(compiled_losses, host_losses, rtol=1e-4)

    for name in ("frames", "action", "reward", "done", "valid", "first", "write_index", "size"):
        np.testing.assert_array_equal(getattr(compiled_buffer, name), getattr(host_buffer, name), err_msg=name)
    assert int(compiled_state.update_count) == int(host_state.update_count) > 0
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
                 compiled_state.params, host_state.params)


@pytest.mark.parametrize("overrides,field", [
    (dict(eps_schedule="per-episode"), "eps_schedule"),
    (dict(conv_impl="xla"), "conv_impl"),
])
def test_compiled_loop_refuses_what_it_cannot_run(overrides, field):
    with pytest.raises(ConfigError, match=f"invalid {field}=.*with loop='compiled'"):
        preset("tiny", loop="compiled", **overrides)
