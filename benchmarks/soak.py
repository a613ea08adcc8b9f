"""Soak: a long run at small settings with RSS sampled over time; memory must stay flat once replay is full.

python benchmarks/soak.py --steps 1000000 [--out benchmarks/results/soak.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--every-s", type=float, default=5.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "soak.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "train.py",
            "--preset",
            "tiny",
            "--no-progress",
            "--run-dir",
            tmp,
            "--total-steps",
            str(args.steps),
            "--replay-capacity",
            "40000",
            "--checkpoint-every",
            "100000",
            "--log-every-env-steps",
            "10000",
            "--max-episode-frames",
            "108000",
        ]
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        samples, t0 = [], time.time()
        while proc.poll() is None:
            rss = rss_mib(proc.pid)
            steps = 0
            metrics = Path(tmp) / "metrics.jsonl"
            if metrics.exists():
                lines = metrics.read_text().splitlines()
                steps = json.loads(lines[-1])["env_step"] if lines else 0
            if rss is not None:
                samples.append(dict(t_s=round(time.time() - t0, 1), env_step=steps, rss_mib=round(rss, 1)))
            time.sleep(args.every_s)
        err = proc.stderr.read()
    if proc.returncode != 0:
        raise SystemExit(f"soak run failed ({proc.returncode}): {err[-2000:]}")
    full = [s for s in samples if s["env_step"] >= 40_000 + 10_000]  # replay full, plus a margin
    result = dict(
        command=" ".join(cmd[1:]),
        steps=args.steps,
        wall_s=time.time() - t0,
        samples=samples,
        rss_after_full_first_mib=full[0]["rss_mib"] if full else None,
        rss_after_full_max_mib=max(s["rss_mib"] for s in full) if full else None,
        rss_after_full_last_mib=full[-1]["rss_mib"] if full else None,
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}))


if __name__ == "__main__":
    main()
