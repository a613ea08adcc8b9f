"""Do any of the installed jaxlib's XLA:CPU compiler options make our training update faster on this CPU?

The speed issue lists "the XLA CPU flags available in the installed jaxlib" as a way in. jaxlib 0.10 already sends
dots and convolutions to YNNPACK by default (`__ynn_fusion` in the compiled HLO); this measures that default against
each option that could plausibly change the update's speed, on the package's own `learner.learn` (K sampled updates
in one jitted `lax.scan`, im2col convs), for the default preset's network and for the Nature CNN at 84x84.

Options go per program through `jax.jit(..., compiler_options=...)`, so every variant runs in this one process,
interleaved round by round, and each is checked first to compute the same update as the default (loss and new
parameters within float32 tolerance). The report says which library fusions each compiled program holds, so an
option that XLA accepts but does not act on shows as such.

    python benchmarks/xla_options.py [--rounds 7] [--calls 8]

Prints median and best ms per update for each variant and its ratio to the default, and writes
benchmarks/results/xla-options.json.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import re
from datetime import datetime, timezone

import jax
import numpy as np

from jax_ddqn.config import Config, preset, updates_per_iteration
from jax_ddqn.learner import make_learner
from jax_ddqn.loop import run_info
from throughput import ROOT, _filled_buffer, interleaved_ms, state_and_metrics

VARIANTS = {
    "default": {},
    "no YNNPACK (Eigen dots, XLA's own conv emitter)": {"xla_cpu_experimental_ynn_fusion_type": ""},
    "XNNPACK dots instead of YNNPACK": {"xla_cpu_experimental_ynn_fusion_type": "",
                                         "xla_cpu_experimental_xnn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"},
    "oneDNN dots instead of YNNPACK": {"xla_cpu_experimental_ynn_fusion_type": "",
                                        "xla_cpu_experimental_onednn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"},
    "XNN graph fusion, greedy": {"xla_cpu_experimental_xnn_graph_fusion_mode": "XNN_GRAPH_FUSION_MODE_GREEDY"},
    "YNNPACK dots and eltwise": {"xla_cpu_experimental_ynn_fusion_type":
                                 "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_ELTWISE"},
    "fast math": {"xla_cpu_enable_fast_math": True},
    "512-bit vectors": {"xla_cpu_prefer_vector_width": 512},
    "single-threaded Eigen": {"xla_cpu_multi_thread_eigen": False},
}

CASES = {  # name: preset overrides; K = 8 updates per call, the default preset's own (8 envs, 1 update per step)
    "a3c42 42x42 batch 32 (default preset)": dict(),
    "nature 84x84 batch 32": dict(architecture="nature", screen_size=84, crop_top=0, crop_bottom=0),
}


def library_fusions(compiled_text: str) -> dict[str, int]:
    """Count of each custom fusion kind (__ynn_fusion, __xnn_fusion, __onednn_fusion ...) in a compiled program."""
    return dict(collections.Counter(re.findall(r'"kind":"(__\w+)"', compiled_text)))


def case_config(overrides: dict) -> Config:
    """A case's config: the default preset's learner (8 envs, one update per agent step) with a small replay."""
    return preset("default", num_envs=8, env_steps_per_update=1, replay_capacity=8_000, warmup_env_steps=1_000,
                  **overrides)


def run_case(name: str, overrides: dict, rounds: int, calls: int) -> list[dict]:
    c = case_config(overrides)
    learner = make_learner(c, 6)
    start = learner.init(jax.random.PRNGKey(0))
    buffer, _ = _filled_buffer(c, rows=64)
    updates_per_call, _ = updates_per_iteration(c)
    programs, fusions = {}, {}
    for variant, options in VARIANTS.items():
        try:
            compiled = jax.jit(state_and_metrics(learner), compiler_options=options).lower(start, buffer).compile()
        except Exception as e:  # an option this jaxlib does not know: report it, do not time it
            print(f"{name}: {variant}: not compiled ({str(e).splitlines()[0][:160]})", flush=True)
            continue
        programs[variant], fusions[variant] = compiled, library_fusions(compiled.as_text())

    reference_state, reference_metrics = programs["default"](start, buffer)
    for variant, program in programs.items():  # the same update: loss and new parameters
        state, metrics = program(start, buffer)
        np.testing.assert_allclose(metrics["loss"], reference_metrics["loss"], rtol=1e-3, atol=1e-6, err_msg=variant)
        # Adam moves a parameter by up to about lr per update whatever its gradient's size, so rounding in a
        # near-zero gradient can shift it by a fraction of lr: the tolerance is a tenth of lr (1e-5 at lr 1e-4).
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-3, atol=0.1 * c.learning_rate,
                                                             err_msg=variant),
                     state.params, reference_state.params)

    per_call = interleaved_ms({v: functools.partial(p, start, buffer) for v, p in programs.items()}, rounds, calls)
    times = {variant: [ms / updates_per_call for ms in ts] for variant, ts in per_call.items()}
    base = float(np.median(times["default"]))
    rows = []
    for variant, ts in times.items():
        rows.append(dict(case=name, variant=variant, options=VARIANTS[variant], fusions=fusions[variant],
                         median_ms_per_update=float(np.median(ts)), best_ms_per_update=min(ts),
                         default_over_variant=base / float(np.median(ts))))
        print(f"{name}: {variant:48s} median {np.median(ts):6.2f} ms/update  best {min(ts):6.2f}  "
              f"default/variant {rows[-1]['default_over_variant']:.2f}x  fusions {fusions[variant]}", flush=True)
    return rows


def run_cases_and_write(doc: str, run_case, out_name: str) -> str:
    """The command line of an update benchmark: every case of CASES through `run_case`, rows to a results JSON
    (its path is returned)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=8, help="learn calls (K=8 updates each) per timed round")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / out_name))
    args = ap.parse_args()
    rows = [row for name, overrides in CASES.items() for row in run_case(name, overrides, args.rounds, args.calls)]
    result = dict(run_info(), date=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), rounds=args.rounds,
                  calls=args.calls, rows=rows)  # run_info() names the machine: CPU model, family/model, flags
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")
    return args.out


if __name__ == "__main__":
    run_cases_and_write(__doc__, run_case, "xla-options.json")
