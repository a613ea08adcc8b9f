"""Does a space-to-depth rewrite make the Nature CNN's strided convolutions faster on this CPU?

A k x k stride-s convolution with k a multiple of s equals a (k/s) x (k/s) stride-1 convolution over s x s
pixel blocks: its im2col patches are then (k/s)^2 contiguous slices instead of k^2 strided ones (4 instead
of 64 for the first layer). The speed issue lists it as a way in; this measures it, in one run, against the
two paths the package has (im2col, XLA's convolution), on the work of one update: a gradient through one
forward pass and two more forward passes, at 84x84.

    python benchmarks/space_to_depth.py [--batch 32 128] [--reps 7]

Prints median and best ms per call for each variant and writes benchmarks/results/space-to-depth.json.
Every variant is checked against XLA's convolution (outputs and gradients) before it is timed.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_ddqn.networks import im2col_conv  # the package's own im2col path, as training runs it
from throughput import interleaved_ms

LAYERS = ((8, 4, 4, 32), (4, 2, 32, 64), (3, 1, 64, 64))  # Nature CNN: (kernel, stride, in, out)


def space_to_depth_conv(x, w, s):
    k, (b, h, wd, c), f = w.shape[0], x.shape, w.shape[-1]
    m = k // s
    oh, ow = (h - k) // s + 1, (wd - k) // s + 1
    rows, cols = oh - 1 + m, ow - 1 + m
    x = x[:, :rows * s, :cols * s].reshape(b, rows, s, cols, s, c).transpose(0, 1, 3, 2, 4, 5)
    w = w.reshape(m, s, m, s, c, f).transpose(0, 2, 1, 3, 4, 5).reshape(m, m, s * s * c, f)
    return im2col_conv(x.reshape(b, rows, cols, s * s * c), w, 1)


def xla_conv(x, w, s):
    return jax.lax.conv_general_dilated(x, w, (s, s), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))


# which conv each of the three layers uses
VARIANTS = {
    "xla": (xla_conv, xla_conv, xla_conv),
    "im2col": (im2col_conv, im2col_conv, im2col_conv),
    "s2d layer 1": (space_to_depth_conv, im2col_conv, im2col_conv),
    "s2d layers 1-2": (space_to_depth_conv, space_to_depth_conv, im2col_conv),
}


def q_values(params, x, convs):
    for (w, b), (_, s, _, _), conv in zip(params[:3], LAYERS, convs):
        x = jax.nn.relu(conv(x, w, s) + b)
    x = jax.nn.relu(x.reshape(x.shape[0], -1) @ params[3][0] + params[3][1])
    return x @ params[4][0] + params[4][1]


def update_work(convs):
    def work(params, x):
        grads = jax.grad(lambda p: q_values(p, x, convs).sum())(params)
        return grads, (q_values(params, x, convs) + q_values(params, x[::-1], convs)).sum()
    return jax.jit(work)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[32, 128])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--out", default="benchmarks/results/space-to-depth.json")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    params = [(jnp.asarray(rng.normal(size=(k, k, c, f)) * 0.05, jnp.float32), jnp.zeros(f)) for k, _, c, f in LAYERS]
    params += [(jnp.asarray(rng.normal(size=(3136, 512)) * 0.02, jnp.float32), jnp.zeros(512)),
               (jnp.asarray(rng.normal(size=(512, 6)) * 0.02, jnp.float32), jnp.zeros(6))]
    rows = []
    for batch in args.batch:
        x = jnp.asarray(rng.integers(0, 256, (batch, 84, 84, 4)), jnp.float32) / 255
        fns = {name: update_work(convs) for name, convs in VARIANTS.items()}
        reference = fns["xla"](params, x)
        for fn in fns.values():  # same function: outputs and gradients
            grads, total = fn(params, x)
            np.testing.assert_allclose(total, reference[1], rtol=1e-3)
            jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-2, atol=1e-3), grads, reference[0])
        times = interleaved_ms({name: functools.partial(fn, params, x) for name, fn in fns.items()}, args.reps, 10)
        for name, ts in times.items():
            rows.append(dict(batch=batch, variant=name, median_ms=float(np.median(ts)), best_ms=min(ts)))
            print(f"batch {batch:4d}  {name:15s} median {np.median(ts):7.2f} ms  best {min(ts):7.2f} ms")
    Path(args.out).write_text(json.dumps(dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(),
                                              jax=jax.__version__, rows=rows), indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
