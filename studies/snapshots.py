"""How far apart are a run's greedy policies a few thousand agent steps apart? Nearby snapshots, evaluated alike.

    python studies/snapshots.py RUN/checkpoints/step_N --every 2000 --count 5 --episodes 10 \
        --out studies/STUDY/probes/NAME.json

Copies the run's config.json and checkpoint step_N (learner, optimizer state and replay) into a probe run
directory of its own (--probe, default runs/probes/RUN-N; the run itself is not touched), evaluates that
checkpoint, then --count times resumes the probe for --every agent steps (`train.py --resume --total-steps`) and
evaluates the checkpoint it stops at. Every evaluation plays the same episodes (--seed: the same no-op starts and
exploration draws) at the run's eval eps, so what differs between two of them is the policy alone. A resume starts
fresh games, so each leg's first games are new; the replay, the learner and its optimizer carry on.

The JSON holds the source checkpoint, the commit and machine, and one evaluation summary per snapshot; the figure
`[[snapshots FILE]]` (studies/figures.py) writes its means in step order.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: `python studies/snapshots.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jax_ddqn import checkpoint
from jax_ddqn.evaluate import evaluate, load_agent
from jax_ddqn.run_dir import run_info
from studies.plans import ROOT


def make_probe(source: Path, probe: Path) -> None:
    """A run directory at `probe` holding the source run's config.json and one of its checkpoints."""
    if probe.exists():
        raise SystemExit(f"error: {probe} exists; remove it or name another --probe")
    run = source.parent.parent
    if source.parent.name != "checkpoints" or not (run / "config.json").is_file():
        raise SystemExit(f"error: {source} is not RUN/checkpoints/step_N of a run directory")
    (probe / "checkpoints").mkdir(parents=True)
    shutil.copyfile(run / "config.json", probe / "config.json")
    shutil.copytree(source, probe / "checkpoints" / source.name)


def snapshot_eval(ckpt: Path, episodes: int, seed: int) -> dict:
    c, params, ckpt = load_agent(ckpt)
    result = evaluate(c, params, episodes=episodes, eps=c.eval_eps, seed=seed)
    return dict(env_step=checkpoint.read_meta(ckpt)["env_steps"], checkpoint=ckpt.name, **result)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="RUN/checkpoints/step_N, saved with its replay")
    parser.add_argument("--every", type=int, default=2000, help="agent steps between snapshots")
    parser.add_argument("--count", type=int, default=5, help="snapshots after the first")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1000, help="the evaluations' seed, one for all snapshots")
    parser.add_argument("--probe", type=Path, default=None, help="the probe's run directory")
    parser.add_argument("--out", type=Path, required=True, help="the JSON to write")
    args = parser.parse_args()
    source = args.checkpoint.resolve()
    meta = checkpoint.read_meta(source)
    if not meta.get("has_replay"):
        raise SystemExit(f"error: {source} was saved without its replay; the legs would refill it")
    start = meta["env_steps"]
    probe = args.probe or ROOT / "runs" / "probes" / f"{source.parent.parent.name}-{start}"
    make_probe(source, probe)
    result = dict(
        source=str(source.relative_to(ROOT)) if source.is_relative_to(ROOT) else str(source),
        command=" ".join(sys.argv),
        episodes=args.episodes,
        seed=args.seed,
        **run_info(),
        snapshots=[snapshot_eval(probe / "checkpoints" / source.name, args.episodes, args.seed)],
    )
    print(f"{start}: {result['snapshots'][-1]['mean']:.1f}", flush=True)
    for leg in range(1, args.count + 1):
        total = start + leg * args.every
        subprocess.run(
            [sys.executable, "train.py", "--resume", str(probe), "--total-steps", str(total), "--no-progress"],
            cwd=ROOT,
            check=True,
        )
        result["snapshots"].append(snapshot_eval(checkpoint.list_checkpoints(probe)[-1], args.episodes, args.seed))
        print(f"{total}: {result['snapshots'][-1]['mean']:.1f}", flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))  # after every leg: a stopped probe keeps what it measured
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
