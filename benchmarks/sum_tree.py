"""Sum tree: float32 sums stay exact over a million updates, and add / sample / update stay O(log N).

    nice -n 10 python benchmarks/sum_tree.py [--updates 1000000] [--quick] [--out benchmarks/results/sum-tree.json]

(a) Drift: `--updates` priority updates in jitted batches of 32 on a 100k-leaf tree, then every internal node
    is checked against the float32 sum of its children and the root against the float64 sum of the leaves. For
    contrast it also carries the root a delta-updated tree would have (root += sum of new - old per batch).
(b) Cost: add (one leaf at the max priority), sample (batch 32) and update (32 leaves) at 10k, 100k and 1M
    leaves, interleaved round by round so drift in the machine's speed hits every size alike. Per call from the
    host (dispatch included) and per operation inside a jitted scan of many (the tree's own cost).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_ddqn import prioritized as pr
from jax_ddqn.machine import machine_info

ROOT = Path(__file__).resolve().parents[1]
BATCH = 32
DRIFT_CAPACITY = 100_000
CAPACITIES = (10_000, 100_000, 1_000_000)
MAX_PRIORITY = 1.0  # new items enter at the running max; the initial fill below stays under it


def random_batch(key: jax.Array, capacity: int) -> tuple[jax.Array, jax.Array]:
    """32 distinct random leaves of a 10^k-leaf tree, priorities log-uniform over six decades, like |TD|^alpha."""
    k_base, k_tens, k_units, k_priority = jax.random.split(key, 4)
    # A stride coprime to 10^k (odd, not a multiple of 5) maps 0..31 to distinct leaves.
    units = jax.random.choice(k_units, jnp.array([1, 3, 7, 9]))
    stride = 10 * jax.random.randint(k_tens, (), 0, capacity // 10) + units
    indices = (jax.random.randint(k_base, (), 0, capacity) + stride * jnp.arange(BATCH)) % capacity
    priorities = 10.0 ** jax.random.uniform(k_priority, (BATCH,), minval=-4.0, maxval=2.0)
    return indices.astype(jnp.int32), priorities


def drift(updates: int, chunk_batches: int) -> dict:
    batches = -(-updates // BATCH)
    chunks = -(-batches // chunk_batches)

    @jax.jit
    def run_chunk(tree, delta_root, key):
        def step(carry, key):
            tree, delta_root = carry
            indices, priorities = random_batch(key, DRIFT_CAPACITY)
            delta_root = delta_root + jnp.sum(priorities - pr.get(tree, indices))
            return (pr.update(tree, indices, priorities), delta_root), None
        return jax.lax.scan(step, (tree, delta_root), jax.random.split(key, chunk_batches))[0]

    tree, delta_root = pr.init(DRIFT_CAPACITY), jnp.zeros((), jnp.float32)
    start = time.perf_counter()
    for key in jax.random.split(jax.random.key(0), chunks):
        tree, delta_root = run_chunk(tree, delta_root, key)
    jax.block_until_ready(tree)
    seconds = time.perf_counter() - start

    nodes = np.asarray(tree.nodes)
    internal = np.arange(pr.num_leaves(tree) - 1)
    children = nodes[2 * internal + 1] + nodes[2 * internal + 2]  # float32, as the tree adds them
    node_error = np.abs(nodes[internal] - children) / np.maximum(children, np.finfo(np.float32).tiny)
    leaf_sum = np.sum(nodes[pr.num_leaves(tree) - 1:], dtype=np.float64)
    return {
        "capacity": DRIFT_CAPACITY,
        "updates": chunks * chunk_batches * BATCH,
        "batch": BATCH,
        "seconds": seconds,
        "internal_nodes_not_exact": int(np.sum(nodes[internal] != children)),
        "max_internal_node_relative_error": float(node_error.max()),
        "root_relative_error_vs_float64": float(abs(nodes[0] - leaf_sum) / leaf_sum),
        "delta_updated_root_relative_error_vs_float64": float(abs(float(delta_root) - leaf_sum) / leaf_sum),
    }


def filled_tree(capacity: int) -> pr.SumTree:
    rng = np.random.default_rng(capacity)
    priorities = rng.uniform(0.01, MAX_PRIORITY, capacity).astype(np.float32)
    return jax.jit(pr.update)(pr.init(capacity), jnp.arange(capacity, dtype=jnp.int32), jnp.asarray(priorities))


def host_programs(capacity: int, variants: int = 64) -> dict:
    """name -> a no-argument call; each call uses the next of `variants` prebuilt inputs, the tree donated."""
    add = jax.jit(pr.update, donate_argnums=0)
    update = jax.jit(pr.update, donate_argnums=0)
    sample = jax.jit(pr.sample, static_argnums=2)
    rng = np.random.default_rng(1)
    add_at = [jnp.array([i], jnp.int32) for i in rng.integers(0, capacity, variants)]
    max_priority = jnp.array([MAX_PRIORITY], jnp.float32)
    update_at = [jnp.asarray(rng.choice(capacity, BATCH, replace=False).astype(np.int32)) for _ in range(variants)]
    update_to = [jnp.asarray(rng.uniform(0.01, MAX_PRIORITY, BATCH).astype(np.float32)) for _ in range(variants)]
    keys = list(jax.random.split(jax.random.key(2), variants))
    state = {"tree": filled_tree(capacity), "call": 0}

    def step(fn):
        def call():
            i = state["call"] = (state["call"] + 1) % variants
            out = fn(i)
            if isinstance(out, pr.SumTree):
                state["tree"] = out
            return out
        return call

    return {
        "add": step(lambda i: add(state["tree"], add_at[i], max_priority)),
        "sample": step(lambda i: sample(state["tree"], keys[i], BATCH)),
        "update": step(lambda i: update(state["tree"], update_at[i], update_to[i])),
    }


def scan_programs(capacity: int, ops: int) -> dict:
    """name -> a no-argument call running `ops` operations inside one jitted scan (no dispatch per operation),
    the tree donated so the scan updates it in place."""
    state = {"tree": filled_tree(capacity)}
    keys = jax.random.split(jax.random.key(3), ops)

    @functools.partial(jax.jit, donate_argnums=0)
    def add(tree, keys):
        def step(tree, key):
            index = jax.random.randint(key, (1,), 0, capacity)
            return pr.update(tree, index, jnp.full((1,), MAX_PRIORITY)), None
        return jax.lax.scan(step, tree, keys)[0]

    @jax.jit
    def sample(tree, keys):
        return jax.lax.map(lambda key: pr.sample(tree, key, BATCH), keys)

    @functools.partial(jax.jit, donate_argnums=0)
    def update(tree, keys):
        def step(tree, key):
            return pr.update(tree, *random_batch(key, capacity)), None
        return jax.lax.scan(step, tree, keys)[0]

    def step(fn):
        def call():
            state["tree"] = fn(state["tree"], keys)
            return state["tree"]
        return call

    return {"add": step(add), "sample": lambda: sample(state["tree"], keys), "update": step(update)}


def interleaved_us(programs: dict[int, dict], rounds: int, calls: int, per_call_ops: int) -> dict:
    """Median over rounds of microseconds per operation; every round visits every size and operation once."""
    for ops in programs.values():
        for program in ops.values():
            jax.block_until_ready(program())  # compile and warm up outside the timing
    times = {(capacity, name): [] for capacity, ops in programs.items() for name in ops}
    for _ in range(rounds):
        for capacity, ops in programs.items():
            for name, program in ops.items():
                start = time.perf_counter()
                for _ in range(calls):
                    out = program()
                jax.block_until_ready(out)
                times[capacity, name].append((time.perf_counter() - start) / (calls * per_call_ops) * 1e6)
    return {f"{name}@{capacity}": statistics.median(t) for (capacity, name), t in times.items()}


def table(host: dict, scan: dict) -> str:
    lines = [f"{'op':>8} {'leaves':>10} {'us/call (host)':>15} {'us/op (in scan)':>16}"]
    for key in host:
        name, capacity = key.split("@")
        lines.append(f"{name:>8} {int(capacity):>10,} {host[key]:>15.1f} {scan[key]:>16.2f}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=1_000_000, help="priority updates in the drift check")
    parser.add_argument("--quick", action="store_true", help="smoke run: 64k updates, fewer timing rounds")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/sum-tree.json")
    args = parser.parse_args()
    updates = min(args.updates, 64_000) if args.quick else args.updates
    rounds, calls, scan_ops = (2, 50, 200) if args.quick else (5, 200, 2000)

    drift_result = drift(updates, chunk_batches=1000)
    print(f"drift: {drift_result['updates']:,} updates on {DRIFT_CAPACITY:,} leaves in {drift_result['seconds']:.1f} s;"
          f" internal nodes not exactly their children's sum: {drift_result['internal_nodes_not_exact']}"
          f" (max relative error {drift_result['max_internal_node_relative_error']:.1e});"
          f" root vs float64 leaf sum: {drift_result['root_relative_error_vs_float64']:.1e} relative"
          f" (a delta-updated root: {drift_result['delta_updated_root_relative_error_vs_float64']:.1e})")

    host = interleaved_us({c: host_programs(c) for c in CAPACITIES}, rounds, calls, per_call_ops=1)
    scan = interleaved_us({c: scan_programs(c, scan_ops) for c in CAPACITIES}, rounds, calls=1,
                          per_call_ops=scan_ops)
    print(table(host, scan))

    result = {
        "machine": machine_info(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "jax": jax.__version__,
        "quick": args.quick,
        "drift": drift_result,
        "timing": {"batch": BATCH, "rounds": rounds, "host_calls_per_round": calls, "scan_ops_per_call": scan_ops,
                   "us_per_call_host": host, "us_per_op_in_scan": scan},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
