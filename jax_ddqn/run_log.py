"""Run logging: metrics.jsonl (one JSON object a line) and TensorBoard events."""

from __future__ import annotations

import json
import os
from pathlib import Path

from tensorboardX import SummaryWriter

METRICS_FILE = "metrics.jsonl"


def read_metrics(run_dir: str | Path) -> list[dict]:
    """Every complete line of a run's metrics file (a torn last line is skipped)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except ValueError:
            continue
    return records


def truncate_metrics(run_dir: str | Path, env_steps: int) -> None:
    """Keep only complete records up to `env_steps` (a resume point), rewritten atomically."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return
    kept = [r for r in read_metrics(run_dir) if r.get("env_step", 0) <= env_steps]
    tmp = path.with_suffix(".jsonl.tmp")
    with open(tmp, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in kept)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class RunLogger:
    """Appends records to metrics.jsonl and mirrors scalars to TensorBoard."""

    def __init__(self, run_dir: str | Path, tensorboard: bool = True):
        self.path = Path(run_dir) / METRICS_FILE
        self.file = open(self.path, "a")
        self.tb = SummaryWriter(str(Path(run_dir) / "tb")) if tensorboard else None

    def write(self, kind: str, env_step: int, **values) -> None:
        record = {"kind": kind, "env_step": int(env_step), **values}
        # One write call per line, flushed: a crash leaves at most one torn last line.
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for name, value in values.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    self.tb.add_scalar(f"{kind}/{name}", value, env_step)

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()
