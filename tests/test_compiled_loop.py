"""`--loop compiled` (act, ALE's XLA FFI step, add and learn in one lax.scan) is the host loop, moved.

Same seed, same config: the same episodes, evaluations, replay buffer and learner, on real Pong, with each run
stopped half-way and resumed from its checkpoint. Two shapes of the replay ratio: K = 8 updates per call on every
env step (8 envs, with the extension switches on and evaluation running), and one update every second env step.

The two cases stop their first segment in the two ways a run stops: every-2nd-step at its total_env_steps (the
resume raises it, and the last chunk of each segment runs past its total); K8-extensions by a SIGTERM at a fixed
env step, the resume keeping the total. PER's beta schedule spans total_env_steps, so a resume that raised it would
compile both loops' learner programs a second time (about 35 of the case's 175 CPU seconds on 2 cores); kept, the
resumed segment reads them from the compilation cache.
"""

from __future__ import annotations

import dataclasses
import signal

import jax
import numpy as np
import pytest

import jax_ddqn.loop as loop_module
from jax_ddqn import checkpoint, host_loop, replay, stepping
from jax_ddqn.config import ConfigError, preset
from jax_ddqn.learner import make_learner
from jax_ddqn.loop import train
from jax_ddqn.run_log import read_metrics

CASES = {
    # K = 8 (the default's shape); eval every 400 steps; n-step, dueling, noisy, PER and the max target in both loops.
    # 50-step episodes (200 frames, no-op starts included): every lane ends one or two. SIGTERM at step 400 of 800.
    "K8-extensions": (
        dict(
            num_envs=8,
            env_steps_per_update=1,
            replay_capacity=4_000,
            warmup_env_steps=256,
            batch_size=16,
            log_every_env_steps=80,
            eval_every_env_steps=400,
            max_episode_frames=200,
            n_step=3,
            dueling=True,
            target="max",
            per_alpha=0.6,
            noisy=True,
        ),
        400,
        800,
        "SIGTERM",
    ),
    # K = 1 every 2nd iteration; a 100-step log interval gives chunks of 25 iterations (100 env steps), so the last
    # one of each segment runs past its total_env_steps (620, then 1240); 100-step episodes (a resume restarts the
    # envs, so each segment must end some). Its chunk program is the one test_reliability's tiny() runs compile
    # (same config where it matters, chunk length included), so the suite compiles it once.
    "every-2nd-step": (
        dict(num_envs=4, env_steps_per_update=8, log_every_env_steps=100, max_episode_frames=400),
        620,
        1_240,
        "done",
    ),
}


def _run(tmp_path, loop: str, overrides: dict, first: int, total: int, stop: str, monkeypatch):
    """Train to `first` env steps, stopped there by reaching total_env_steps ("done") or by a SIGTERM the loop
    receives as it passes `first` of `total` ("SIGTERM"); then resume to `total`."""
    # Truncated episodes end (and reset steps happen) mid-chunk.
    c = preset(
        "tiny",
        loop=loop,
        total_env_steps=total,
        checkpoint_every_env_steps=0,
        checkpoint_buffer=True,
        progress=False,
        run_dir=str(tmp_path / loop),
        **overrides,
    )
    sigterm_at = [first] if stop == "SIGTERM" else []
    real_checkpoint_if_due = loop_module.checkpoint_if_due

    def checkpoint_if_due(run):  # the loop's last check of each pass; the stop flag is read right after it
        if sigterm_at and run.counters.env_steps >= sigterm_at[0]:
            sigterm_at.clear()
            # The loop's handler, or this would end pytest itself; it runs before raise_signal returns.
            assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN, None)
            signal.raise_signal(signal.SIGTERM)
        return real_checkpoint_if_due(run)

    monkeypatch.setattr(loop_module, "checkpoint_if_due", checkpoint_if_due)
    first_states = []
    real_advance = {cls: cls.advance for cls in (host_loop.HostSteps, stepping.CompiledSteps)}

    def recording(cls):
        def advance(self, states, *args):
            if not getattr(self, "_recorded", False):
                first_states.append(jax.device_get(states[0].learner))
                self._recorded = True
            return real_advance[cls](self, states, *args)

        return advance

    for cls in real_advance:
        monkeypatch.setattr(cls, "advance", recording(cls))
    summary = train(dataclasses.replace(c, total_env_steps=first) if stop == "done" else c)
    assert (summary["reason"], summary["env_steps"]) == (stop, first) and not sigterm_at
    train(c, resume=True)
    ckpts = checkpoint.list_checkpoints(c.run_dir)
    learner = make_learner(c, 6)
    template = learner.init(jax.random.PRNGKey(99))
    half = checkpoint.restore_learner(ckpts[0], template)
    assert checkpoint.read_meta(ckpts[0])["env_steps"] == first
    # Resume continuity: the learner the resumed segment starts from is the checkpoint's, whole.
    jax.tree.map(np.testing.assert_array_equal, first_states[1], jax.device_get(half))
    state = checkpoint.restore_learner(ckpts[-1], template)
    buffer = checkpoint.restore_replay(ckpts[-1], replay.init(c.replay_capacity, c.num_envs, (42, 42), c.frame_stack))
    return c, read_metrics(c.run_dir), state, buffer


@pytest.mark.parametrize("case", CASES)
def test_compiled_loop_matches_host_loop_across_a_resume(tmp_path, monkeypatch, case):
    overrides, first, total, stop = CASES[case]
    c, host_metrics, host_state, host_buffer = _run(tmp_path, "host", overrides, first, total, stop, monkeypatch)
    _, compiled_metrics, compiled_state, compiled_buffer = _run(
        tmp_path, "compiled", overrides, first, total, stop, monkeypatch
    )

    def episodes(metrics):
        return [
            (m["env_step"], m["score"], m["length"], round(m["epsilon"], 6)) for m in metrics if m["kind"] == "episode"
        ]

    assert len(episodes(host_metrics)) >= 4
    assert episodes(compiled_metrics) == episodes(host_metrics)
    for step, _, _, eps in episodes(host_metrics):  # epsilon carries on across the resume, in env steps
        assert eps == round(stepping.epsilon(c, step - c.num_envs, 0), 6)
    for kind in ("train", "end", "start"):
        host_steps = [m["env_step"] for m in host_metrics if m["kind"] == kind]
        assert [m["env_step"] for m in compiled_metrics if m["kind"] == kind] == host_steps
    evals = [(m["env_step"], m["mean"]) for m in host_metrics if m["kind"] == "eval"]
    assert [(m["env_step"], m["mean"]) for m in compiled_metrics if m["kind"] == "eval"] == evals
    assert len(evals) == (2 if c.eval_every_env_steps else 0)
    host_losses = [m["loss"] for m in host_metrics if m["kind"] == "train" and "loss" in m]
    compiled_losses = [m["loss"] for m in compiled_metrics if m["kind"] == "train" and "loss" in m]
    assert len(host_losses) >= 5
    np.testing.assert_allclose(compiled_losses, host_losses, rtol=1e-4)
    updates = [m["updates"] for m in host_metrics if m["kind"] == "train"]
    assert updates == sorted(updates) and updates[-1] <= int(host_state.update_count)  # no reset on resume

    for name in ("frames", "action", "reward", "done", "valid", "first", "write_index", "size"):
        np.testing.assert_array_equal(getattr(compiled_buffer, name), getattr(host_buffer, name), err_msg=name)
    assert int(compiled_state.update_count) == int(host_state.update_count) > 0
    adam_count = [x for x in jax.tree.leaves(host_state.opt_state) if np.ndim(x) == 0][0]
    assert int(adam_count) == int(host_state.update_count)  # the optimizer carried on too
    np.testing.assert_array_equal(compiled_state.rng, host_state.rng)
    for a, b in ((compiled_state.params, host_state.params), (compiled_state.target_params, host_state.target_params)):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6), a, b)


@pytest.mark.parametrize(
    "overrides,field",
    [
        (dict(eps_schedule="per-episode"), "eps_schedule"),
        (dict(conv_impl="xla"), "conv_impl"),
    ],
)
def test_compiled_loop_refuses_what_it_cannot_run(overrides, field):
    with pytest.raises(ConfigError, match=f"invalid {field}=.*with loop='compiled'"):
        preset("tiny", loop="compiled", **overrides)
