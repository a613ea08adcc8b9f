"""The route a newcomer walks from `train.py` to the Double-Q target rule, for both loops: how many frames of the
package (train.py, jax_ddqn/) are on the stack when the rule runs in a training step (for the compiled loop, when
its chunk is traced), and how many of the package's own types those frames take or return. Issue #58 item 6 asks
for at most 10 frames and 14 types.

    python benchmarks/route.py
"""

from __future__ import annotations

import inspect
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import train  # noqa: E402
from jax_ddqn import learner as learner_module  # noqa: E402

TINY = ["--preset", "tiny", "--no-progress", "--total-env-steps", "400", "--checkpoint-every-env-steps", "0"]


def on_route(frame) -> bool:
    path = Path(frame.f_code.co_filename)
    return path == ROOT / "train.py" or path.parent == ROOT / "jax_ddqn"


def ours(value) -> list[str]:
    """The package's types among `value` and, one level down, the items of a tuple, list or dict it is."""
    items = [value]
    if type(value) in (tuple, list):
        items += list(value)
    elif type(value) is dict:
        items += list(value.values())
    return [f"{type(v).__module__}.{type(v).__qualname__}" for v in items if type(v).__module__.startswith("jax_ddqn")]


def arguments(frame) -> list:
    code = frame.f_code
    count = code.co_argcount + code.co_kwonlyargcount
    values = [frame.f_locals[name] for name in code.co_varnames[:count] if name in frame.f_locals]
    if code.co_flags & inspect.CO_VARARGS:
        values += list(frame.f_locals[code.co_varnames[count]])
    return values


def walk(loop: str) -> tuple[list[str], set[str]]:
    """(the route's functions, innermost first; the types they take or return) at the rule's first call from a
    training step."""
    route, types, waiting = [], set(), {}
    real = learner_module.double_q_targets

    def returned(frame, event, value):
        if event == "return" and id(frame) in waiting:
            types.update(ours(value))
            del waiting[id(frame)]
            if not waiting:
                sys.setprofile(None)

    def recording(*args, **kwargs):
        stack = [f for f in inspect.stack() if on_route(f.frame)]
        if not route and any(f.function == "advance" for f in stack):  # not set_up's shape-only trace
            route.extend(["learner.double_q_targets"] + [f"{Path(f.filename).stem}.{f.function}" for f in stack])
            for f in stack:
                types.update(t for v in arguments(f.frame) for t in ours(v))
                waiting[id(f.frame)] = f.frame
            sys.setprofile(returned)
        return real(*args, **kwargs)

    learner_module.double_q_targets = recording
    try:
        with tempfile.TemporaryDirectory() as run_dir:
            train.main([*TINY, "--loop", loop, "--run-dir", f"{run_dir}/run"])
    finally:
        sys.setprofile(None)
        learner_module.double_q_targets = real
    return route, types


def main() -> None:
    for loop in ("host", "compiled"):
        route, types = walk(loop)
        print(f"{loop}: {len(route)} frames, {len(types)} named types")
        print("  frames: " + " <- ".join(route))
        print("  types:  " + ", ".join(sorted(t.removeprefix("jax_ddqn.") for t in types)))


if __name__ == "__main__":
    main()
