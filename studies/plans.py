"""Every study's plan (STUDY/plan.toml) as data: its runs, their flags, lengths, evaluation schedule and CPU."""

from __future__ import annotations

import dataclasses
import tomllib
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]  # the repository
LAB = ROOT / "studies"
LIVE = ROOT / "runs/studies"  # LIVE/STUDY/RUN: a run's directory while it trains (runs/ is not in git)


class PlanError(ValueError):
    """A plan names a run twice, or a field the runner does not know."""


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """One planned run: train.py's flags (a preset, `python train.py`'s own if none, and fields beyond it), and where
    it lives."""

    study: str
    name: str
    flags: tuple[str, ...]
    total_steps: int  # agent steps
    eval_every: int  # agent steps
    label: str = ""
    role: str = ""
    cpu: str = ""  # machine.machine_info()'s cpu_family_model it must run on, or "" for any
    rerun_of: str = ""  # the run this one repeats on another CPU
    compare_with: str = ""  # the run its page sets beside it
    earlier_legs: str = ""  # earlier legs of a run resumed before config.json kept them (its fields: the last leg)
    ended: str = ""  # why a run of the record stopped short of total_steps and will not go on ("" = it may)
    no_carry: str = ""  # why a partial run commits no carry, its checkpoints in runs/ alone ("" = it commits one)

    @property
    def archive(self) -> Path:
        """The committed copy: config.json, metrics.jsonl and, while the run is partial, its carry."""
        return LAB / self.study / "runs" / self.name

    @property
    def live(self) -> Path:
        return LIVE / self.study / self.name

    def train_flags(self) -> list[str]:
        """train.py's flags that start this run."""
        return [
            *self.flags,
            "--total-steps",
            str(self.total_steps),
            "--eval-every",
            str(self.eval_every),
            "--no-progress",
        ]


RUN_FIELDS = {f.name for f in dataclasses.fields(RunPlan)} - {"study", "name"}


@cache
def settings(study: str) -> dict:
    """The study's plan.toml, whole: its page settings beside its runs."""
    return tomllib.loads((LAB / study / "plan.toml").read_text())


def studies() -> list[str]:
    """Every folder of the lab with a plan, in name order."""
    return sorted(p.parent.name for p in LAB.glob("*/plan.toml"))


def runs(study: str) -> dict[str, RunPlan]:
    """The study's planned runs, in the plan's order."""
    plan = settings(study)
    out = {}
    for name, fields in plan.get("runs", {}).items():
        unknown = set(fields) - RUN_FIELDS
        if unknown:
            raise PlanError(
                f"{study}/plan.toml: run {name} has unknown fields {sorted(unknown)}; allowed: {sorted(RUN_FIELDS)}"
            )
        fields = {"total_steps": plan["total_steps"], "eval_every": plan["eval_every"], **fields}
        out[name] = RunPlan(study=study, name=name, **{**fields, "flags": tuple(fields["flags"])})
    return out


@cache
def every_run() -> dict[str, RunPlan]:
    """Every planned run of every study by name: names are unique across the lab, so a page may name another
    study's run."""
    out: dict[str, RunPlan] = {}
    for study in studies():
        for name, run in runs(study).items():
            if name in out:
                raise PlanError(f"run {name} is planned by both {out[name].study} and {study}")
            out[name] = run
    return out


def find(ref: str) -> RunPlan:
    """A run by NAME or STUDY/NAME; when it is neither, an error in one line naming what there is: the study's
    runs where the study exists, else the studies."""
    study, _, name = ref.rpartition("/")
    known = every_run()
    if study and study not in studies():
        raise PlanError(f"no study {study!r}; the studies: {', '.join(studies())}")
    if study and name not in runs(study):
        elsewhere = f" ({name} is in {known[name].study})" if name in known else ""
        raise PlanError(f"{study} plans no run {name!r}{elsewhere}; its runs: {', '.join(runs(study))}")
    if name not in known:
        raise PlanError(
            f"no study plans a run {name!r}; the studies: {', '.join(studies())} "
            "(`python studies/lab.py status STUDY` lists a study's runs)"
        )
    return known[name]
