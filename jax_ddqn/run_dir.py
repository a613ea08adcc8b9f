"""The run directory: what it holds (config.json with the versions, commit and machine), whether a new run may
write there, the config and the state a resume continues with (`open_run`), and the lines a run prints first. One
process at a time trains in a run directory (jax_ddqn/run_lock.py); of several processes, each keeps its own
(`multihost.process_dir`)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
from functools import partial
from importlib import metadata
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh

from jax_ddqn import checkpoint, multihost, parallel, replay
from jax_ddqn.checkpoint import CheckpointError
from jax_ddqn.config import Config, default_run_dir, from_dict, preset, to_dict
from jax_ddqn.learner import Learner, LearnerState
from jax_ddqn.machine import machine_info
from jax_ddqn.run_lock import lock_run_dir
from jax_ddqn.run_log import truncate_metrics

# Fields that may differ between a run directory's config and a resumed or extended run.
# What --resume may change: how far to go, the display, and which loop steps the same algorithm.
RESUME_CHANGES = ("total_env_steps", "progress", "loop")
_RESUMABLE_FIELDS = {*RESUME_CHANGES, "run_dir", "overwrite"}


class RunDirError(RuntimeError):
    pass


def run_info() -> dict:
    versions = {name: metadata.version(name) for name in ("jax", "jaxlib", "flax", "optax", "ale-py", "numpy")}
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent
        ).stdout.strip()
    except OSError:
        commit = ""
    return dict(versions=versions, git_commit=commit or None, machine=machine_info())


def earlier_legs(config_path: Path, info: dict) -> list[dict]:
    """The legs a resumed run ran before this one, oldest first, each its fields of run_info() (`info`'s keys):
    config.json's own are the newest leg's, so a resume moves the old ones here rather than lose them."""
    if not config_path.exists():
        return []
    old = json.loads(config_path.read_text())
    return [*old.get("earlier_legs", []), {k: old.get(k) for k in info}]


def prepare_run_dir(c: Config, resume: bool, info: dict) -> Path:
    """Create the run directory, or check that it holds this same run; writes config.json with `info` (run_info()).
    Of several processes, each its own (`multihost.process_dir`), which it returns."""
    run_dir = multihost.process_dir(default_run_dir(c))
    config_path = run_dir / "config.json"
    if config_path.exists() and not resume and not c.overwrite:
        old = json.loads(config_path.read_text())["config"]
        differing = sorted(k for k, v in to_dict(c).items() if k not in _RESUMABLE_FIELDS and old.get(k) != v)
        if differing or checkpoint.list_checkpoints(run_dir):
            holds = "settings differ: " + ", ".join(differing) if differing else "it has checkpoints"
            raise RunDirError(
                f"run directory {run_dir} already holds a run ({holds}); "
                f"use --resume {run_dir} to continue it, --run-dir for a new one, or --overwrite to replace it"
            )
    lock_run_dir(run_dir)  # before anything is written or removed there
    if c.overwrite and not resume and run_dir.exists():
        for old_output in checkpoint.list_checkpoints(run_dir) + [run_dir / "tb", run_dir / checkpoint.BEST]:
            shutil.rmtree(old_output, ignore_errors=True)
        (run_dir / "metrics.jsonl").unlink(missing_ok=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    legs = earlier_legs(config_path, info) if resume else []
    tmp = config_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(dict(config=to_dict(c), **info, **({"earlier_legs": legs} if legs else {})), indent=1))
    tmp.replace(config_path)
    return run_dir


def load_run_config(run_dir: str | Path) -> Config:
    """The config a run directory was started with (for --resume): this process's copy of it."""
    path = multihost.process_dir(run_dir) / "config.json"
    if not path.exists():
        raise RunDirError(f"cannot resume {run_dir}: it has no config.json (is it a run directory?)")
    saved = json.loads(path.read_text())["config"]
    saved.update(run_dir=str(run_dir))
    return from_dict(saved)


def resume_config(saved: Config, asked: Config) -> Config:
    """`saved` (the run's config) with the RESUME_CHANGES fields of `asked`; asking to change any other is refused,
    so a flag given with --resume is never silently ignored."""
    old, new = to_dict(saved), to_dict(asked)
    changed = sorted(k for k, v in new.items() if k not in RESUME_CHANGES and old[k] != v)
    if changed:
        raise RunDirError(
            f"--resume continues {saved.run_dir} with its own settings, "
            f"so {', '.join(f'{k}={new[k]!r}' for k in changed)} "
            f"cannot apply (the run has {', '.join(f'{k}={old[k]!r}' for k in changed)}); on resume only "
            f"{', '.join(RESUME_CHANGES)} may change; start a new run with --run-dir for other settings"
        )
    return dataclasses.replace(saved, **{k: new[k] for k in RESUME_CHANGES})


def start_lines(c: Config, run_dir: Path, n_actions: int, note: str, agent_dir: Path | None = None) -> list[str]:
    """What a run prints first: where it writes, what it resolved to (config.json holds all of it), and the
    commands to watch, evaluate and resume it; the evaluate command names `agent_dir`'s learner (default run_dir:
    a num_seeds run's learners are in its seeds' directories) at the run's own eval eps (evaluate takes the
    sticky-action probability from the run's config), so a run evaluated at eps 0.05 is not re-scored at 0.01."""
    agent_dir = run_dir if agent_dir is None else agent_dir
    base = preset(c.preset, game=c.game)  # the crop the preset gives this game, so only real overrides show
    quiet = {"game", "run_dir", "overwrite", "progress"}
    changed = [f"{k}={v!r}" for k, v in to_dict(c).items() if k not in quiet and to_dict(base)[k] != v]
    if c.eval_every_env_steps:
        agent, where = f"{agent_dir}/{checkpoint.BEST}", f"{agent_dir}/eval-{checkpoint.BEST}.json"
    else:  # a run that never evaluates has no best/: its latest checkpoint instead
        agent, where = f"{agent_dir}", f"{agent_dir}/eval-step_<N>.json"
    return [
        f"{c.game} ({n_actions} actions), run dir {run_dir}: {note}",
        f"config: preset {c.preset}, game {c.game}, crop rows {c.crop_top} top / {c.crop_bottom} bottom, "
        f"screen {c.screen_size}x{c.screen_size}, architecture {c.architecture}, {c.total_env_steps:,} agent steps "
        f"({c.num_envs} envs, seed {c.seed}); the whole config is in {run_dir}/config.json",
        f"changed from preset {c.preset!r}: {', '.join(changed) if changed else 'nothing'}",
        f"watch:    tensorboard --logdir {run_dir}/tb",
        f"evaluate: python -m jax_ddqn.evaluate {agent} --episodes 10 --eps {c.eval_eps:g}   (writes {where})",
        f"resume:   python train.py --resume {run_dir}   (Ctrl-C saves a checkpoint first; "
        f"--total-steps N continues further)",
    ]


def resumable_checkpoints(run_dir: Path) -> list[Path]:
    """This process's checkpoints up to the newest step that every process has one of (all of them for one).

    A process killed while the others checkpoint leaves them one step ahead, so each keeps two (checkpoint.KEEP)
    and all resume from the step they share. Collective with several processes: all call."""
    if not multihost.several_processes():
        return checkpoint.list_checkpoints(run_dir)
    ckpts = checkpoint.list_checkpoints(run_dir)[-checkpoint.KEEP :]
    steps = [checkpoint.read_meta(p)["env_steps"] for p in ckpts]
    rows = multihost.all_processes(np.array([-1] * (checkpoint.KEEP - len(steps)) + steps, np.int32)).tolist()
    shared = set.intersection(*map(set, rows)) - {-1}
    if not shared and max(map(max, rows)) >= 0:
        raise CheckpointError(
            f"cannot resume {run_dir}: the processes' checkpoints share no step (env steps "
            f"{rows}, a row per process, -1 for none)"
        )
    return [p for p, step in zip(ckpts, steps) if shared and step <= max(shared)]


@dataclasses.dataclass
class Counters:
    """Host-side loop state that a checkpoint carries besides the learner."""

    env_steps: int = 0
    iteration: int = 0
    episodes: int = 0
    episodes_learning: int = 0  # episodes finished after warm-up (per-episode epsilon decay)
    recent_returns: list = dataclasses.field(default_factory=list)  # last 100 raw scores
    last_eval_mean: float | None = None
    best_eval_mean: float | None = None  # RUN_DIR/best holds the learner that scored it
    wall_s: float = 0.0  # training wall-clock so far, summed over resumed segments


class RunStart(NamedTuple):
    """What a run starts from, fresh or as its latest checkpoint left it: its directory and counters, its learner
    and replay, and the acting key and env seed its first state is made with."""

    run_dir: Path
    info: dict  # run_info(): versions, commit and machine, saved with every checkpoint
    counters: Counters
    learner: LearnerState
    replay: replay.ReplayState
    rows_in_buffer: int  # rows per lane the replay holds
    act_key: jax.Array
    env_seed: int
    note: str  # how it started ("fresh run", "resumed at ..."), for the start record and the first line


def open_run(c: Config, resume: bool, learner: Learner, mesh: Mesh | None = None) -> RunStart:
    """The run directory, and the learner, replay and counters: fresh, or as its latest checkpoint left them.

    With a `mesh`, the learner state comes back replicated over it and the replay as one shard per device: a
    checkpoint holds the learner once and the shards stacked [D, ...]."""
    info = run_info()
    run_dir = prepare_run_dir(c, resume, info)
    init_key, act_key = jax.random.split(jax.random.PRNGKey(c.seed))
    ckpts = resumable_checkpoints(run_dir) if resume else []
    meta = checkpoint.read_meta(ckpts[-1]) if ckpts else None
    counters = Counters(**meta["counters"]) if meta is not None else Counters()
    state = learner.init(init_key)
    if mesh is None:
        buffer, put = replay.for_config(c), jax.numpy.asarray
    else:
        buffer, put = parallel.init_replay(c, mesh), partial(parallel.from_local, mesh=mesh)
    note = "fresh run"
    if meta is not None:
        state = checkpoint.restore_learner(ckpts[-1], state)
        if meta["has_replay"]:
            buffer = checkpoint.restore_replay(ckpts[-1], buffer, put=put)
            note = f"resumed at {counters.env_steps} env steps with the replay buffer restored"
        else:
            note = f"resumed at {counters.env_steps} env steps; replay buffer refilling from empty"
        truncate_metrics(run_dir, counters.env_steps)
    elif resume:
        note = "resume asked, but no checkpoint yet: starting fresh"
        truncate_metrics(run_dir, 0)
    if mesh is not None:
        state = parallel.replicate(state, mesh)
    rows = int(np.max(parallel.local_part(buffer.size)))  # every shard holds the same rows: all devices add each step
    return RunStart(
        run_dir=run_dir,
        info=info,
        counters=counters,
        learner=state,
        replay=buffer,
        rows_in_buffer=rows,
        act_key=act_key,
        env_seed=c.seed + 7919 * counters.iteration,  # envs restart on resume; offset, their no-op starts are fresh
        note=note,
    )
