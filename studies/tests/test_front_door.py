"""The README's front door is generated from the runs: what a first evaluation >= 18 looks like in the log of
`python train.py` is the very line train.py prints (loop.log_eval) for that evaluation's record."""

from __future__ import annotations

from types import SimpleNamespace

from jax_ddqn import loop
from studies import index, rundata


def test_the_readmes_first_18_line_is_the_line_train_py_prints_for_that_evaluation(monkeypatch):
    monkeypatch.setattr(rundata, "READ_LIVE", False)
    shown = index.first_18_line()
    name, line = shown.split("'s first evaluation")[0], shown.split("```text\n")[1].split("\n```")[0]
    record = next(e for e in rundata.evaluations(name) if e["mean"] >= 18)
    result = {k: v for k, v in record.items() if k not in ("kind", "env_step", "wall_s")}
    printed = []
    run = SimpleNamespace(
        counters=SimpleNamespace(env_steps=record["env_step"]),
        log=SimpleNamespace(write=lambda *args, **fields: None),
        t_start=0.0,
    )
    loop.log_eval(run, SimpleNamespace(write=printed.append), "eval", {"policy": "online", **result})
    assert printed == [line]
