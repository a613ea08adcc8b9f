"""Throughput suite: env side, learner side, replay, side by side in one run, as ratios.

    python benchmarks/throughput.py [--quick] [--out benchmarks/results/throughput.json]

Writes the JSON and regenerates docs/benchmarks.md from it. Baselines live in this file:
the raw AtariVectorEnv for the env side, a CleanRL-style learner (numpy replay on the
host, batch transferred, one jitted update per call) and, when torch is installed
(`pip install -e '.[bench]'`), a PyTorch CPU version of the same network and update.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import resource
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from seeds import run_line  # benchmarks/seeds.py, beside this script
from seeds import runs_of as seeds_runs
from seeds import table as seeds_table

from jax_ddqn import replay
from jax_ddqn.config import present_name, preset
from jax_ddqn.envs import make_vector_env
from jax_ddqn.host_loop import HostSteps
from jax_ddqn.learner import make_learner
from jax_ddqn.machine import describe
from jax_ddqn.networks import ARCHITECTURE_LAYERS
from jax_ddqn.run_dir import Counters, RunStart, run_info
from jax_ddqn.stepping import compiled_steps, zero_metrics

ROOT = Path(__file__).resolve().parents[1]


def timed(fn, repeats: int, rounds: int = 3) -> float:
    """Median over `rounds` of the mean seconds per call over `repeats` calls (after one warm-up)."""
    fn()
    results = []
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(repeats):
            fn()
        results.append((time.perf_counter() - t) / repeats)
    return statistics.median(results)


def interleaved_ms(programs: dict, rounds: int, calls: int) -> dict[str, list[float]]:
    """Per variant, mean ms per call of each round's `calls` calls; variants alternate inside every round, so drift
    in the machine's speed hits them alike. `programs` maps a name to a no-argument call that returns its outputs."""
    times = {name: [] for name in programs}
    for _ in range(rounds):
        for name, program in programs.items():
            t = time.perf_counter()
            for _ in range(calls):
                out = program()
            jax.block_until_ready(out)
            times[name].append((time.perf_counter() - t) / calls * 1e3)
    return times


# --- env side -----------------------------------------------------------------------------


def repeated(call, n: int):
    """A no-argument call that makes `n` calls of `call`."""

    def run():
        for _ in range(n):
            call()

    return run


def fresh_start(c, learner_state) -> RunStart:
    """A fresh run's start with no run directory: the steppers read only its learner, replay, key and seed."""
    return RunStart(
        run_dir=Path(),
        info={},
        counters=Counters(),
        learner=learner_state,
        replay=replay.for_config(c),
        rows_in_buffer=0,
        act_key=jax.random.PRNGKey(1),
        env_seed=0,
        note="benchmark",
    )


def bench_env(num_envs: int, steps: int, chunk: int = 64) -> dict:
    """Steps/s of the raw vector env, our two env halves, the XLA-scan ceiling and the policy forward alone, all
    interleaved round by round, `chunk` env steps per call."""
    c = preset("ddqn", num_envs=num_envs)
    rng = np.random.default_rng(0)
    raw = make_vector_env(c, num_envs)
    raw.reset(seed=0)

    # Ours: the host loop's env half (HostSteps before warm-up ends): act with the jitted policy, add to replay, step.
    learner = make_learner(c, int(raw.single_action_space.n))
    learner_state = learner.init(jax.random.PRNGKey(0))
    params, act = learner_state.params, jax.jit(learner.act)
    host = HostSteps(dataclasses.replace(c, total_env_steps=10**9), make_vector_env(c, num_envs), learner, 0)
    start = fresh_start(c, learner_state)
    state = {"runs": [host.start(start, zero_metrics(c, int(raw.single_action_space.n), learner_state))], "i": 0}

    def host_step():  # the agent step count stays at 0, inside warm-up, so no update runs
        stepped = host.advance(state["runs"], state["i"], 0, 0)
        state["runs"], state["i"] = stepped.states, state["i"] + 1

    compiled_chunk, close_compiled = compiled_env_program(c, num_envs, chunk)
    xla_chunk, close_xla = xla_env_program(c, num_envs, chunk)
    programs = dict(
        raw=repeated(lambda: raw.step(rng.integers(0, 6, num_envs).astype(np.int32)), chunk),
        host=repeated(host_step, chunk),
        policy=repeated(
            lambda: jax.block_until_ready(act(params, state["runs"][0].lanes.obs, start.act_key, 1.0)), chunk
        ),
        compiled=compiled_chunk,
        xla_scan=xla_chunk,
    )
    for run in programs.values():
        run()  # compile and warm
    ms = {name: statistics.median(v) / chunk for name, v in interleaved_ms(programs, 5, max(1, steps // chunk)).items()}
    for close in (raw.close, host.close, close_compiled, close_xla):
        close()
    sps = {name: num_envs * 1e3 / v for name, v in ms.items()}
    return dict(
        num_envs=num_envs,
        raw_steps_per_s=sps["raw"],
        ours_steps_per_s=sps["host"],
        ratio=ms["raw"] / ms["host"],
        policy_ms=ms["policy"],
        compiled_steps_per_s=sps["compiled"],
        compiled_ratio=ms["raw"] / ms["compiled"],
        xla_scan_steps_per_s=sps["xla_scan"],
        xla_scan_ratio=ms["raw"] / ms["xla_scan"],
    )


def compiled_env_program(c, num_envs: int, chunk: int = 64):
    """(call, close): one call runs `chunk` steps of `--loop compiled` before learning starts: policy, ALE's FFI
    step and replay add in one jitted scan."""
    c = dataclasses.replace(c, num_envs=num_envs, loop="compiled", total_env_steps=10**9)
    learner = make_learner(c, 6)
    learner_state = learner.init(jax.random.PRNGKey(0))
    start = fresh_start(c, learner_state)
    metrics = zero_metrics(c, 6, learner_state)
    stepper, states = compiled_steps(c, [make_vector_env(c, num_envs)], learner, [start], metrics, None, 0)
    stepper.chunk = chunk
    holder = {"states": states, "i": 0}

    def call():  # the agent step count stays at 0, inside warm-up, so no update runs
        stepped = stepper.advance(holder["states"], holder["i"], 0, 0)
        holder["states"], holder["i"] = stepped.states, holder["i"] + stepped.iterations
        jax.block_until_ready(holder["states"][0].replay.size)

    return call, stepper.close


def bench_env_compiled(c, num_envs: int, steps: int, chunk: int = 64) -> float:
    """Seconds per step of `compiled_env_program`."""
    call, close = compiled_env_program(c, num_envs, chunk)
    seconds = timed(call, max(1, steps // chunk)) / chunk
    close()
    return seconds


def xla_env_program(c, num_envs: int, chunk: int = 64):
    """(call, close): one call runs `chunk` steps of ale-py's XLA FFI step inside a jitted lax.scan, random actions
    drawn in-graph: the env half of a fully compiled loop, with no host round trip at all."""
    env = make_vector_env(c, num_envs)
    handle, xla_reset, xla_step = env.xla()
    handle, _ = xla_reset(handle, seed=0)

    @jax.jit
    def run_chunk(handle, key):
        def body(h, k):
            h, (obs, reward, *_) = xla_step(h, jax.random.randint(k, (num_envs,), 0, 6, jnp.int32))
            return h, reward.sum()

        return jax.lax.scan(body, handle, jax.random.split(key, chunk))

    holder = {"handle": handle, "i": 0}

    def call():
        holder["handle"], rewards = run_chunk(holder["handle"], jax.random.PRNGKey(holder["i"]))
        jax.block_until_ready(rewards)
        holder["i"] += 1

    return call, env.close


# --- learner side -------------------------------------------------------------------------

# The learner figure the targets judge: K=8 updates per call, the default preset's own, and the closest to how
# training runs them (the compiled loop does every update of 64 env steps inside one call). K=1 and K=2 calls
# also pay a per-call cost that training does not (the faults columns), so they stay in the table as context.
TARGET_LEARNER = "fused_k8"
LEARNER_NAMES = {
    "fused_k8": "fused K=8",
    "fused_k2": "fused K=2",
    "fused_k1": "fused K=1",
    "fused_xla_conv_k2": "fused K=2, XLA convs",
    "unrolled_k2": "unrolled K=2",
    "unrolled_k8": "unrolled K=8",
    "plain_jax": "plain JAX",
    "torch": "PyTorch",
}  # the learner table's columns, in its order
FAULT_COLUMNS = ("fused_k1", "fused_k8", "plain_jax", "torch")  # whose page faults per call the table shows


def state_and_metrics(learner):
    """`learner.learn` without its buffer output, for timing calls that reuse one undonated buffer: a jitted
    function that returns an undonated input copies it (uniform replay leaves the buffer as it was)."""

    def learn(state, buffer):
        state, _, metrics = learner.learn(state, buffer)
        return state, metrics

    return learn


@functools.cache
def jitted_add(frame_stack: int):
    """`replay.add` jitted with the buffer donated, one per frame stack, so a buffer filled here and the program that
    adds to it afterwards share one compiled add."""
    return jax.jit(functools.partial(replay.add, frame_stack=frame_stack), donate_argnums=0)


def filled_buffer(c, rows: int = 64):
    """`rows` env iterations of random frames through `replay.add` (priorities at the running max when PER is on)."""
    buf = replay.init(
        c.replay_capacity, c.num_envs, (c.screen_size, c.screen_size), c.frame_stack, prioritized=c.per_alpha > 0
    )
    rng = np.random.default_rng(0)
    add = jitted_add(c.frame_stack)
    n = c.num_envs
    for i in range(rows):
        buf = add(
            buf,
            replay.StepRow(
                rng.integers(0, 256, (n, c.screen_size, c.screen_size), dtype=np.uint8),
                rng.integers(0, 6, n),
                rng.choice([-1.0, 0.0, 1.0], n).astype(np.float32),
                rng.random(n) < 0.05,
                np.ones(n, bool),
                np.full(n, i == 0),
            ),
        )
    return buf


def fused_program(c, rows: int = 64):
    """(call, updates per call) of our training path: add + K sampled updates inside jit per call, sampling from
    `rows` env iterations of random frames."""
    learner = make_learner(c, 6)
    holder = {"state": learner.init(jax.random.PRNGKey(0))}
    holder["buf"] = filled_buffer(c, rows)
    add = jitted_add(c.frame_stack)
    learn = jax.jit(learner.learn, donate_argnums=1)  # as the host loop: an undonated returned buffer is copied
    row = replay.StepRow(
        np.zeros((c.num_envs, c.screen_size, c.screen_size), np.uint8),
        np.zeros(c.num_envs, np.int32),
        np.zeros(c.num_envs, np.float32),
        np.zeros(c.num_envs, bool),
        np.ones(c.num_envs, bool),
        np.zeros(c.num_envs, bool),
    )

    def call():
        holder["buf"] = add(holder["buf"], row)
        holder["state"], holder["buf"], m = learn(holder["state"], holder["buf"])
        jax.block_until_ready(m)

    return call, c.num_envs // c.env_steps_per_update


def bench_fused(c, calls: int, rows: int = 64) -> float:
    """Seconds per update of `fused_program`."""
    call, k = fused_program(c, rows)
    return timed(call, calls) / k


def unrolled_program(c):
    """(call, updates per call) with the K sampled updates unrolled in Python inside the jit, instead of `learn`'s
    `lax.scan` (the shape `learn` had before; the same updates either way)."""
    learner = make_learner(c, 6)
    k = c.num_envs // c.env_steps_per_update

    def learn_unrolled(state, buffer):
        for _ in range(k):
            state, buffer, metrics = learner.sample_and_update(state, buffer)
        return state, metrics

    holder = {"state": learner.init(jax.random.PRNGKey(0))}
    buf = filled_buffer(c)
    learn = jax.jit(learn_unrolled)

    def call():
        holder["state"], m = learn(holder["state"], buf)
        jax.block_until_ready(m)

    return call, k


def plain_jax_program(c):
    """(call, 1), CleanRL pattern: numpy replay on the host, batch transferred, one jitted update a call."""
    learner = make_learner(c, 6)
    holder = {"state": learner.init(jax.random.PRNGKey(0))}
    update = jax.jit(learner.update)
    rng = np.random.default_rng(0)
    cap, side = 20_000, c.screen_size
    host_obs = rng.integers(0, 256, (cap, c.frame_stack, side, side), dtype=np.uint8)  # stacks stored whole
    host_next = rng.integers(0, 256, (cap, c.frame_stack, side, side), dtype=np.uint8)

    def call():
        idx = rng.integers(0, cap, c.batch_size)
        batch = replay.Batch(
            host_obs[idx],
            rng.integers(0, 6, c.batch_size).astype(np.int32),
            np.zeros(c.batch_size, np.float32),
            np.zeros(c.batch_size, np.float32),
            np.full(c.batch_size, c.gamma, np.float32),
            host_next[idx],
            np.ones(c.batch_size, np.float32),
        )
        holder["state"], m = update(holder["state"], batch)
        jax.block_until_ready(m)

    return call, 1


def torch_program(c):
    """(call, 1): PyTorch CPU, the same network and update; None without torch."""
    try:
        import torch
    except ImportError:
        return None
    torch.set_num_threads(os.cpu_count() or 1)
    convs, hidden, padding = ARCHITECTURE_LAYERS[c.architecture]

    def net():
        layers, ch, side = [], c.frame_stack, c.screen_size
        for f, k, s in convs:
            if padding == "SAME":  # XLA's SAME: the odd pixel of padding after, which torch's padding= cannot say
                (lo, hi), _ = jax.lax.padtype_to_pads((side, side), (k, k), (s, s), "SAME")
                layers.append(torch.nn.ZeroPad2d((lo, hi, lo, hi)))
                side += lo + hi
            layers += [torch.nn.Conv2d(ch, f, k, s), torch.nn.ReLU()]
            ch, side = f, (side - k) // s + 1
        return torch.nn.Sequential(
            *layers,
            torch.nn.Flatten(),
            torch.nn.Linear(ch * side * side, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, 6),
        )

    online, target = net(), net()
    opt = torch.optim.Adam(online.parameters(), lr=c.learning_rate, eps=c.adam_eps)
    rng = np.random.default_rng(0)
    b, side = c.batch_size, c.screen_size

    cap = 20_000  # a host replay of whole stacks, sampled like the plain-JAX baseline
    host_obs = rng.integers(0, 256, (cap, c.frame_stack, side, side), dtype=np.uint8)
    host_next = rng.integers(0, 256, (cap, c.frame_stack, side, side), dtype=np.uint8)

    def call():
        idx = rng.integers(0, cap, b)
        obs = torch.from_numpy(host_obs[idx]).float() / 255.0
        nxt = torch.from_numpy(host_next[idx]).float() / 255.0
        act = torch.from_numpy(rng.integers(0, 6, b))
        with torch.no_grad():
            best = online(nxt).argmax(1, keepdim=True)
            y = torch.zeros(b) + c.gamma * target(nxt).gather(1, best).squeeze(1)
        q = online(obs).gather(1, act[:, None]).squeeze(1)
        loss = torch.nn.functional.smooth_l1_loss(q, y)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(online.parameters(), c.max_grad_norm)
        opt.step()

    return call, 1


def update_flops(c) -> float:
    """XLA's own FLOP count for one gradient update (forward, backward, Adam), to tell compute from overhead."""
    learner = make_learner(c, 6)
    state = learner.init(jax.random.PRNGKey(0))
    stack = jnp.zeros((c.batch_size, c.frame_stack, c.screen_size, c.screen_size), jnp.uint8)
    zeros = jnp.zeros(c.batch_size, jnp.float32)
    batch = replay.Batch(stack, jnp.zeros(c.batch_size, jnp.int32), zeros, zeros, zeros + c.gamma, stack, zeros + 1)
    cost = jax.jit(learner.update).lower(state, batch).compile().cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"])


def faults_per_call(call, calls: int = 4) -> float:
    """Minor page faults per call: memory the call touches for the first time (a fresh allocation)."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(calls):
        call()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / calls


def per_update_ms(programs: dict, updates_per_round: int, rounds: int) -> dict[str, list[float]]:
    """Each round's ms per update of each (call, updates per call) program, the programs alternating round by round
    so that drift in the machine's speed hits them alike; each round runs `updates_per_round` updates of each."""
    repeats = {name: max(1, updates_per_round // k) for name, (_, k) in programs.items()}
    batched = {name: repeated(call, repeats[name]) for name, (call, _) in programs.items()}
    for run in batched.values():
        run()  # compile and warm
    times = interleaved_ms(batched, rounds, 1)
    return {name: [t / (repeats[name] * k) for t in times[name]] for name, (_, k) in programs.items()}


def bench_learners(quick: bool) -> list[dict]:
    rows = []
    # The Nature CNN at both sizes (the speed issue's network), then the default preset's own 42x42 network.
    nature = [(42, 32), (84, 32)] if quick else [(42, 32), (42, 128), (84, 32), (84, 128)]
    cases = [(side, batch, "nature") for side, batch in nature] + [(42, 32, preset("ddqn").architecture)]
    for side, batch, architecture in cases:
        shared = dict(
            screen_size=side,
            batch_size=batch,
            num_envs=8,
            replay_capacity=8_000,
            warmup_env_steps=1_000,
            architecture=architecture,
        )
        k2, k1, k8 = (preset("ddqn", env_steps_per_update=s, **shared) for s in (4, 8, 1))  # K = 8 envs / s
        xla = preset(
            "ddqn", env_steps_per_update=4, conv_impl="xla", loop="host", **shared
        )  # XLA convs: host loop only
        programs = dict(
            fused_k8=fused_program(k8),
            fused_k2=fused_program(k2),
            fused_k1=fused_program(k1),
            fused_xla_conv_k2=fused_program(xla),
            unrolled_k2=unrolled_program(k2),
            unrolled_k8=unrolled_program(k8),
            plain_jax=plain_jax_program(xla),
        )
        if (torch_update := torch_program(k2)) is not None:
            programs["torch"] = torch_update
        rounds_ms = per_update_ms(programs, updates_per_round=8 if quick else 16, rounds=5 if quick else 7)
        ms = {name: statistics.median(v) for name, v in rounds_ms.items()}
        faults = {name: faults_per_call(programs[name][0]) for name in FAULT_COLUMNS if name in programs}
        rows.append(
            dict(
                architecture=architecture,
                screen=side,
                batch=batch,
                update_gflop=update_flops(k2) / 1e9,
                **{f"{name}_ms": ms.get(name) for name in LEARNER_NAMES},
                **{f"{name}_faults_per_call": v for name, v in faults.items()},
                rounds_ms=rounds_ms,
            )
        )
        print(rows[-1], flush=True)
    return rows


def bench_replay() -> list[dict]:
    """add and sample cost at each capacity and screen, all interleaved round by round (the target is a ratio
    between capacities, so drift must hit them alike)."""
    buffers, programs = {}, {}
    for capacity in (10_000, 100_000, 1_000_000):
        for side in (42, 84):
            key = (capacity, side)
            buffers[key] = replay.init(capacity, 8, (side, side), 4)
            add = jax.jit(replay.add, donate_argnums=0)
            sample = jax.jit(lambda b, k: replay.sample(b, k, 32, 4))
            row = replay.StepRow(
                jnp.zeros((8, side, side), jnp.uint8),
                jnp.zeros(8, jnp.int32),
                jnp.zeros(8),
                jnp.zeros(8, bool),
                jnp.ones(8, bool),
                jnp.zeros(8, bool),
            )
            for _ in range(16):
                buffers[key] = add(buffers[key], row)

            def do_add(key=key, add=add, row=row):
                buffers[key] = add(buffers[key], row)
                return jax.block_until_ready(buffers[key].size)

            programs[("add", key)] = do_add
            programs[("sample", key)] = lambda key=key, sample=sample: jax.block_until_ready(
                sample(buffers[key], jax.random.PRNGKey(0))
            )
    for run in programs.values():
        run()  # compile and warm
    us = {name: statistics.median(v) * 1e3 for name, v in interleaved_ms(programs, 5, 200).items()}
    rows = [
        dict(
            capacity=capacity,
            screen=side,
            add_us=us[("add", (capacity, side))],
            sample_us=us[("sample", (capacity, side))],
            bytes_per_transition=replay.bytes_per_transition(buf),
            buffer_gib=sum(x.nbytes for x in buf) / 2**30,
        )
        for (capacity, side), buf in buffers.items()
    ]
    print(rows, flush=True)
    return rows


def bench_end_to_end(preset_name: str, loop: str, steps: int, **overrides) -> dict:
    """A preset's training steps/s, learner running (a short warm-up and a small replay: neither changes the
    per-step cost), with config `overrides` on top."""
    import tempfile

    from jax_ddqn.loop import train

    with tempfile.TemporaryDirectory() as tmp:
        bench = dict(
            loop=loop,
            total_env_steps=steps,
            warmup_env_steps=2_000,
            replay_capacity=40_000,
            run_dir=tmp,
            progress=False,
            eval_every_env_steps=0,
            checkpoint_every_env_steps=0,
            log_every_env_steps=1_000,
        )
        c = preset(preset_name, **{**bench, **overrides})
        t = time.perf_counter()
        train(c)
        wall = time.perf_counter() - t
        from jax_ddqn.run_log import read_metrics

        sps = [r["steps_per_s"] for r in read_metrics(tmp) if r["kind"] == "train" and "loss" in r][1:]
    return dict(
        preset=preset_name,
        loop=loop,
        env_steps=steps,
        overrides=overrides,
        wall_s=wall,
        learning_steps_per_s=statistics.median(sps) if sps else None,
        peak_rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    )


def gflop_per_s(l: dict, name: str) -> float | None:
    ms = l.get(f"{name}_ms")
    return None if ms is None or l.get("update_gflop") is None else l["update_gflop"] / ms * 1e3


def _learner_row(r: dict, architecture: str, screen: int) -> dict | None:
    return next(
        (
            l
            for l in r["learner"]
            if l.get("architecture", "nature") == architecture and l["screen"] == screen and l["batch"] == 32
        ),
        None,
    )


def fastest_update(l: dict) -> tuple[float, str]:
    """(ms, column name) of the row's fastest update, any implementation."""
    return min((l[f"{name}_ms"], label) for name, label in LEARNER_NAMES.items() if l.get(f"{name}_ms"))


def ratio_text(l: dict, baseline: str) -> tuple[float, str]:
    """baseline time / ours (median), with the range of the per-round ratios when the run kept its rounds: the
    variants alternate within a round, so a round's ratio compares two measurements seconds apart."""
    ratio = l[f"{baseline}_ms"] / l[f"{TARGET_LEARNER}_ms"]
    rounds = l.get("rounds_ms", {})
    if baseline not in rounds or TARGET_LEARNER not in rounds:
        return ratio, f"{ratio:.2f}x"
    paired = [b / o for b, o in zip(rounds[baseline], rounds[TARGET_LEARNER])]
    return ratio, f"{ratio:.2f}x (rounds {min(paired):.2f}-{max(paired):.2f})"


def targets(r: dict) -> list[tuple[str, str, bool, str]]:
    """The speed issue's targets, each as (target, what this run measured, met?, why, from this run's figures)."""
    rows = []
    env8 = next(e for e in r["env"] if e["num_envs"] == 8)
    raw_step_ms = 8e3 / env8["raw_steps_per_s"]
    for loop, key, sps_key in (
        ("host", "ratio", "ours_steps_per_s"),
        ("compiled", "compiled_ratio", "compiled_steps_per_s"),
    ):
        if env8.get(key) is None:
            continue
        gap_ms = 8e3 / env8[sps_key] - raw_step_ms
        why = (
            "-"
            if env8[key] >= 0.9 or "policy_ms" not in env8
            else (
                f"each 8-env step costs {gap_ms:.2f} ms more than raw's {raw_step_ms:.2f}; the Q-network forward "
                f"that picks the actions (raw draws them at random) takes {env8['policy_ms']:.2f} ms of it on its own, "
                f"on the same "
                f"2 cores as ALE, so with nothing else added the ratio could reach "
                f"{raw_step_ms / (raw_step_ms + env8['policy_ms']):.2f}x"
            )
        )
        rows.append(
            (
                f"env layer >= 0.9x raw AtariVectorEnv (8 envs, `--loop {loop}`)",
                f"{env8[key]:.2f}x",
                env8[key] >= 0.9,
                why,
            )
        )
    ours = TARGET_LEARNER
    for l in r["learner"]:
        if l["batch"] != 32:
            continue
        net = f"{l.get('architecture', 'nature')} {l['screen']}x{l['screen']}, batch 32, {LEARNER_NAMES[ours]}"
        rate = {name: gflop_per_s(l, name) for name in (ours, "plain_jax", "torch")}
        if l.get("torch_ms") is not None:
            ratio, measured = ratio_text(l, "torch")
            why = (
                "-"
                if ratio >= 1.0 or rate[ours] is None
                else (
                    f"arithmetic rate on the same {l['update_gflop']:.2f} GFLOP update: {rate[ours]:.0f} GFLOP/s here "
                    f"against PyTorch's {rate['torch']:.0f}"
                )
            )
            rows.append((f"learner >= 1.0x PyTorch CPU ({net})", measured, ratio >= 1.0, why))
        ratio, measured = ratio_text(l, "plain_jax")
        best_ms, best = fastest_update(l)
        why = (
            "-"
            if ratio >= 2.0 or rate[ours] is None
            else (
                f"plain JAX already runs {rate['plain_jax']:.0f} GFLOP/s, so 2x needs {2 * rate['plain_jax']:.0f}; "
                f"the fastest "
                f"update measured here ({best}) runs {l['update_gflop'] / best_ms * 1e3:.0f}"
            )
        )
        rows.append((f"learner >= 2x plain JAX ({net})", measured, ratio >= 2.0, why))

    def fastest_run(name):  # the preset's faster loop: what a user choosing `--loop` gets
        runs = [e for e in r["end_to_end"] if present_name(e["preset"]) == name and e["learning_steps_per_s"]]
        return max(runs, key=lambda e: e["learning_steps_per_s"], default=None)

    def update_bound(name, architecture, screen, run, needed_sps):  # why an end-to-end figure falls short
        if (l := _learner_row(r, architecture, screen)) is None:
            return "-"
        ms, steps = l[f"{ours}_ms"], preset(name).env_steps_per_update
        sps = steps * 1e3 / ms  # agent steps/s if the update were the only cost
        best_ms, best = fastest_update(l)
        return (
            f"update-bound: the update alone ({ms:.1f} ms, one per {steps} agent step{'s' * (steps > 1)}) caps it at "
            f"{sps:.0f} steps/s (the training run, minutes apart, reached {run['learning_steps_per_s'] / sps:.2f}x of "
            f"that); {needed_sps:.0f} steps/s needs an update under {steps * 1e3 / needed_sps:.2f} ms, and the fastest "
            f"update of this network measured here ({best}) took {best_ms:.1f}"
        )

    if (cleanrl := fastest_run("cleanrl")) is not None:
        sps = cleanrl["learning_steps_per_s"]
        rows.append(
            (
                f"`--preset cleanrl` end to end >= 150 agent steps/s (`--loop {cleanrl.get('loop', 'host')}`)",
                f"{sps:.0f} steps/s",
                sps >= 150,
                "-" if sps >= 150 else update_bound("cleanrl", "nature", 84, cleanrl, 150),
            )
        )
    if (default := fastest_run("ddqn")) is not None:
        share = default["learning_steps_per_s"] / env8["raw_steps_per_s"]
        d = preset("ddqn")
        rows.append(
            (
                f"`ddqn` end to end >= 0.7x the raw env limit (`--loop {default.get('loop', 'host')}`)",
                f"{share:.2f}x of raw 8-env steps/s",
                share >= 0.7,
                "-"
                if share >= 0.7
                else update_bound("ddqn", d.architecture, d.screen_size, default, 0.7 * env8["raw_steps_per_s"]),
            )
        )
    for side in sorted({x["screen"] for x in r["replay"]}):
        at = {x["capacity"]: x for x in r["replay"] if x["screen"] == side}
        lo, hi = at[min(at)], at[max(at)]
        worst = max(hi["add_us"] / lo["add_us"], hi["sample_us"] / lo["sample_us"])
        rows.append(
            (
                f"replay add/sample at {max(at):,} within 1.5x of {min(at):,} ({side}x{side})",
                f"worst {worst:.2f}x",
                worst <= 1.5,
                "-",
            )
        )
    return rows


def seeds_section(path: Path) -> list[str]:
    """`benchmarks/seeds.py`'s table, from its own JSON (its own runs, commits and machine, named here)."""
    if not path.exists():
        return []
    r = json.loads(path.read_text())
    rows, verdict = seeds_table(r)
    return [
        "## Many seeds in one program (`--num-seeds S`) against S processes",
        "",
        "Separate runs, not this page's (`benchmarks/seeds.py`, preset "
        f"`{present_name(seeds_runs(r)[0]['args']['preset'])}`); how they were measured: [seeds.md](seeds.md).",
        "",
        rows,
        "",
        verdict,
        "",
        *[run_line(i, run) + "\n" for i, run in enumerate(seeds_runs(r), 1)],
    ]


def write_markdown(result: dict, path: Path) -> None:
    r = result
    fmt = lambda v, spec=".1f": "n/a" if v is None else format(v, spec)  # noqa: E731
    lines = [
        "# Benchmarks",
        "",
        f"Generated by `python benchmarks/throughput.py{' --quick' if r['quick'] else ''}` "
        f"at commit `{r['git_commit']}` on {describe(r['machine'], r.get('cpus'))}, {r['date']}. "
        "Every ratio below compares two measurements taken in the same run, seconds apart; "
        "absolute times are context only. What each extension switch (n-step, dueling, noisy, prioritized "
        "replay, the max target) costs per update: [extensions-cost.md](extensions-cost.md); prioritized "
        "replay's sum tree per operation, 2^10 to 2^21 leaves: [sum-tree.md](sum-tree.md); S seeds in one "
        "program (`--num-seeds`) against S processes: [seeds.md](seeds.md).",
        "",
        f"Versions: {', '.join(f'{k} {v}' for k, v in r['versions'].items())}; torch: {r['torch'] or 'not installed'}.",
        "",
        "## Targets",
        "",
        "why = the gap, in this run's own figures, for a target missed.",
        "",
        "| target | measured | met | why |",
        "| --- | --- | --- | --- |",
        *[f"| {t} | {m} | {'yes' if ok else '**no**'} | {why} |" for t, m, ok, why in targets(r)],
        "",
        "## Env side: our env layer (policy + replay add, no learning) vs raw AtariVectorEnv",
        "",
        "raw = `AtariVectorEnv.step` with random actions; host = the `--loop host` env half (jitted policy, "
        "replay add, bookkeeping, envs stepped from Python); compiled = the `--loop compiled` env half (the same "
        "work in one jitted `lax.scan` per 64 steps, ALE stepped through its XLA FFI call); XLA scan = that FFI "
        "call alone in a scan with in-graph random actions, the ceiling of a compiled loop; policy = the jitted "
        "Q-network forward that picks one step's actions, alone. All the columns of a row were measured "
        "interleaved, round by round.",
        "",
        "| envs | raw steps/s | host steps/s | host / raw | compiled steps/s | compiled / raw | XLA scan steps/s "
        "| XLA scan / raw | policy ms per step |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {e['num_envs']} | {e['raw_steps_per_s']:.0f} | {e['ours_steps_per_s']:.0f} | {e['ratio']:.2f} | "
        f"{fmt(e.get('compiled_steps_per_s'), '.0f')} | {fmt(e.get('compiled_ratio'), '.2f')} | "
        f"{fmt(e.get('xla_scan_steps_per_s'), '.0f')} | {fmt(e.get('xla_scan_ratio'), '.2f')} | "
        f"{fmt(e.get('policy_ms'), '.2f')} |"
        for e in r["env"]
    ]
    lines += [
        "",
        "## Learner: ms per gradient update (Adam, Double-DQN)",
        "",
        "network: `nature` is the Nature CNN (the speed issue's network); `a3c42` is the default preset's "
        "42x42 network (4 x conv 32 3x3/2 SAME, dense 256).",
        "",
        "fused = our path (add + K updates sampled inside jit per call, in a `lax.scan`, im2col convs); "
        "plain JAX = CleanRL pattern (numpy batch sampled on the host and transferred, one jitted update per call, "
        "XLA convs); "
        "torch = PyTorch CPU, same network and update.",
        "",
        "GFLOP/update is XLA's count for one update (forward, backward, Adam); GFLOP/s divides it by a column's "
        "time, which says how much of the time is arithmetic rather than overhead.",
        "",
        "K = updates per call. K=8 is the default preset's own (8 envs, one update per agent step) and the one the "
        "targets judge: the compiled loop runs all the updates of 64 env steps inside one call, which K=8 comes "
        "closest to. Calls of K=1 and K=2 pay a fixed cost per call on top, much of it first-touch page faults "
        "on memory the call allocates afresh (faults per call, from getrusage).",
        "",
        "unrolled = the same K updates unrolled in Python inside the jit, the shape `learn` had before it "
        "became a `lax.scan`; fused, XLA convs is always unrolled, as XLA's own convolutions crawl inside a scan. "
        "All the columns of a row were measured interleaved, round by round.",
        "",
        "| network | screen | batch | fused K=8 | fused K=2 | fused K=1 | fused K=2, XLA convs | unrolled K=2 "
        "| unrolled K=8 | plain JAX | torch | plain JAX / fused K=8 | torch / fused K=8 | GFLOP/update "
        "| GFLOP/s fused K=8 | GFLOP/s torch | faults per call: fused K=1 / K=8 / plain / torch |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def ratio(l, name):
        return "n/a" if l.get(f"{name}_ms") is None else f"{ratio_text(l, name)[0]:.2f}x"

    def faults(l):
        return " / ".join(fmt(l.get(f"{name}_faults_per_call"), ".0f") for name in FAULT_COLUMNS)

    lines += [
        f"| {l.get('architecture', 'nature')} | {l['screen']} | {l['batch']} | "
        + " | ".join(fmt(l.get(f"{name}_ms")) for name in LEARNER_NAMES)
        + f" | {ratio(l, 'plain_jax')} | {ratio(l, 'torch')} | {fmt(l.get('update_gflop'), '.3f')} | "
        f"{fmt(gflop_per_s(l, TARGET_LEARNER), '.0f')} | {fmt(gflop_per_s(l, 'torch'), '.0f')} | {faults(l)} |"
        for l in r["learner"]
    ]
    lines += [
        "",
        "## Replay: add and sample (batch 32) cost vs capacity, 8 lanes",
        "",
        "| capacity | screen | add (us) | sample (us) | bytes / transition | buffer GiB |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {x['capacity']:,} | {x['screen']} | {x['add_us']:.0f} | {x['sample_us']:.0f} "
        f"| {x['bytes_per_transition']:.0f} | {x['buffer_gib']:.3f} |"
        for x in r["replay"]
    ]
    lines += [
        "",
        "## End to end: training steps/s by preset",
        "",
        "Replay 40k and warm-up 2k here (neither changes the per-step cost); the rest is the preset's.",
        "",
        "| preset | loop | agent steps | wall s (start-up and compilation included) | median steps/s while learning |",
        "| --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {present_name(e['preset'])} | {e.get('loop', 'host')} | {e['env_steps']:,} | {e['wall_s']:.0f} | "
        f"{fmt(e['learning_steps_per_s'], '.0f')} |"
        for e in r["end_to_end"]
    ]
    lines += [
        "",
        f"Peak RSS of the benchmark process: {max(e['peak_rss_gib'] for e in r['end_to_end']):.2f} GiB "
        "(it includes the 1M-transition 84x84 replay measured above; `benchmarks/soak.py` measures a training "
        "process alone).",
        "",
    ]
    lines += seeds_section(ROOT / "benchmarks" / "results" / "seeds.json")
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "throughput.json"))
    ap.add_argument("--markdown", default=str(ROOT / "docs" / "benchmarks.md"))
    ap.add_argument("--from-json", action="store_true", help="only regenerate the markdown from --out")
    args = ap.parse_args()
    if args.from_json:  # the same measurements, the text rewritten by this commit's generator
        # Nothing of this checkout (its commit, the date) goes on the page, so a later commit regenerates it
        # byte for byte (benchmarks/tests/test_pages.py).
        write_markdown(json.loads(Path(args.out).read_text()), Path(args.markdown))
        return
    try:
        import torch

        torch_version = torch.__version__
    except ImportError:
        torch_version = None
        print("torch not installed: the PyTorch reference is skipped (pip install -e '.[bench]')")
    result = dict(
        quick=args.quick, date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), torch=torch_version, **run_info()
    )
    result["env"] = [bench_env(n, 100 if args.quick else 300) for n in (4, 8, 16)]
    result["learner"] = bench_learners(args.quick)
    result["replay"] = bench_replay()
    result["end_to_end"] = [
        bench_end_to_end(name, loop, steps)
        for name, steps in (("ddqn", 6_000 if args.quick else 20_000), ("cleanrl", 4_000 if args.quick else 10_000))
        for loop in ("host", "compiled")
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    write_markdown(result, Path(args.markdown))
    print(f"wrote {out} and {args.markdown}")


if __name__ == "__main__":
    main()
