"""Sum tree: float32 sums stay exact over a million updates, and add / sample / update stay O(log N).

    python benchmarks/sum_tree.py [--updates 1000000] [--quick] [--out benchmarks/results/sum-tree.json]
        [--from-json]

Writes the JSON and, unless --quick, docs/sum-tree.md from it; `--from-json` measures nothing and rewrites the page
from --out.

(a) Drift: `--updates` priority updates in jitted batches of 32 on a 100k-leaf tree, then every internal node
    is checked against the float32 sum of its children and the root against the float64 sum of the leaves. For
    contrast it also carries the root a delta-updated tree would have (root += sum of new - old per batch).
(b) Cost: add (one leaf at the max priority), sample (batch 32) and update (32 leaves) at 10k, 100k and 1M
    leaves, interleaved round by round so drift in the machine's speed hits every size alike. Per call from the
    host (dispatch included) and per operation inside a jitted scan of many (the tree's own cost).
(c) Sweep: the in-scan cost of sample and update at every power of two from 2^10 to 2^21 leaves, and per tree
    level (cost / depth). The work is depth levels of B gathers (and scatters), O(log N); what a level costs
    depends on where the tree lives in the memory hierarchy, so the sweep shows where it leaves each cache.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_ddqn import prioritized as pr
from jax_ddqn.machine import describe, machine_info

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
    leaf_sum = np.sum(nodes[pr.num_leaves(tree) - 1 :], dtype=np.float64)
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


def sweep(rounds: int, scan_ops: int) -> list[dict]:
    """us per sample and per update inside a scan, at 2^10..2^21 leaves (capacity = leaves: no padding)."""
    sizes = [1 << k for k in range(10, 22)]
    programs = {n: {name: fn for name, fn in scan_programs(n, scan_ops).items() if name != "add"} for n in sizes}
    us = interleaved_us(programs, rounds, calls=1, per_call_ops=scan_ops)
    rows = []
    for n in sizes:
        depth = n.bit_length() - 1
        rows.append(
            {
                "leaves": n,
                "depth": depth,
                "tree_bytes": (2 * n - 1) * 4,
                "sample_us": us[f"sample@{n}"],
                "update_us": us[f"update@{n}"],
                "sample_us_per_level": us[f"sample@{n}"] / depth,
                "update_us_per_level": us[f"update@{n}"] / depth,
            }
        )
    return rows


def one_size(leaves: int, calls: int = 200) -> dict:
    """Host-call cost of one sample at `leaves`, and whether XLA partitioned its gathers across threads."""
    tree = filled_tree(leaves)
    sample = jax.jit(pr.sample, static_argnums=2)
    key = jax.random.key(0)
    jax.block_until_ready(sample(tree, key, BATCH))
    start = time.perf_counter()
    for _ in range(calls):
        out = sample(tree, key, BATCH)
    jax.block_until_ready(out)
    hlo = sample.lower(tree, key, BATCH).compile().as_text()
    return {
        "leaves": leaves,
        "us_per_call": (time.perf_counter() - start) / calls * 1e6,
        "gather_partitioned": "outer_dimension_partitions" in hlo,
    }


def partition_check(sizes=(1 << 15, 1 << 16)) -> list[dict]:
    """`one_size` in fresh processes on all cores and pinned to one (taskset -c 0): with one core XLA has no
    threads to split the gathers over, so a cost that goes away there is the split's, not memory's."""
    rows = []
    for leaves in sizes:
        for pinned in (False, True):
            cmd = (["taskset", "-c", "0"] if pinned else []) + [sys.executable, __file__, "--one-size", str(leaves)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT).stdout
            rows.append({**json.loads(out.splitlines()[-1]), "pinned_to_one_core": pinned})
    return rows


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
    parser.add_argument("--one-size", type=int, default=0, help=argparse.SUPPRESS)  # partition_check's child
    parser.add_argument("--from-json", action="store_true", help="measure nothing: rewrite the page from --out")
    args = parser.parse_args()
    if args.from_json:
        PAGE.write_text(page(json.loads(args.out.read_text())))
        print(f"wrote {PAGE}")
        return
    if args.one_size:
        print(json.dumps(one_size(args.one_size)))
        return
    updates = min(args.updates, 64_000) if args.quick else args.updates
    rounds, calls, scan_ops = (2, 50, 200) if args.quick else (5, 200, 2000)

    drift_result = drift(updates, chunk_batches=1000)
    print(
        f"drift: {drift_result['updates']:,} updates on {DRIFT_CAPACITY:,} leaves in {drift_result['seconds']:.1f} s;"
        f" internal nodes not exactly their children's sum: {drift_result['internal_nodes_not_exact']}"
        f" (max relative error {drift_result['max_internal_node_relative_error']:.1e});"
        f" root vs float64 leaf sum: {drift_result['root_relative_error_vs_float64']:.1e} relative"
        f" (a delta-updated root: {drift_result['delta_updated_root_relative_error_vs_float64']:.1e})"
    )

    host = interleaved_us({c: host_programs(c) for c in CAPACITIES}, rounds, calls, per_call_ops=1)
    scan = interleaved_us({c: scan_programs(c, scan_ops) for c in CAPACITIES}, rounds, calls=1, per_call_ops=scan_ops)
    print(table(host, scan))
    sweep_rows = sweep(rounds, scan_ops // 4)
    partitions = partition_check()
    for r in partitions:
        print(
            f"sample at {r['leaves']:,} leaves, {'one core' if r['pinned_to_one_core'] else 'all cores'}: "
            f"{r['us_per_call']:.1f} us/call, gathers split across threads: {r['gather_partitioned']}"
        )
    print(f"{'leaves':>9} {'depth':>5} {'tree':>8} {'sample us':>10} {'/level':>7} {'update us':>10} {'/level':>7}")
    for r in sweep_rows:
        print(
            f"{r['leaves']:>9,} {r['depth']:>5} {r['tree_bytes'] / 2**20:>6.2f}MB {r['sample_us']:>10.1f} "
            f"{r['sample_us_per_level']:>7.2f} {r['update_us']:>10.1f} {r['update_us_per_level']:>7.2f}"
        )

    result = {
        "machine": machine_info(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "jax": jax.__version__,
        "quick": args.quick,
        "drift": drift_result,
        "timing": {
            "batch": BATCH,
            "rounds": rounds,
            "host_calls_per_round": calls,
            "scan_ops_per_call": scan_ops,
            "us_per_call_host": host,
            "us_per_op_in_scan": scan,
        },
        "sweep": {"scan_ops_per_call": scan_ops // 4, "rows": sweep_rows},
        "partition_check": partitions,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    if not args.quick:
        PAGE.write_text(page(result))
        print(f"wrote {PAGE}")


def page(result: dict) -> str:
    """docs/sum-tree.md: the sweep's table first, then the drift check and the fixed-size timings. Only what the
    JSON holds: it records no commit, so the page names none (the HEAD at the time the page is written need not
    be the code that ran, and a later regeneration would stamp another)."""
    d, t = result["drift"], result["timing"]
    rows = "\n".join(
        f"| {r['leaves']:,} | {r['depth']} | {r['tree_bytes'] / 2**20:.2f} | {r['sample_us']:.1f} | "
        f"{r['sample_us_per_level']:.2f} | {r['update_us']:.1f} | {r['update_us_per_level']:.2f} |"
        for r in result["sweep"]["rows"]
    )
    split = "\n".join(
        f"| {r['leaves']:,} | {'1 (taskset -c 0)' if r['pinned_to_one_core'] else 'all'} | "
        f"{'yes' if r['gather_partitioned'] else 'no'} | {r['us_per_call']:.1f} |"
        for r in result["partition_check"]
    )
    fixed = "\n".join(
        f"| {key.split('@')[0]} | {int(key.split('@')[1]):,} | {t['us_per_call_host'][key]:.1f} | "
        f"{t['us_per_op_in_scan'][key]:.2f} |"
        for key in t["us_per_call_host"]
    )
    return SUM_TREE_PAGE.format(
        commit=f" at commit `{result['git_commit'][:7]}`" if result.get("git_commit") else "",
        date=result["date"],
        machine=describe(result["machine"]),
        jax=result["jax"],
        rows=rows,
        fixed=fixed,
        split=split,
        scan_ops=result["sweep"]["scan_ops_per_call"],
        per_update_ms=max(
            t["us_per_op_in_scan"][f"sample@{c}"] + t["us_per_op_in_scan"][f"update@{c}"] for c in CAPACITIES[1:]
        )
        / 1e3,
        **d,
    )


PAGE = ROOT / "docs/sum-tree.md"
SUM_TREE_PAGE = """# Prioritized replay's sum tree: cost per operation and float drift

`python benchmarks/sum_tree.py`{commit}, {date}, on {machine}, jax {jax}; raw numbers in
`benchmarks/results/sum-tree.json`. Batch 32 (a PER sample or a priority update of one learner batch).

## Cost against the number of leaves (in a jitted scan of {scan_ops} operations, no dispatch)

| leaves | depth (levels) | tree MiB | sample us | per level | update us | per level |
| --- | --- | --- | --- | --- | --- | --- |
{rows}

Each operation is `depth` levels of 32 gathers (sample) or 32 gathers and a scatter (update), so O(log N) work, and
the cost per level stays flat within each of two regimes. The step between 2^15 and 2^16 leaves is not the
cache: the compiled program changes there. From a 2^17-node (512 KiB) operand on, XLA:CPU's parallel task
assignment splits each 32-element gather fusion across threads (`outer_dimension_partitions` on the gather
fusions of the compiled HLO; its cost model counts the whole operand, not the 32 elements read), and the
fan-out costs the extra per level. Pinned to one core, XLA has no threads to split over and the step all but
goes (what is left is one level more and a tree twice the size):

| leaves | cores | gathers split | sample, us / host call |
| --- | --- | --- | --- |
{split}

jaxlib has no flag that turns that pass off. In training it is small: a sample and a priority update of one batch
cost at most {per_update_ms:.2f} ms together at 100k-1M leaves (in a scan, below), a small part of the learner's update
that [extensions-cost.md](extensions-cost.md) times with prioritized replay on and off.

## Fixed sizes: per call from the host (dispatch included) and per operation inside a scan

| op | leaves | us / call (host) | us / op (in scan) |
| --- | --- | --- | --- |
{fixed}

`add` is one leaf at the running max priority, as a replay add writes it.

## Float drift

{updates:,} priority updates (batches of {batch}) on a {capacity:,}-leaf tree, log-uniform priorities over six
decades, took {seconds:.1f} s. Internal nodes that are not exactly the float32 sum of their two children:
**{internal_nodes_not_exact}** (largest relative error {max_internal_node_relative_error:.1e}). The root against
the float64 sum of the leaves: {root_relative_error_vs_float64:.1e} relative. A root kept by adding deltas (as
trees that update ancestors by `+= new - old` do) would be {delta_updated_root_relative_error_vs_float64:.1e} off
after the same updates, and that error only grows.
"""


if __name__ == "__main__":
    main()
