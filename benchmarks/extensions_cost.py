"""What each extension switch costs per update, against plain Double DQN, on the package's own `learner.learn`.

K = 8 sampled updates in one jitted `lax.scan` (the default preset's shape: 8 envs, one update per agent step),
im2col convs, for the default preset's network (a3c42, 42x42, batch 32) and the Nature CNN at 84x84. Every variant
runs in this one process, interleaved round by round, from the same start state and buffer. The timed program
returns the learner state, the metrics and the replay's priorities (prioritized replay's tree update stays in the
program; the frames are an input, not an output, so nothing copies them). Also reports the bytes each variant's
replay keeps per transition and the sum tree's own bytes.

    python benchmarks/extensions_cost.py [--rounds 7] [--calls 8] [--only VARIANT ... --add] [--note TEXT]
        [--from-json]

Writes benchmarks/results/extensions-cost.json and docs/extensions-cost.md from it; `--from-json` measures nothing
and rewrites the page from the JSON. `--only` measures the variants named and plain Double DQN, the baseline every
run measures, so a new variant's rows need no rerun of the rest; `--add` keeps the runs already in the JSON, each
on the page with its own machine and commit. `--note` says on the page what the run shared the machine with.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shlex
from pathlib import Path

import jax
import numpy as np
from throughput import ROOT, filled_buffer, interleaved_ms
from update_cases import case_config, run_cases_and_write, runs_of

from jax_ddqn import replay
from jax_ddqn.config import updates_per_iteration
from jax_ddqn.learner import make_learner
from jax_ddqn.machine import describe

VARIANTS = {
    "plain Double DQN": {},
    "target max (plain DQN)": dict(target="max"),
    "n-step 3": dict(n_step=3),
    "dueling": dict(dueling=True),
    "noisy": dict(noisy=True),
    "prioritized (alpha 0.6)": dict(per_alpha=0.6),
    "all together": dict(n_step=3, dueling=True, noisy=True, per_alpha=0.6),
    "random shift (pad 2)": dict(augment_pad=2),
    "layer norm": dict(layer_norm=True),
    "Munchausen target": dict(target="munchausen"),
    "EMA target (tau 0.005 every update)": dict(target_tau=0.005, target_update_every_updates=1),
    "resets every 100 updates": dict(reset_every_updates=100),
    "n-step 3, annealed from 10 over 100 updates": dict(n_step=3, anneal_horizon_updates=100),
    "averaged policy (tau 0.0002)": dict(policy_average_tau=0.0002, eval_policy="averaged"),
    "quantile head (QR-DQN, 200 quantiles)": dict(head="quantile"),
    "histogram head (HL-Gauss, 51 bins)": dict(head="hl_gauss"),
    # Not an extension switch: the encoder #60 names as the next step for Breakout, costed before any run.
    "IMPALA torso (16/32/32, dense 512)": dict(architecture="impala"),
    "IMPALA torso and quantile head": dict(architecture="impala", head="quantile"),
    # XLA's convs run only in the host loop (config.validate); learner.learn is the same in either loop.
    "IMPALA torso, XLA's convs (host loop)": dict(architecture="impala", conv_impl="xla", loop="host"),
    # Not extensions: the screen the net sees, for a per-game screen default (Breakout's ball keeps more of its
    # contrast on a larger screen: benchmarks/ball_contrast.py).
    "screen 64x64": dict(screen_size=64),
    "screen 84x84": dict(screen_size=84),
}


def learn_keeping_priorities(learner):
    def learn(state, buffer):
        state, buffer, metrics = learner.learn(state, buffer)
        return state, buffer.priority, metrics

    return learn


def run_case(name: str, overrides: dict, variants: list[str], rounds: int, calls: int) -> list[dict]:
    base = case_config(overrides)
    programs, extra = {}, {}
    for variant in variants:
        c = dataclasses.replace(base, **VARIANTS[variant])
        learner = make_learner(c, 6)
        start, buffer = learner.init(jax.random.PRNGKey(0)), filled_buffer(c)
        compiled = jax.jit(learn_keeping_priorities(learner)).lower(start, buffer).compile()
        jax.block_until_ready(compiled(start, buffer))  # a first call outside the timing
        programs[variant] = functools.partial(compiled, start, buffer)
        tree_bytes = 0 if buffer.priority is None else buffer.priority.nodes.nbytes + buffer.max_priority.nbytes
        extra[variant] = dict(
            bytes_per_transition=replay.bytes_per_transition(buffer),
            sum_tree_bytes=tree_bytes,
            sum_tree_bytes_per_transition=tree_bytes / c.replay_capacity,
        )
    updates_per_call, _ = updates_per_iteration(base)
    per_call = interleaved_ms(programs, rounds, calls)
    plain = float(np.median(per_call["plain Double DQN"])) / updates_per_call
    rows = []
    for variant, ts in per_call.items():
        ms = [t / updates_per_call for t in ts]
        rows.append(
            dict(
                case=name,
                variant=variant,
                switches=VARIANTS[variant],
                median_ms_per_update=float(np.median(ms)),
                best_ms_per_update=min(ms),
                over_plain=float(np.median(ms)) / plain,
                round_ratios=[t / p for t, p in zip(ts, per_call["plain Double DQN"])],
                **extra[variant],
            )
        )
        print(
            f"{name}: {variant:26s} median {np.median(ms):6.2f} ms/update  best {min(ms):6.2f}  "
            f"x{rows[-1]['over_plain']:.2f} of plain  replay {extra[variant]['bytes_per_transition']:.0f} B/transition"
            f" + sum tree {extra[variant]['sum_tree_bytes_per_transition']:.1f}",
            flush=True,
        )
    return rows


def command(run: dict) -> str:
    """The command line that measured `run` (its note aside, which its line on the page gives)."""
    args = ["--rounds", str(run["rounds"]), "--calls", str(run["calls"])]
    args += ["--only", *run["only"]] if run.get("only") else []
    args += ["--add"] if run.get("added") else []
    return shlex.join(["python", "benchmarks/extensions_cost.py", *args])


def run_line(i: int, run: dict) -> str:
    load = run.get("load_before")
    return " ".join(
        [
            f"Run {i}: `{command(run)}` at commit `{(run['git_commit'] or '?')[:7]}`, {run['date']}, on "
            f"{describe(run['machine'])}.",
            *([f"The 1-minute load average before it: {load:.2f} (0 on an idle machine)."] if load is not None else []),
            *([run["note"]] if run.get("note") else []),
        ]
    )


def write_markdown(result: dict, path: Path) -> None:
    runs = runs_of(result)
    lines = [
        "# What each extension switch costs per update",
        "",
        "The package's own `learner.learn`: K = 8 sampled updates per call, im2col convs, every variant of a run "
        "interleaved round by round from the same start. Ratios are to plain Double DQN in the same run (the range: "
        "per round); every run measured it, so a ratio compares across runs, a time only within its run.",
        "",
        *(line for i, run in enumerate(runs, 1) for line in (run_line(i, run), "")),
        "| case | run | variant | ms per update (median) | best | x plain (median; rounds) "
        "| replay bytes / transition | sum tree bytes / transition |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    cases = list(dict.fromkeys(r["case"] for run in runs for r in run["rows"]))
    for case in cases:
        for i, run in enumerate(runs, 1):
            for r in (r for r in run["rows"] if r["case"] == case):
                lo, hi = min(r["round_ratios"]), max(r["round_ratios"])
                lines.append(
                    f"| {r['case']} | {i} | {r['variant']} | {r['median_ms_per_update']:.2f} "
                    f"| {r['best_ms_per_update']:.2f} | {r['over_plain']:.2f} ({lo:.2f}-{hi:.2f}) "
                    f"| {r['bytes_per_transition']:.0f} | {r['sum_tree_bytes_per_transition']:.1f} |"
                )
    lines += [
        "",
        "n-step windows and random shifts are made at sample time, so no variant stores more per transition; "
        "prioritized replay adds its sum tree (two float32 nodes per leaf, leaves rounded up to a power of two).",
        "",
    ]
    path.write_text("\n".join(lines))


PAGE = ROOT / "docs" / "extensions-cost.md"


def main() -> None:
    out = run_cases_and_write(__doc__, run_case, "extensions-cost.json", list(VARIANTS))
    write_markdown(json.loads(Path(out).read_text()), PAGE)


if __name__ == "__main__":
    main()
