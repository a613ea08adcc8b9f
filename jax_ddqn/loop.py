"""The training loop: run directory, resume, logging, evaluation, checkpoints and the NaN guard
around a stepper (jax_ddqn/stepping.py) that acts, steps the envs, adds to replay and learns.

`train` reads as its named steps over one explicit `Run`: set up (or resume), then per pass
advance the stepper (one env step on the host loop, a chunk on the compiled one) and log the
episodes that ended, then log, evaluate and checkpoint when each is due, until the step budget
is spent, a signal asks to stop or the learner goes non-finite; then finish. One process trains in a run
directory at a time (jax_ddqn/run_lock.py).

Several processes (`parallel.initialize`) run `train` side by side over one mesh of all their devices, taking every
decision alike (their learner metrics are the same, and a stop signal to one is agreed by all); process 0 logs the
run, evaluates and keeps best/; each process checkpoints its own replay shards (`parallel.process_dir`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from functools import partial
from importlib import metadata
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh

from jax_ddqn import checkpoint, parallel, replay
from jax_ddqn.checkpoint import CheckpointError
from jax_ddqn.config import (
    Config,
    ConfigError,
    default_run_dir,
    env_steps_per_iteration,
    from_dict,
    preset,
    seed_configs,
    to_dict,
    updates_per_iteration,
)
from jax_ddqn.envs import make_vector_env
from jax_ddqn.evaluate import evaluate
from jax_ddqn.learner import Learner, LearnerState, make_learner
from jax_ddqn.machine import machine_info
from jax_ddqn.run_lock import holding_run_dirs, lock_run_dir
from jax_ddqn.run_log import RunLogger, truncate_metrics
from jax_ddqn.stepping import CompiledSteps, HostSteps, compiled_chunk_iterations, lane_seeds, stack

# Fields that may differ between a run directory's config and a resumed or extended run.
# What --resume may change: how far to go, the display, and which loop steps the same algorithm.
RESUME_CHANGES = ("total_env_steps", "progress", "loop")
_RESUMABLE_FIELDS = {*RESUME_CHANGES, "run_dir", "overwrite"}
# The progress bar's sps= spans at least this long (once the run has): long enough to even out the host loop's
# per-step jitter, short enough to follow warm-up's end within seconds.
BAR_RATE_WINDOW_S = 10.0


class NonFiniteError(RuntimeError):
    pass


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


def prepare_run_dir(c: Config, resume: bool, info: dict) -> Path:
    """Create the run directory, or check that it holds this same run; writes config.json with `info` (run_info()).
    Of several processes, each its own (`parallel.process_dir`), which it returns."""
    run_dir = parallel.process_dir(default_run_dir(c))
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
    tmp = config_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(dict(config=to_dict(c), **info), indent=1))
    tmp.replace(config_path)
    return run_dir


def load_run_config(run_dir: str | Path) -> Config:
    """The config a run directory was started with (for --resume): this process's copy of it."""
    path = parallel.process_dir(run_dir) / "config.json"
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


class _StopFlag:
    """SIGINT/SIGTERM ask the loop to checkpoint and leave at the next iteration."""

    def __init__(self):
        self.signal = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        self.signal = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def recent_rate(marks: deque, t: float, env_steps: int, window_s: float = BAR_RATE_WINDOW_S) -> float:
    """Agent steps per second up to the mark (t, env_steps), counted from the newest earlier mark that is at least
    `window_s` old (the oldest one while the run is younger); `marks` (perf_counter seconds, agent steps) gets the
    new mark and drops the ones before that base. The bar's sps= is this rather than the log window's rate, which
    is set only every log_every_env_steps: the log at the end of warm-up left the warm-up's 1400 steps/s on the bar
    through the next 5k steps, 80 s of learning at 60."""
    marks.append((t, env_steps))
    while len(marks) > 1 and marks[1][0] <= t - window_s:
        marks.popleft()
    t0, steps0 = marks[0]
    return (env_steps - steps0) / (t - t0) if t > t0 else math.nan


def _progress_bar(c: Config, start: int, runs: int = 1):
    from tqdm import tqdm

    return tqdm(
        total=c.total_env_steps * runs,
        initial=start,
        unit="step",
        unit_scale=True,
        dynamic_ncols=True,
        disable=not c.progress,
        desc=c.game,
        smoothing=0.05,
    )


@dataclasses.dataclass
class Run:
    """What a training run carries from one named step to the next."""

    config: Config
    run_dir: Path
    info: dict  # run_info(): versions, commit and machine, saved with every checkpoint
    n_actions: int
    counters: Counters
    state: LearnerState
    buffer: replay.ReplayState
    steps: HostSteps | CompiledSteps
    log: RunLogger
    t_start: float  # perf_counter() at which the run would have started, had it never been interrupted
    last_good_state: LearnerState  # the newest learner whose metrics were finite (NaN rollback, final save)
    device_metrics: dict | None = None  # the latest learner metrics, still on device
    epsilon: float = 1.0  # the exploration rate of the latest env step
    next_log: float = math.inf  # env-step counts at which each is next due
    next_eval: float = math.inf
    next_ckpt: float = math.inf
    t_window: float = 0.0  # steps/s over the last logging window
    steps_window: int = 0
    rate_marks: deque = dataclasses.field(default_factory=deque)  # (t, env_steps) behind the bar's sps=
    bar_fields: dict = dataclasses.field(default_factory=dict)  # the bar's postfix, each field as last set


def train(c: Config, *, resume: bool = False) -> dict:
    """Train per `c`; with `resume`, continue from the run directory's latest checkpoint."""
    with holding_run_dirs():
        return train_seeds(c, resume) if c.num_seeds > 1 else train_one(c, resume)


def train_one(c: Config, resume: bool) -> dict:
    """One seed's run, as the module docstring lists its steps."""
    run = set_up(c, resume)
    bar = _progress_bar(c, run.counters.env_steps)
    stop_reason = None
    with _StopFlag() as stop:
        try:
            while stop_reason is None and run.counters.env_steps < c.total_env_steps:
                advance(run, bar)
                stop_reason = (
                    log_if_due(run, bar)
                    or evaluate_if_due(run, bar)
                    or checkpoint_if_due(run)
                    or parallel.signal_on_any(stop.signal)
                )
        except Exception as e:  # a peer's death surfaces as a failed collective, raised by whichever call waited
            if jax.process_count() == 1:
                raise
            run.log.close()
            kept = checkpoint.list_checkpoints(run.run_dir)
            parallel.exit_peer_lost(e, default_run_dir(c), str(kept[-1]) if kept else "none yet")
    bar.close()
    return finish(run, stop_reason or "done")


def set_up(c: Config, resume: bool) -> Run:
    """The run directory, envs, learner, replay and stepper: fresh, or as the latest checkpoint left them.

    With num_devices D > 1: D envs (one per device), the learner data-parallel over `parallel.DATA_AXIS`, its
    state replicated and the replay D shards (`open_run` with the mesh)."""
    mesh = device_mesh(c)
    envs = [make_vector_env(c, c.num_envs) for _ in ([0] if mesh is None else mesh.local_devices)]
    env = envs[0]
    n_actions = int(env.single_action_space.n)
    learner = make_learner(c, n_actions, data_axis=None if mesh is None else parallel.DATA_AXIS)
    opened = open_run(c, resume, learner, mesh)
    if c.loop == "compiled":
        steps = CompiledSteps(
            c,
            env if mesh is None else envs,
            learner,
            opened.act_key,
            opened.env_seed,
            opened.rows_in_buffer,
            opened.state,
            opened.buffer,
            chunk=compiled_chunk_iterations(c),
            mesh=mesh,
        )
    else:
        steps = HostSteps(c, env, learner, opened.act_key, opened.env_seed, opened.rows_in_buffer)
    run = start_run(c, opened, n_actions, steps)
    top = Path(default_run_dir(c))  # what the commands printed take on every process (run.run_dir on process 0)
    print("\n".join(f"[jax-ddqn] {line}" for line in start_lines(c, top, n_actions, opened.note)), flush=True)
    return run


def device_mesh(c: Config) -> Mesh | None:
    """The mesh a num_devices > 1 run shards over (None for one device); asking for more devices than JAX sees is
    a ConfigError, raised before the run directory is touched. Several processes need a mesh of all their devices."""
    if c.num_devices == 1 and jax.process_count() == 1:
        return None
    try:
        return parallel.data_mesh(c.num_devices)
    except ValueError as e:
        raise ConfigError(
            f"invalid {e} (JAX sees {jax.device_count()} {jax.default_backend()} device(s); "
            f"on a CPU, JAX_NUM_CPU_DEVICES={c.num_devices} simulates {c.num_devices})"
        ) from e


class Opened(NamedTuple):
    """A run directory opened for training: what `set_up` builds the stepper and the `Run` from."""

    run_dir: Path
    info: dict
    counters: Counters
    state: LearnerState
    buffer: replay.ReplayState
    rows_in_buffer: int
    act_key: jax.Array
    env_seed: int
    note: str


def open_run(c: Config, resume: bool, learner: Learner, mesh: Mesh | None = None) -> Opened:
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
        buffer = replay.init(
            c.replay_capacity, c.num_envs, (c.screen_size, c.screen_size), c.frame_stack, prioritized=c.per_alpha > 0
        )
        put = jax.numpy.asarray
    else:
        buffer = parallel.init_replay(c, mesh)
        put = partial(parallel.from_local, mesh=mesh)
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
    # Envs restart on resume; a seed offset by the iteration keeps their no-op starts fresh.
    env_seed = c.seed + 7919 * counters.iteration
    if mesh is not None:
        state = parallel.replicate(state, mesh)
    rows = int(np.max(parallel.local_part(buffer.size)))  # every shard holds the same rows: all devices add each step
    return Opened(run_dir, info, counters, state, buffer, rows, act_key, env_seed, note)


def resumable_checkpoints(run_dir: Path) -> list[Path]:
    """This process's checkpoints up to the newest step that every process has one of (all of them for one).

    A process killed while the others checkpoint leaves them one step ahead, so each keeps two (checkpoint.KEEP)
    and all resume from the step they share. Collective with several processes: all call."""
    if jax.process_count() == 1:
        return checkpoint.list_checkpoints(run_dir)
    ckpts = checkpoint.list_checkpoints(run_dir)[-checkpoint.KEEP :]
    steps = [checkpoint.read_meta(p)["env_steps"] for p in ckpts]
    rows = parallel.all_processes(np.array([-1] * (checkpoint.KEEP - len(steps)) + steps, np.int32)).tolist()
    shared = set.intersection(*map(set, rows)) - {-1}
    if not shared and max(map(max, rows)) >= 0:
        raise CheckpointError(
            f"cannot resume {run_dir}: the processes' checkpoints share no step (env steps "
            f"{rows}, a row per process, -1 for none)"
        )
    return [p for p, step in zip(ckpts, steps) if shared and step <= max(shared)]


def next_on_grid(at: int, every: int) -> float:
    """The first multiple of `every` after env step `at` (never, for 0). Evaluations and checkpoints keep a fresh
    run's grid however often a run is stopped: resumed from a SIGTERM checkpoint at 236k, it evaluates at 250k, not
    261k, so study runs compare step for step. (Logging counts from the resume step instead: the compiled loop's
    chunks do, and a chunk ends on each log boundary.)"""
    return (at // every + 1) * every if every else math.inf


def start_run(c: Config, opened: Opened, n_actions: int, steps: HostSteps | CompiledSteps) -> Run:
    """The `Run` over an opened run directory and its stepper; its metrics.jsonl gets the start record."""
    num_updates, learn_every = updates_per_iteration(c)
    log = RunLogger(opened.run_dir, tensorboard=parallel.process_index() == 0)  # the others' records are the same
    at = opened.counters.env_steps
    log.write(
        "start",
        at,
        note=opened.note,
        n_actions=n_actions,
        loop=c.loop,
        updates_per_call=num_updates,
        iterations_per_learn_call=learn_every,
    )
    now = time.perf_counter()
    return Run(
        c,
        opened.run_dir,
        opened.info,
        n_actions,
        opened.counters,
        opened.state,
        opened.buffer,
        steps,
        log,
        t_start=now - opened.counters.wall_s,
        last_good_state=opened.state,
        next_log=at + c.log_every_env_steps,
        next_eval=next_on_grid(at, c.eval_every_env_steps),
        next_ckpt=next_on_grid(at, c.checkpoint_every_env_steps),
        t_window=now,
        steps_window=at,
        rate_marks=deque([(now, at)]),
    )


def train_seeds(c: Config, resume: bool) -> dict:
    """`c.num_seeds` runs side by side in one compiled program (CompiledSteps with num_seeds). Each seed's run
    is an ordinary one in RUN_DIR/s<seed>/ (seed_configs), logged, evaluated and checkpointed by the same named
    steps as `train`'s, and resumable on its own; they advance and stop together."""
    runs = set_up_seeds(c, resume)
    bar = _progress_bar(c, sum(run.counters.env_steps for run in runs), runs=len(runs))
    reasons: list[str | None] = [None] * len(runs)
    with _StopFlag() as stop:
        while not any(reasons) and runs[0].counters.env_steps < c.total_env_steps:
            advance_seeds(runs, bar)
            reasons = [
                log_if_due(run, bar) or evaluate_if_due(run, bar) or checkpoint_if_due(run) or stop.signal
                for run in runs
            ]
    bar.close()
    # Every seed that is fine is finished (checkpointed) before a non-finite one raises.
    stopped_by = next(
        (f"seed {run.config.seed} went non-finite" for run, why in zip(runs, reasons) if why == "nonfinite"), None
    )
    order = sorted(range(len(runs)), key=lambda k: reasons[k] == "nonfinite")
    summaries = {runs[k].config.seed: finish(runs[k], reasons[k] or stopped_by or "done") for k in order}
    return dict(run_dir=default_run_dir(c), seeds=[summaries[run.config.seed] for run in runs])


def set_up_seeds(c: Config, resume: bool) -> list[Run]:
    """Each seed's run directory opened as `set_up` opens one, and one stepper of num_seeds x num_envs lanes."""
    device_mesh(c)  # refuses several processes, which need a mesh
    top = prepare_run_dir(c, resume, run_info())  # its config.json (with num_seeds) is what --resume reads
    env = make_vector_env(c, c.num_envs * c.num_seeds)
    n_actions = int(env.single_action_space.n)
    learner = make_learner(c, n_actions)  # the seed only picks keys, which each run's Opened holds
    configs = seed_configs(c)
    opened = [open_run(seed_c, resume, learner) for seed_c in configs]
    at = {o.counters.iteration for o in opened}
    if len(at) > 1:
        raise RunDirError(
            f"cannot resume {top}: its seeds' latest checkpoints are at different steps "
            f"({', '.join(f'{o.run_dir.name}: {o.counters.env_steps}' for o in opened)}); each "
            f"seed's directory resumes on its own with --resume {top}/s<seed>"
        )
    steps = CompiledSteps(
        c,
        env,
        learner,
        stack([o.act_key for o in opened]),
        lane_seeds([o.env_seed for o in opened], c.num_envs),
        opened[0].rows_in_buffer,
        [o.state for o in opened],
        [o.buffer for o in opened],
        chunk=compiled_chunk_iterations(c),
        num_seeds=c.num_seeds,
    )
    runs = [start_run(seed_c, o, n_actions, steps) for seed_c, o in zip(configs, opened)]
    lines = start_lines(c, top, n_actions, opened[0].note, agent_dir=runs[0].run_dir)
    lines[0] += f"; seeds {c.seed}-{c.seed + c.num_seeds - 1} in one program, seed k's run in {top}/s<k>/"
    print("\n".join(f"[jax-ddqn] {line}" for line in lines), flush=True)
    return runs


def advance(run: Run, bar) -> None:
    """One stepper call (an env step, or a compiled chunk of them), and the episodes it ended logged."""
    counters = run.counters
    run.state, run.buffer, *moved = run.steps.advance(
        run.state, run.buffer, counters.iteration, counters.env_steps, counters.episodes_learning
    )
    count(run, bar, *moved)


def advance_seeds(runs: list[Run], bar) -> None:
    """`advance` for runs that share one stepper: one compiled chunk moves them all."""
    counters = runs[0].counters  # every seed is at the same step
    states, buffers, metrics, iterations, eps, episodes = runs[0].steps.advance(
        [run.state for run in runs],
        [run.buffer for run in runs],
        counters.iteration,
        counters.env_steps,
        counters.episodes_learning,
    )
    for k, run in enumerate(runs):
        run.state, run.buffer = states[k], buffers[k]
        count(run, bar, metrics[k], iterations, eps, episodes[k])


def count(run: Run, bar, metrics: dict | None, iterations: int, eps: float, episodes: list) -> None:
    """What one stepper call did, into the run's counters, the bar and metrics.jsonl."""
    c, counters = run.config, run.counters
    run.epsilon = eps
    run.device_metrics = run.device_metrics if metrics is None else metrics
    counters.iteration += iterations
    counters.env_steps += iterations * env_steps_per_iteration(c)
    bar.update(iterations * env_steps_per_iteration(c))
    sps = recent_rate(run.rate_marks, time.perf_counter(), counters.env_steps)
    run.bar_fields.update(sps=f"{sps:.0f}")
    bar.set_postfix(run.bar_fields, refresh=False)
    for episode in episodes:
        counters.episodes += 1
        counters.episodes_learning += episode.env_step > c.warmup_env_steps
        counters.recent_returns = (counters.recent_returns + [episode.score])[-100:]
        run.log.write(
            "episode",
            episode.env_step,
            score=episode.score,
            length=episode.length,
            episode=counters.episodes,
            rolling100=float(np.mean(counters.recent_returns)),
            epsilon=episode.epsilon,
        )


def log_if_due(run: Run, bar) -> str | None:
    """Learner metrics, speed and epsilon to metrics.jsonl and the bar; "nonfinite" if the learner has gone NaN."""
    c, counters = run.config, run.counters
    if counters.env_steps < run.next_log:
        return None
    run.next_log += c.log_every_env_steps
    now = time.perf_counter()
    sps = (counters.env_steps - run.steps_window) / (now - run.t_window)
    run.t_window, run.steps_window = now, counters.env_steps
    record = dict(
        epsilon=run.epsilon,
        steps_per_s=sps,
        wall_s=now - run.t_start,
        episodes=counters.episodes,
        buffer_fill=run.steps.rows_in_buffer * env_steps_per_iteration(c),
        updates=int(run.state.update_count),
    )
    host = learner_health(run)
    if host is None:
        return "nonfinite"
    record.update(host)
    run.log.write("train", counters.env_steps, **record)
    rolling = np.mean(counters.recent_returns) if counters.recent_returns else float("nan")
    run.bar_fields.update(
        ep=counters.episodes,
        score=(counters.recent_returns or [float("nan")])[-1],
        avg100=f"{rolling:.1f}",
        eps=f"{run.epsilon:.2f}",
    )
    bar.set_postfix(run.bar_fields, refresh=False)
    return None


def evaluate_if_due(run: Run, bar) -> str | None:
    """Greedy evaluation on separate envs; a new best replaces RUN_DIR/best. "nonfinite" stops the run."""
    c, counters = run.config, run.counters
    if counters.env_steps < run.next_eval:
        return None
    run.next_eval += c.eval_every_env_steps
    if jax.process_count() > 1:  # process 0 evaluates; the health check is every process's, so all stop alike
        if learner_health(run) is None:
            return "nonfinite"
        if parallel.process_index() != 0:
            return None
    # One device's copy of the parameters (every device holds the same): evaluation is written for one device.
    params = run.state.params if c.num_devices == 1 else parallel.first_device(run.state.params)
    result = evaluate(
        c,
        params,
        episodes=c.eval_episodes,
        eps=c.eval_eps,
        value_estimates=True,
        seed=c.seed + 100_000 + counters.iteration,
    )
    counters.last_eval_mean = result["mean"]
    if counters.best_eval_mean is None or result["mean"] > counters.best_eval_mean:
        if learner_health(run) is None:
            return "nonfinite"
        counters.best_eval_mean = result["mean"]
        save(run, best=True)
    log_eval(run, bar, "eval", result)
    if c.second_eval_eps is not None:  # on the same seed, so both protocols start from the same no-op draws
        log_eval(
            run,
            bar,
            "eval2",
            evaluate(
                c,
                params,
                episodes=c.eval_episodes,
                eps=c.second_eval_eps,
                sticky_action_prob=c.second_eval_sticky_action_prob,
                seed=c.seed + 100_000 + counters.iteration,
            ),
        )
    return None


def log_eval(run: Run, bar, kind: str, result: dict) -> None:
    run.log.write(
        kind,
        run.counters.env_steps,
        **{k: v for k, v in result.items() if k != "game"},
        wall_s=time.perf_counter() - run.t_start,
    )
    bar.write(
        f"[{kind} @ {run.counters.env_steps}, eps {result['eps']}, sticky {result['sticky_action_prob']}] "
        f"{result['mean']:.2f} +- {result['std']:.2f} (min {result['min']:.0f}, max {result['max']:.0f})"
    )


def checkpoint_if_due(run: Run) -> str | None:
    if run.counters.env_steps < run.next_ckpt:
        return None
    run.next_ckpt += run.config.checkpoint_every_env_steps
    if learner_health(run) is None:  # never checkpoint a learner that has gone non-finite
        return "nonfinite"
    save(run)
    return None


def finish(run: Run, stop_reason: str) -> dict:
    """The final checkpoint and the run's summary; a learner that went NaN raises with the last good checkpoint."""
    counters = run.counters
    if stop_reason != "nonfinite" and learner_health(run) is None:  # went non-finite after the last check
        stop_reason = "nonfinite"
    if stop_reason == "nonfinite":
        kept = checkpoint.list_checkpoints(run.run_dir)
        run.log.close()
        run.steps.close()
        raise NonFiniteError(
            f"non-finite loss or Q-values at env step {counters.env_steps}; stopped. "
            f"Last good checkpoint kept: {kept[-1] if kept else 'none yet'}"
        )
    saved = save(run)
    run.log.write("end", counters.env_steps, reason=stop_reason, episodes=counters.episodes)
    run.log.close()
    run.steps.close()
    if not saved:
        raise CheckpointError("the final checkpoint could not be written; see the warning above")
    print(
        f"[jax-ddqn] stopped ({stop_reason}) at {counters.env_steps} env steps; checkpoint in "
        f"{run.run_dir}/checkpoints",
        flush=True,
    )
    return dict(
        run_dir=str(run.run_dir),
        env_steps=counters.env_steps,
        episodes=counters.episodes,
        reason=stop_reason,
        last_eval_mean=counters.last_eval_mean,
        rolling100=float(np.mean(counters.recent_returns)) if counters.recent_returns else None,
    )


def learner_health(run: Run) -> dict | None:
    """Host copy of the latest learner metrics; None (run must stop) if they are non-finite."""
    c = run.config
    if run.device_metrics is None:
        return {}
    host = {k: float(v) for k, v in jax.device_get(run.device_metrics).items()}
    if all(math.isfinite(v) for v in host.values()):
        run.last_good_state = run.state
        return host
    if c.stop_on_nonfinite:
        run.log.write("error", run.counters.env_steps, message=f"non-finite learner metrics {host}")
        return None
    run.state = run.last_good_state  # skip-and-continue: roll back to the last finite learner state
    run.log.write("warning", run.counters.env_steps, message="non-finite learner metrics; rolled back the learner")
    return {}


def save(run: Run, best: bool = False) -> bool:
    """Checkpoint now (or replace RUN_DIR/best); a failed write (full disk, say) is reported and the previous one
    kept."""
    c, counters = run.config, run.counters
    counters.wall_s = time.perf_counter() - run.t_start
    meta = dict(config=to_dict(c), n_actions=run.n_actions, counters=dataclasses.asdict(counters), **run.info)
    try:
        if best:
            checkpoint.save_best(run.run_dir, counters.env_steps, run.state, meta)
        else:
            checkpoint.save(
                run.run_dir, counters.env_steps, run.state, meta, run.buffer if c.checkpoint_buffer else None
            )
        return True
    except OSError as e:
        kept = [run.run_dir / checkpoint.BEST] if best else checkpoint.list_checkpoints(run.run_dir)
        kept = [k for k in kept if k.exists()]
        message = (
            f"{'best-eval ' if best else ''}checkpoint at {counters.env_steps} env steps failed ({e}); "
            f"previous checkpoint kept: {kept[-1] if kept else 'none'}"
        )
        print(f"[jax-ddqn] warning: {message}", file=sys.stderr, flush=True)
        run.log.write("warning", counters.env_steps, message=message)
        return False
