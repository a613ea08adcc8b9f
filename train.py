"""Train a Double DQN agent on an ALE game.

    python train.py                                # Pong, the `fast` preset (config.DEFAULT_PRESET)
    python train.py --game breakout --preset seed  # the report's settings on Breakout
    python train.py --resume runs/pong-fast-s0     # continue a run from its latest checkpoint
    python train.py --preset tiny --help           # every setting, with that preset's defaults

On P machines (one process each), the same command on each with --coordinator HOST:PORT (process 0's address)
--num-processes P --process-id I and --num-devices set to every machine's devices together.
"""

from __future__ import annotations

import argparse
import sys

import tyro

from jax_ddqn import multihost
from jax_ddqn.checkpoint import CheckpointError
from jax_ddqn.config import DEFAULT_PRESET, PRESET_NAMES, Config, ConfigError, cli_default
from jax_ddqn.envs import UnknownGameError, check_game
from jax_ddqn.loop import NonFiniteError, train
from jax_ddqn.run_dir import RunDirError, load_run_config, resume_config
from jax_ddqn.run_lock import RunDirInUseError


def parse(argv: list[str]) -> tuple[Config, bool]:
    """(config, resume?): --preset picks the defaults, every other flag overrides one field."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--resume", default=None)
    known, rest = pre.parse_known_args(argv)
    if known.resume:
        saved = load_run_config(known.resume)
        asked = [*rest, "--preset", known.preset] if known.preset else rest  # so a --preset given is checked too
        return resume_config(saved, tyro.cli(Config, args=asked, default=saved, description=__doc__)), True
    name = known.preset or DEFAULT_PRESET
    help_text = f"{__doc__}\nPresets: {', '.join(PRESET_NAMES)} (defaults below are preset '{name}')."
    config = tyro.cli(Config, args=["--preset", name, *rest], default=cli_default(name), description=help_text)
    check_game(config.game)
    return config, False


def start_processes(argv: list[str]) -> list[str]:
    """Joins this process to a run of several (`multihost.initialize`) when the flags ask; the other flags, returned,
    are the run's. First of all, so that JAX starts its backend only once every process is known."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)  # so no run flag is taken for one of these
    pre.add_argument("--coordinator", default=None)
    pre.add_argument("--num-processes", type=int, default=None)
    pre.add_argument("--process-id", type=int, default=None)
    known, rest = pre.parse_known_args(argv)
    multihost.initialize(known.coordinator, known.num_processes, known.process_id)
    return rest


def main(argv: list[str] | None = None) -> int:
    try:
        argv = start_processes(sys.argv[1:] if argv is None else argv)
        config, resume = parse(argv)
        train(config, resume=resume)
    except (ConfigError, UnknownGameError, RunDirError, RunDirInUseError, CheckpointError, NonFiniteError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
