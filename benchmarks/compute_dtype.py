"""Are bfloat16 matmuls faster than float32 for our training update on this CPU?

The speed issue lists "float32 vs bfloat16 matmuls on CPU" as a way in; this CPU has AMX, whose tiles take
bfloat16. This times the package's own `learner.learn` (K sampled updates in one jitted `lax.scan`, im2col convs)
with `compute_dtype` float32 (the default) and bfloat16, for the default preset's network and for the Nature CNN
at 84x84, interleaved round by round in one process. bfloat16 is not the same function, so instead of an equality
check it reports how far its Q-values are from float32's for the same params, and which library fusions
(`__ynn_fusion` ...) each compiled program holds.

    python benchmarks/compute_dtype.py [--rounds 7] [--calls 8]

Writes benchmarks/results/compute-dtype.json.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jax_ddqn.config import COMPUTE_DTYPES, updates_per_iteration
from jax_ddqn.learner import make_learner
from throughput import _filled_buffer, interleaved_ms, state_and_metrics
from xla_options import case_config, library_fusions, run_cases_and_write


def run_case(name: str, overrides: dict, rounds: int, calls: int) -> list[dict]:
    base = case_config(overrides)
    buffer, _ = _filled_buffer(base, rows=64)
    obs = jnp.asarray(np.random.default_rng(1).integers(0, 256, (64,) + base.obs_shape, dtype=np.uint8))
    updates_per_call, _ = updates_per_iteration(base)
    start = make_learner(base, 6).init(jax.random.PRNGKey(0))  # one set of float32 params for every dtype
    programs, fusions, q = {}, {}, {}
    for dtype in COMPUTE_DTYPES:
        learner = make_learner(dataclasses.replace(base, compute_dtype=dtype), 6)
        compiled = jax.jit(state_and_metrics(learner)).lower(start, buffer).compile()
        programs[dtype], fusions[dtype] = compiled, library_fusions(compiled.as_text())
        jax.block_until_ready(compiled(start, buffer))  # a first call outside the timing
        q[dtype] = np.asarray(jax.jit(learner.q_values)(start.params, obs))
    q_error = float(np.max(np.abs(q["bfloat16"] - q["float32"])) / np.max(np.abs(q["float32"])))

    per_call = interleaved_ms({d: functools.partial(p, start, buffer) for d, p in programs.items()}, rounds, calls)
    base_ms = float(np.median(per_call["float32"])) / updates_per_call
    rows = []
    for dtype, ts in per_call.items():
        ms = [t / updates_per_call for t in ts]
        rows.append(dict(case=name, compute_dtype=dtype, fusions=fusions[dtype], median_ms_per_update=float(np.median(ms)),
                         best_ms_per_update=min(ms), float32_over_this=base_ms / float(np.median(ms)),
                         q_max_error_vs_float32=0.0 if dtype == "float32" else q_error))
        print(f"{name}: {dtype:9s} median {np.median(ms):6.2f} ms/update  best {min(ms):6.2f}  "
              f"float32/this {rows[-1]['float32_over_this']:.2f}x  Q error vs float32 "
              f"{rows[-1]['q_max_error_vs_float32']:.1e} of max |Q|  fusions {fusions[dtype]}", flush=True)
    return rows


if __name__ == "__main__":
    run_cases_and_write(__doc__, run_case, "compute-dtype.json")
