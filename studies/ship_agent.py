"""Package a training run's best-evaluated learner as a shippable agent directory, then evaluate it.

    python studies/ship_agent.py runs/NAME pretrained/pong [--episodes 10 --eps 0.01 --seed 1000]

DEST gets the run's config.json and metrics.jsonl (the real curve the notebooks plot),
summary.json and curve.png when the run has them, `checkpoints/step_<N>/` copied from
RUN/best (the learner at the run's best periodic evaluation; the latest checkpoint if the
run has no best/), and eval.json: a fresh evaluation of that checkpoint by
`python -m jax_ddqn.evaluate` on seeds the training evaluations never used. DEST/README.md is then built by
`python studies/lab.py report` from DEST/page.md, whose figures are placeholders read from these files
(studies/figures.py: agent, agentbest, protocol, protocols).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from jax_ddqn import checkpoint, evaluate

RUN_FILES = ("config.json", "metrics.jsonl", "summary.json", "curve.png")


def ship(run_dir: Path, dest: Path, episodes: int, eps: float, seed: int) -> dict:
    best = run_dir / checkpoint.BEST
    source = best if (best / "meta.json").is_file() else checkpoint.resolve(run_dir)
    env_steps = checkpoint.read_meta(source)["env_steps"]
    if dest.exists():
        shutil.rmtree(dest)
    (dest / "checkpoints").mkdir(parents=True)
    for name in RUN_FILES:
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, dest / name)
    shutil.copytree(source, dest / "checkpoints" / f"step_{env_steps:012d}")
    result = evaluate.main(
        [
            str(dest),
            "--episodes",
            str(episodes),
            "--eps",
            str(eps),
            "--seed",
            str(seed),
            "--json-out",
            str(dest / "eval.json"),
        ]
    )
    result["shipped_from"] = dict(run_dir=str(run_dir), checkpoint=source.name, env_steps=env_steps)
    (dest / "eval.json").write_text(json.dumps(result, indent=1))
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("dest", type=Path)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--eps", type=float, default=0.01)
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    ship(args.run_dir, args.dest, args.episodes, args.eps, args.seed)


if __name__ == "__main__":
    main()
