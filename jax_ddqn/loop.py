"""The training loop: resume, logging, evaluation, checkpoints and the NaN guard around one stepper
(jax_ddqn/stepping.py) that acts, steps the envs, adds to replay and learns, for one run or many.

`train` reads as its named steps over a list of `Run`s (one, or num_seeds side by side): set up (or resume), then
per pass advance the stepper once for all of them and count the episodes that ended, then for each run the NaN
guard, logging, evaluation and the checkpoint when each is due, until the step budget is spent, a signal asks to
stop or a learner goes non-finite (`Stop`); then finish each. One process trains in a run directory at a time
(jax_ddqn/run_lock.py; the directory itself and what a run starts from: jax_ddqn/run_dir.py).

Several processes (`multihost.initialize`) run `train` side by side over one mesh of all their devices, taking every
decision alike (their learner metrics are the same, and a stop signal to one is agreed by all); process 0 logs the
run, evaluates (the others wait at a barrier) and keeps best/; each process checkpoints its own replay shards
(`multihost.process_dir`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import signal
import sys
import time
from collections import deque
from pathlib import Path

import jax
import numpy as np
from jax.sharding import Mesh

from jax_ddqn import checkpoint, multihost, parallel
from jax_ddqn.checkpoint import CheckpointError
from jax_ddqn.config import (
    SHARED_EVAL_SEED,
    Config,
    ConfigError,
    default_run_dir,
    env_steps_per_iteration,
    seed_configs,
    to_dict,
    updates_per_iteration,
)
from jax_ddqn.envs import Finished, make_vector_env
from jax_ddqn.evaluate import evaluate
from jax_ddqn.host_loop import HostSteps
from jax_ddqn.learner import LearnerState, make_learner, policy_params
from jax_ddqn.run_dir import Counters, RunDirError, RunStart, open_run, prepare_run_dir, run_info, start_lines
from jax_ddqn.run_lock import holding_run_dirs
from jax_ddqn.run_log import RunLogger
from jax_ddqn.stepping import CompiledSteps, RunState, Stepped, compiled_steps, zero_metrics

# The progress bar's sps= spans at least this long (once the run has): long enough to even out the host loop's
# per-step jitter, short enough to follow warm-up's end within seconds.
BAR_RATE_WINDOW_S = 10.0


class NonFiniteError(RuntimeError):
    pass


class Stop(enum.Enum):
    """Why a run left the loop; the value is what metrics.jsonl's end record and the summary say."""

    DONE = "done"
    SIGINT = "SIGINT"
    SIGTERM = "SIGTERM"
    NONFINITE = "nonfinite"
    OTHER_SEED_NONFINITE = "another seed of this program went non-finite"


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


def eta_text(learning_from: tuple[float, int] | None, t: float, env_steps: int, total: int) -> str:
    """The bar's eta=: the agent steps left at the learning phase's rate so far, measured from its first mark
    (perf_counter seconds, agent steps), evaluations included; "?" until there is one. tqdm's own ETA averaged in the
    warm-up, which runs about 20 times faster (no updates), so just after it promised a fraction of the real time."""
    if learning_from is None or t <= learning_from[0] or env_steps <= learning_from[1]:
        return "?"
    left = max(total - env_steps, 0) * (t - learning_from[0]) / (env_steps - learning_from[1])
    return f"{int(left) // 3600}:{int(left) % 3600 // 60:02d}:{int(left) % 60:02d}"


class Progress:
    """The progress bar every run of a program shares: agent steps of all of them, one run's recent rate, and an
    ETA from the learning phase's rate."""

    def __init__(self, c: Config, runs: int, env_steps: int):
        from tqdm import tqdm

        self.bar = tqdm(
            total=c.total_env_steps * runs,
            initial=env_steps * runs,
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            disable=not c.progress,
            desc=c.game,
            smoothing=0.05,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]",  # eta= below
        )
        self.runs, self.fields, self.eta = runs, {}, "?"
        self.total, self.warmup = c.total_env_steps, c.warmup_env_steps
        now = time.perf_counter()
        self.rate_marks = deque([(now, env_steps)])
        self.learning_from = (now, env_steps) if env_steps >= self.warmup else None  # a resume past warm-up

    def advanced(self, steps: int, env_steps: int) -> None:
        """Each run took `steps` agent steps, to `env_steps`."""
        self.bar.update(steps * self.runs)
        now = time.perf_counter()
        if self.learning_from is None and env_steps >= self.warmup:
            self.learning_from = (now, env_steps)
        self.eta = eta_text(self.learning_from, now, env_steps, self.total)
        self.show(sps=f"{recent_rate(self.rate_marks, now, env_steps):.0f}")

    def show(self, **fields) -> None:
        self.fields.update(fields)
        self.bar.set_postfix({**self.fields, "eta": self.eta}, refresh=False)

    def write(self, line: str) -> None:
        self.bar.write(line)

    def close(self) -> None:
        self.bar.close()


@dataclasses.dataclass
class Due:
    """The agent-step counts at which a run next logs, evaluates and checkpoints."""

    log: float
    eval: float
    checkpoint: float

    def first(self) -> float:
        return min(self.log, self.eval, self.checkpoint)


@dataclasses.dataclass
class Run:
    """One run's files, state and bookkeeping, carried from one named step of the loop to the next."""

    config: Config
    run_dir: Path
    info: dict  # run_info(): versions, commit and machine, saved with every checkpoint
    n_actions: int
    counters: Counters
    state: RunState
    log: RunLogger
    due: Due
    t_start: float  # perf_counter() at which the run would have started, had it never been interrupted
    window: tuple[float, int]  # (perf_counter, env_steps) at the last log: its steps/s
    last_finite: LearnerState  # the newest learner whose metrics were finite (NaN rollback, final save)
    learner_metrics: dict = dataclasses.field(default_factory=dict)  # host copy, as the NaN guard last read them
    epsilon: float = 1.0  # the exploration rate of the latest env step


def train(c: Config, *, resume: bool = False) -> dict:
    """Train per `c` (one run, or num_seeds side by side), as the module docstring lists the steps; with `resume`,
    continue from the run directory's latest checkpoint. -> one shape for one seed or many: the run directory, the
    agent steps and the reason it stopped (its seeds step and stop together), and under "seeds" each seed's summary
    (`finish`: its own directory, episodes and last evaluation)."""
    with holding_run_dirs():
        runs, steps = set_up(c, resume)
        progress = Progress(c, len(runs), runs[0].counters.env_steps)
        reasons: list[Stop | None] = [None] * len(runs)
        with _StopFlag() as stop, multihost.exit_if_peer_lost(default_run_dir(c), lambda: newest_checkpoint(runs[0])):
            while not any(reasons) and runs[0].counters.env_steps < c.total_env_steps:
                at = runs[0].counters  # every run is at the same step
                stepped = steps.advance([run.state for run in runs], at.iteration, at.env_steps, at.episodes_learning)
                count_stepped(runs, stepped, progress)
                reasons = [keep_up(run, steps, progress) for run in runs]
                signalled = multihost.signal_on_any(stop.signal)
                reasons = [why or (signalled and Stop(signalled)) for why in reasons]
        progress.close()
    # Every run that is fine is finished (checkpointed) before a non-finite one raises.
    nonfinite = Stop.NONFINITE in reasons
    fine = Stop.OTHER_SEED_NONFINITE if nonfinite else Stop.DONE
    order = sorted(range(len(runs)), key=lambda k: reasons[k] == Stop.NONFINITE)
    try:
        summaries = {k: finish(runs[k], reasons[k] or fine) for k in order}
    finally:
        steps.close()
    return dict(
        run_dir=default_run_dir(c),
        env_steps=runs[0].counters.env_steps,
        reason=(reasons[0] or fine).value,
        seeds=[summaries[k] for k in range(len(runs))],
    )


def set_up(c: Config, resume: bool) -> tuple[list[Run], HostSteps | CompiledSteps]:
    """Each run's directory opened (fresh, or as its latest checkpoint left it), the envs, the learner and one
    stepper for all runs. num_seeds S > 1: S ordinary runs in RUN_DIR/s<seed>/ (seed_configs), resumable on their
    own, stepped by one program over one env of S x num_envs lanes. num_devices D > 1: one env per device, the
    learner data-parallel over `parallel.DATA_AXIS`, its state replicated and the replay D shards."""
    mesh = device_mesh(c)
    configs = [c]
    if c.num_seeds > 1:
        prepare_run_dir(c, resume, run_info())  # its config.json (with num_seeds) is what --resume reads
        configs = seed_configs(c)
    envs = [make_vector_env(c, c.num_envs * c.num_seeds) for _ in ([0] if mesh is None else mesh.local_devices)]
    n_actions = int(envs[0].single_action_space.n)
    learner = make_learner(c, n_actions, data_axis=None if mesh is None else parallel.DATA_AXIS)
    starts = [open_run(one, resume, learner, mesh) for one in configs]
    if len({s.counters.iteration for s in starts}) > 1:
        raise RunDirError(
            f"cannot resume {default_run_dir(c)}: its seeds' latest checkpoints are at different steps "
            f"({', '.join(f'{s.run_dir.name}: {s.counters.env_steps}' for s in starts)}); each "
            f"seed's directory resumes on its own with --resume {default_run_dir(c)}/s<seed>"
        )
    rows = starts[0].rows_in_buffer
    metrics = zero_metrics(c, n_actions, starts[0].learner)
    if c.loop == "host":
        steps = HostSteps(c, envs[0], learner, rows)
        states = [steps.start(starts[0], metrics)]
    else:
        steps, states = compiled_steps(c, envs, learner, starts, metrics, mesh, rows)
    runs = [start_run(one, start, n_actions, state) for one, start, state in zip(configs, starts, states)]
    top = Path(default_run_dir(c))  # what the commands printed take on every process (run.run_dir on process 0)
    lines = start_lines(c, top, n_actions, starts[0].note, agent_dir=runs[0].run_dir)
    if c.num_seeds > 1:
        lines[0] += f"; seeds {c.seed}-{c.seed + c.num_seeds - 1} in one program, seed k's run in {top}/s<k>/"
    print("\n".join(f"[jax-ddqn] {line}" for line in lines), flush=True)
    return runs, steps


def device_mesh(c: Config) -> Mesh | None:
    """The mesh a num_devices > 1 run shards over (None for one device); asking for more devices than JAX sees is
    a ConfigError, raised before the run directory is touched. Several processes need a mesh of all their devices."""
    if c.num_devices == 1 and not multihost.several_processes():
        return None
    try:
        return parallel.data_mesh(c.num_devices)
    except ValueError as e:
        raise ConfigError(
            f"invalid {e} (JAX sees {jax.device_count()} {jax.default_backend()} device(s); "
            f"on a CPU, JAX_NUM_CPU_DEVICES={c.num_devices} simulates {c.num_devices})"
        ) from e


def next_on_grid(at: int, every: int) -> float:
    """The first multiple of `every` after env step `at` (never, for 0). Evaluations and checkpoints keep a fresh
    run's grid however often a run is stopped: resumed from a SIGTERM checkpoint at 236k, it evaluates at 250k, not
    261k, so study runs compare step for step. (Logging counts from the resume step instead: the compiled loop's
    chunks do, and a chunk ends on each log boundary.)"""
    return (at // every + 1) * every if every else math.inf


def start_run(c: Config, start: RunStart, n_actions: int, state: RunState) -> Run:
    """The `Run` from its start and its first state; its metrics.jsonl gets the start record."""
    num_updates, learn_every = updates_per_iteration(c)
    log = RunLogger(start.run_dir, tensorboard=multihost.is_lead())  # the others' records are the same
    at = start.counters.env_steps
    log.write(
        "start",
        at,
        note=start.note,
        n_actions=n_actions,
        loop=c.loop,
        updates_per_call=num_updates,
        iterations_per_learn_call=learn_every,
    )
    now = time.perf_counter()
    due = Due(
        at + c.log_every_env_steps,
        next_on_grid(at, c.eval_every_env_steps),
        next_on_grid(at, c.checkpoint_every_env_steps),
    )
    return Run(
        config=c,
        run_dir=start.run_dir,
        info=start.info,
        n_actions=n_actions,
        counters=start.counters,
        state=state,
        log=log,
        due=due,
        t_start=now - start.counters.wall_s,
        window=(now, at),
        last_finite=start.learner,
    )


def count_stepped(runs: list[Run], stepped: Stepped, progress: Progress) -> None:
    """What one stepper call did for every run (an env step, or a compiled chunk of them), counted: its state, its
    exploration rate, its counters and the episodes that ended."""
    for run, state, finished in zip(runs, stepped.states, stepped.finished):
        run.state, run.epsilon = state, float(stepped.epsilons[stepped.iterations - 1])
        count(run, stepped.iterations, finished, stepped.epsilons)
    progress.advanced(stepped.iterations * env_steps_per_iteration(runs[0].config), runs[0].counters.env_steps)


def count(run: Run, iterations: int, finished: Finished, epsilons: np.ndarray) -> None:
    """One stepper call's iterations and the episodes its lanes ended (`finished` [T, L], `epsilons` [T] the
    steps' exploration rates), into the run's counters and metrics.jsonl, step by step, lane by lane."""
    c, counters = run.config, run.counters
    per_iteration, before = env_steps_per_iteration(c), counters.env_steps
    counters.iteration += iterations
    counters.env_steps += iterations * per_iteration
    for t, lane in zip(*np.nonzero(finished.ended)):
        env_step = before + (int(t) + 1) * per_iteration  # the count after the step that ended it
        score = float(finished.returns[t, lane])
        counters.episodes += 1
        counters.episodes_learning += env_step > c.warmup_env_steps
        counters.recent_returns = (counters.recent_returns + [score])[-100:]
        run.log.write(
            "episode",
            env_step,
            score=score,
            length=int(finished.lengths[t, lane]),
            episode=counters.episodes,
            rolling100=float(np.mean(counters.recent_returns)),
            epsilon=float(epsilons[t]),
        )


def keep_up(run: Run, steps: HostSteps | CompiledSteps, progress: Progress) -> Stop | None:
    """What is due after a stepper call, in order: the NaN guard, then logging, evaluation and the checkpoint."""
    stop = guard_nonfinite_if_due(run)
    if stop is None:
        log_if_due(run, steps, progress)
        evaluate_if_due(run, progress)
        checkpoint_if_due(run)
    return stop


def guard_nonfinite_if_due(run: Run) -> Stop | None:
    """The NaN guard, before anything is logged, evaluated or checkpointed: reads the newest learner metrics to the
    host, and if any is non-finite stops the run (Stop.NONFINITE: `finish` keeps the last good checkpoint) or, with
    stop_on_nonfinite off, rolls the learner back to the newest one whose metrics were finite."""
    if run.counters.env_steps < run.due.first():
        return None
    return guard_nonfinite(run)


def guard_nonfinite(run: Run) -> Stop | None:
    if not int(run.state.learner.update_count):  # no update yet: the metrics are the zeros they start as
        return None
    host = {k: float(v) for k, v in jax.device_get(run.state.metrics).items()}
    if all(math.isfinite(v) for v in host.values()):
        run.last_finite, run.learner_metrics = run.state.learner, host
        return None
    if run.config.stop_on_nonfinite:
        run.log.write("error", run.counters.env_steps, message=f"non-finite learner metrics {host}")
        return Stop.NONFINITE
    run.state, run.learner_metrics = run.state._replace(learner=run.last_finite), {}
    run.log.write("warning", run.counters.env_steps, message="non-finite learner metrics; rolled back the learner")
    return None


def log_if_due(run: Run, steps: HostSteps | CompiledSteps, progress: Progress) -> None:
    """Learner metrics (as the NaN guard read them), speed and epsilon to metrics.jsonl and the bar."""
    c, counters = run.config, run.counters
    if counters.env_steps < run.due.log:
        return
    run.due.log += c.log_every_env_steps
    now, (then, steps_then) = time.perf_counter(), run.window
    run.window = (now, counters.env_steps)
    run.log.write(
        "train",
        counters.env_steps,
        epsilon=run.epsilon,
        steps_per_s=(counters.env_steps - steps_then) / (now - then),
        wall_s=now - run.t_start,
        episodes=counters.episodes,
        buffer_fill=steps.rows_in_buffer * env_steps_per_iteration(c),
        updates=int(run.state.learner.update_count),
        **run.learner_metrics,
    )
    rolling = np.mean(counters.recent_returns) if counters.recent_returns else float("nan")
    score = (counters.recent_returns or [float("nan")])[-1]
    progress.show(ep=counters.episodes, score=score, avg100=f"{rolling:.1f}", eps=f"{run.epsilon:.2f}")


def eval_seed(run: Run) -> int:
    """Both protocols' seed at this evaluation, so they start from the same no-op draws: with eval_seeds shared,
    the agent step's, the same in every run; per_run, the run's own (config.eval_seeds)."""
    if run.config.eval_seeds == "shared":
        return SHARED_EVAL_SEED + run.counters.env_steps
    return run.config.seed + 100_000 + run.counters.iteration


def played(run: Run, policy: str):
    """One device's copy of the net `policy` names (every device holds the same): evaluation is written for one."""
    params = policy_params(run.state.learner, policy)
    return params if run.config.num_devices == 1 else parallel.first_device(params)


def evaluate_if_due(run: Run, progress: Progress) -> None:
    """Greedy evaluation on separate envs (process 0's, while the others wait); a new best replaces RUN_DIR/best."""
    c, counters = run.config, run.counters
    if counters.env_steps < run.due.eval:
        return
    run.due.eval += c.eval_every_env_steps
    if multihost.is_lead():
        result = evaluate(
            c,
            played(run, c.eval_policy),
            episodes=c.eval_episodes,
            eps=c.eval_eps,
            value_estimates=True,
            seed=eval_seed(run),
        )
        counters.last_eval_mean = result["mean"]
        if counters.best_eval_mean is None or result["mean"] > counters.best_eval_mean:
            counters.best_eval_mean = result["mean"]
            save(run, best=True)
        log_eval(run, progress, "eval", dict(result, policy=c.eval_policy))
        if c.second_eval_eps is not None:
            sticky = c.second_eval_sticky_action_prob
            second = evaluate(
                c,
                played(run, c.second_eval_policy),
                episodes=c.eval_episodes,
                eps=c.second_eval_eps,
                sticky_action_prob=sticky,
                seed=eval_seed(run),
            )
            log_eval(run, progress, "eval2", dict(second, policy=c.second_eval_policy))
    multihost.wait_for_all(f"eval at {counters.env_steps}")


def log_eval(run: Run, progress: Progress, kind: str, result: dict) -> None:
    run.log.write(
        kind,
        run.counters.env_steps,
        **{k: v for k, v in result.items() if k != "game"},
        wall_s=time.perf_counter() - run.t_start,
    )
    progress.write(
        f"[{kind} @ {run.counters.env_steps}, {result['policy']} net, eps {result['eps']}, "
        f"sticky {result['sticky_action_prob']}] "
        f"{result['mean']:.2f} +- {result['std']:.2f} (min {result['min']:.0f}, max {result['max']:.0f})"
    )


def checkpoint_if_due(run: Run) -> None:
    if run.counters.env_steps < run.due.checkpoint:
        return
    run.due.checkpoint += run.config.checkpoint_every_env_steps
    save(run)


def newest_checkpoint(run: Run) -> str:
    kept = checkpoint.list_checkpoints(run.run_dir)
    return str(kept[-1]) if kept else "none yet"


def finish(run: Run, stop: Stop) -> dict:
    """The final checkpoint and the run's summary; a learner that went NaN raises with the last good checkpoint."""
    counters = run.counters
    stop = stop if stop == Stop.NONFINITE else guard_nonfinite(run) or stop  # went non-finite after the last check
    if stop == Stop.NONFINITE:
        run.log.close()
        raise NonFiniteError(
            f"non-finite loss or Q-values at env step {counters.env_steps}; stopped. "
            f"Last good checkpoint kept: {newest_checkpoint(run)}"
        )
    saved = save(run)
    run.log.write("end", counters.env_steps, reason=stop.value, episodes=counters.episodes)
    run.log.close()
    if not saved:
        raise CheckpointError("the final checkpoint could not be written; see the warning above")
    print(
        f"[jax-ddqn] stopped ({stop.value}) at {counters.env_steps} env steps; checkpoint in {run.run_dir}/checkpoints",
        flush=True,
    )
    return dict(
        run_dir=str(run.run_dir),
        env_steps=counters.env_steps,
        episodes=counters.episodes,
        reason=stop.value,
        last_eval_mean=counters.last_eval_mean,
        rolling100=float(np.mean(counters.recent_returns)) if counters.recent_returns else None,
    )


def save(run: Run, best: bool = False) -> bool:
    """Checkpoint now (or replace RUN_DIR/best); a failed write (full disk, say) is reported and the previous one
    kept."""
    c, counters = run.config, run.counters
    counters.wall_s = time.perf_counter() - run.t_start
    meta = dict(config=to_dict(c), n_actions=run.n_actions, counters=dataclasses.asdict(counters), **run.info)
    learner, buffer = run.state.learner, run.state.replay if c.checkpoint_buffer and not best else None
    try:
        if best:
            checkpoint.save_best(run.run_dir, counters.env_steps, learner, meta)
        else:
            checkpoint.save(run.run_dir, counters.env_steps, learner, meta, buffer)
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
