"""Train Pong with a preset and seed, evaluating at intervals; write the curve and a summary.

    python benchmarks/pong_solve.py --preset default --seed 0 --total-steps 400000 [--set key=value ...]

Writes RUN_DIR (runs/solve-<preset>-s<seed> unless --run-dir) with the usual run files, plus
summary.json (time and agent steps to eval mean >= 18 and >= 20) and curve.png.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from jax_ddqn.config import preset
from jax_ddqn.loop import train
from jax_ddqn.machine import machine_info
from jax_ddqn.plot import plot_runs
from jax_ddqn.run_log import read_metrics


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def summarise(run_dir: Path, wall_s: float) -> dict:
    evals = [r for r in read_metrics(run_dir) if r["kind"] == "eval"]
    summary = dict(
        wall_s=wall_s,
        evals=[dict(env_step=e["env_step"], wall_s=e["wall_s"], mean=e["mean"], std=e["std"]) for e in evals],
    )
    for bar in (18, 20):
        hit = next((e for e in evals if e["mean"] >= bar), None)
        summary[f"first_eval_ge_{bar}"] = None if hit is None else dict(env_step=hit["env_step"], wall_s=hit["wall_s"])
    summary["best_eval"] = max((e["mean"] for e in evals), default=None)
    return summary


def eval_table(summary: dict) -> str:
    """The evaluations as a markdown table, for docs/results/pong.md."""
    rows = [
        "| agent steps | training wall-clock (min) | eval mean +- std (10 episodes, eps 0.01) |",
        "| --- | --- | --- |",
    ]
    rows += [
        f"| {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.1f} | {e['mean']:.1f} +- {e['std']:.1f} |"
        for e in summary["evals"]
    ]
    return "\n".join(rows)


def seeds_table(summaries: dict[str, dict]) -> str:
    """One row per run (seed) with its first evaluations >= 18 and >= 20, then the medians over the runs that
    reached each bar; a bar fewer than all runs reached says so instead of a median that hides it."""

    def hit(summary, bar):
        h = summary.get(f"first_eval_ge_{bar}")
        return "not reached" if h is None else f"{h['env_step'] / 1000:.0f}k steps, {h['wall_s'] / 60:.0f} min"

    rows = [
        "| run | seed | first eval >= 18 | first eval >= 20 | best eval | last eval at |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, sm in summaries.items():
        seed = sm.get("seed", sm.get("config", {}).get("seed"))
        last = max((e["env_step"] for e in sm["evals"]), default=0)
        rows.append(f"| {name} | {seed} | {hit(sm, 18)} | {hit(sm, 20)} | {sm['best_eval']:.1f} | {last / 1000:.0f}k |")
    for bar in (18, 20):
        hits = [sm[f"first_eval_ge_{bar}"] for sm in summaries.values() if sm.get(f"first_eval_ge_{bar}")]
        if len(hits) == len(summaries):
            rows.append(
                f"| median over {len(hits)} | | {'' if bar == 20 else _median(hits)} | "
                f"{_median(hits) if bar == 20 else ''} | | |"
            )
        else:
            rows.append(f"| >= {bar} reached by {len(hits)} of {len(summaries)} runs: no median | | | | | |")
    return "\n".join(rows)


def _median(hits: list[dict]) -> str:
    return (
        f"{statistics.median(h['env_step'] for h in hits) / 1000:.0f}k steps, "
        f"{statistics.median(h['wall_s'] for h in hits) / 60:.0f} min"
    )


def plot(run_dir: Path) -> None:
    """RUN_DIR/curve.png, drawn by the package's plotter (python -m jax_ddqn.plot draws the same for any run)."""
    plot_runs([run_dir], run_dir / "curve.png", hlines=(18, 20), title=run_dir.name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--total-steps", type=int, default=400_000)
    ap.add_argument("--eval-every", type=int, default=25_000)
    ap.add_argument("--run-dir", default="")
    ap.add_argument("--set", nargs="*", default=[], help="extra config overrides, key=value")
    ap.add_argument(
        "--summarise", metavar="RUN_DIR", help="only (re)write summary.json and curve.png of a finished or stopped run"
    )
    ap.add_argument(
        "--seeds-table",
        nargs="+",
        metavar="SUMMARY_JSON",
        help="only print the per-seed table (time to 18 and 20, medians) of these summary.json files",
    )
    args = ap.parse_args()
    if args.seeds_table:
        print(
            seeds_table(
                {
                    Path(p).name.removesuffix(".json").removesuffix("-summary"): json.loads(Path(p).read_text())
                    for p in args.seeds_table
                }
            )
        )
        return
    if args.summarise:
        run_dir = Path(args.summarise)
        records = read_metrics(run_dir)
        wall = max((r.get("wall_s", 0.0) for r in records), default=0.0)
        config = json.loads((run_dir / "config.json").read_text())
        summary = dict(
            config=config["config"],
            git_commit=config["git_commit"],
            versions=config["versions"],
            machine=config.get("machine") or machine_info(),  # where the run trained, if recorded
            last_env_step=max((r["env_step"] for r in records), default=0),
            **summarise(run_dir, wall),
        )
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
        plot(run_dir)
        print(
            json.dumps({k: summary[k] for k in ("first_eval_ge_18", "first_eval_ge_20", "best_eval", "last_env_step")})
        )
        print(eval_table(summary))
        return
    overrides = dict(kv.split("=", 1) for kv in args.set)
    run_dir = args.run_dir or f"runs/solve-{args.preset}-s{args.seed}"
    c = preset(
        args.preset,
        game="pong",
        seed=args.seed,
        total_env_steps=args.total_steps,
        eval_every_env_steps=args.eval_every,
        run_dir=run_dir,
        overwrite=True,
        progress=False,
        **{k: _value(v) for k, v in overrides.items()},
    )
    t0 = time.perf_counter()
    train(c)
    wall = time.perf_counter() - t0
    started = json.loads((Path(run_dir) / "config.json").read_text())  # the commit the run started from, not HEAD now
    summary = dict(
        preset=args.preset,
        seed=args.seed,
        overrides=overrides,
        machine=started["machine"],
        git_commit=started["git_commit"],
        versions=started["versions"],
        **summarise(Path(run_dir), wall),
    )
    (Path(run_dir) / "summary.json").write_text(json.dumps(summary, indent=1))
    plot(Path(run_dir))
    print(json.dumps({k: summary[k] for k in ("first_eval_ge_18", "first_eval_ge_20", "best_eval", "wall_s")}))


if __name__ == "__main__":
    main()
