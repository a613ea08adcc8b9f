"""A newcomer's first hour (issue 22): per-game crops, where evaluate writes, what a run prints, the machine
recorded, and the plot of a run. Fast: nothing here trains."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

import train
from jax_ddqn import checkpoint, evaluate, plot
from jax_ddqn.config import GAME_CROPS, PRESETS, ConfigError, from_dict, game_crop, preset, to_dict
from jax_ddqn.machine import FLAGS, machine_info
from jax_ddqn.run_dir import load_run_config, run_info, start_lines

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "pretrained"


def crop(c) -> tuple[int, int]:
    return c.crop_top, c.crop_bottom


# --- per-game crop -------------------------------------------------------------------------------------------


def test_default_preset_crops_pong_only():
    assert crop(preset("ddqn", game="pong")) == (34, 16)
    assert crop(preset("ddqn", game="ms_pacman")) == (0, 0)
    assert crop(preset("ddqn", game="breakout")) == (0, 0)
    assert game_crop("PongNoFrameskip-v4") == game_crop("Pong") == GAME_CROPS["pong"]


@pytest.mark.parametrize("game", ["pong", "ms_pacman"])
def test_an_explicit_crop_wins_for_every_game(game):
    assert crop(preset("ddqn", game=game, crop_top=12)) == (12, game_crop(game)[1])
    assert crop(preset("ddqn", game=game, crop_top=5, crop_bottom=7)) == (5, 7)
    assert crop(preset("ddqn", game=game, crop_top=0, crop_bottom=0)) == (0, 0)


@pytest.mark.parametrize("name", [n for n in PRESETS if "crop_top" in PRESETS[n]])
def test_presets_that_name_a_crop_keep_it_on_pong(name):
    assert crop(preset(name, game="pong")) == (PRESETS[name]["crop_top"], PRESETS[name]["crop_bottom"])


@pytest.mark.parametrize(
    "argv,expected",
    [
        ([], (34, 16)),
        (["--game", "ms_pacman"], (0, 0)),
        (["--game", "MsPacman"], (0, 0)),
        (["--game", "ms_pacman", "--crop-top", "20"], (20, 0)),
        (["--crop-top", "0"], (0, 16)),
        (["--crop-bottom", "3", "--game", "breakout"], (0, 3)),
        (["--preset", "seed", "--game", "pong"], (0, 0)),
        (["--preset", "tiny"], (0, 0)),
    ],
)
def test_cli_resolves_the_crop_like_preset(argv, expected):
    config, resume = train.parse(argv)
    assert crop(config) == expected and not resume


def test_resolved_config_is_saved_as_ints_and_round_trips():
    c = preset("ddqn", game="ms_pacman")
    saved = json.loads(json.dumps(to_dict(c)))
    assert (saved["crop_top"], saved["crop_bottom"]) == (0, 0)
    assert from_dict(saved) == c


def test_resume_keeps_an_old_run_dirs_concrete_crop(tmp_path):
    """Runs made before per-game crops saved 34/16 for every game; resuming one must keep its 34/16."""
    for game in ("pong", "ms_pacman"):
        run_dir = tmp_path / game
        run_dir.mkdir()
        old = dict(to_dict(preset("ddqn", game=game, crop_top=34, crop_bottom=16)), total_env_steps=1_000_000)
        (run_dir / "config.json").write_text(json.dumps(dict(config=old)))
        config, resume = train.parse(["--resume", str(run_dir), "--total-steps", "1200000"])
        assert resume and crop(config) == (34, 16) and config.total_env_steps == 1_200_000
        assert crop(load_run_config(run_dir)) == (34, 16)


def test_shipped_agent_config_keeps_its_crop():
    saved = json.loads((PRETRAINED / "pong" / "config.json").read_text())["config"]
    assert crop(from_dict(saved)) == (saved["crop_top"], saved["crop_bottom"]) == (34, 16)


def test_bad_crop_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"invalid crop_top=-1: must be an int >= 0"):
        preset("ddqn", crop_top=-1)
    with pytest.raises(ConfigError, match="invalid crop_bottom=170: crop_top"):
        preset("ddqn", game="ms_pacman", crop_bottom=170)


def test_help_states_the_per_game_crop_and_run_length(capsys):
    with pytest.raises(SystemExit):
        train.parse(["--help"])
    out = " ".join(capsys.readouterr().out.split())  # the help box wraps lines
    assert "the game's: pong 34/16, every other game 0/0" in out.replace("│ ", "").replace(" │", "")
    with pytest.raises(SystemExit):
        train.parse(["--preset", "seed", "--help"])
    assert "(default: 0)" in capsys.readouterr().out


def test_python_train_py_runs_the_fast_preset_and_old_runs_of_default_load_as_ddqn():
    """`fast` is what a newcomer's first command trains; run directories saved while `ddqn` was named `default`
    (pretrained/pong, the studies' runs) still load, as `ddqn`, with their own fields."""
    config, resume = train.parse([])
    assert (config.preset, resume) == ("fast", False)
    assert dataclasses.replace(config, preset="ddqn", n_step=1, eps_decay_env_steps=150_000) == preset("ddqn")
    saved = json.loads(Path("pretrained/pong/config.json").read_text())["config"]
    assert saved["preset"] == "default" and from_dict(saved).preset == "ddqn"
    with pytest.raises(ConfigError, match="preset 'default' is now named 'ddqn'; must be one of"):
        preset("default")


def test_default_run_length_and_presets_that_set_their_own():
    assert preset("ddqn").total_env_steps == 600_000 and preset("fast").total_env_steps == 600_000
    assert preset("cleanrl").total_env_steps == 10_000_000 and preset("tiny").total_env_steps == 2_000


# --- what a run prints first, and the machine it records ------------------------------------------------------


def test_start_lines_name_the_run_dir_and_the_commands():
    run_dir = Path("runs/pong-ddqn-s0")
    text = "\n".join(start_lines(preset("ddqn", game="ms_pacman", seed=3), run_dir, 9, "fresh run"))
    assert "run dir runs/pong-ddqn-s0" in text
    assert "game ms_pacman, crop rows 0 top / 0 bottom, screen 42x42, architecture a3c42, 600,000 agent steps" in text
    assert "changed from preset 'ddqn': seed=3" in text
    assert "tensorboard --logdir runs/pong-ddqn-s0/tb" in text
    assert "python -m jax_ddqn.evaluate runs/pong-ddqn-s0/best --episodes 10 --eps 0.01" in text
    assert "python train.py --resume runs/pong-ddqn-s0" in text
    # A run evaluated under another protocol prints the command that reproduces its own evaluations.
    sticky = "\n".join(start_lines(preset("ddqn", eval_eps=0.05), run_dir, 6, "fresh run"))
    assert "python -m jax_ddqn.evaluate runs/pong-ddqn-s0/best --episodes 10 --eps 0.05" in sticky


def test_run_info_records_the_machine():
    machine = run_info()["machine"]
    assert isinstance(machine["cpu_model"], str) and machine["cpu_model"].strip()
    assert isinstance(machine["logical_cores"], int) and machine["logical_cores"] >= 1
    assert set(machine["cpu_flags"]) <= set(FLAGS)
    assert machine == machine_info()


# --- where evaluate writes -----------------------------------------------------------------------------------


def tree_snapshot(root: Path) -> dict:
    return {
        str(p.relative_to(root)): (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_evaluating_the_shipped_agent_writes_nothing(capsys):
    """The real CLI path on the real agent: one random-action episode (about 900 agent steps)."""
    before = tree_snapshot(PRETRAINED)
    dirs_before = sorted(str(p) for p in PRETRAINED.rglob("*"))
    result = evaluate.main([str(PRETRAINED / "pong"), "--episodes", "1", "--eps", "1.0"])
    assert tree_snapshot(PRETRAINED) == before
    assert sorted(str(p) for p in PRETRAINED.rglob("*")) == dirs_before
    out = capsys.readouterr().out
    assert "nothing written" in out and json.loads(out.splitlines()[2])["mean"] == result["mean"]


def test_evaluating_a_run_dir_writes_eval_json_beside_its_checkpoints(tmp_path, monkeypatch):
    """Where main writes; loading and playing are stubbed (the test above does both for real)."""
    monkeypatch.setattr(
        evaluate, "load_agent", lambda path, policy=None: (preset("ddqn"), None, checkpoint.resolve(path))
    )
    monkeypatch.setattr(
        evaluate,
        "evaluate",
        lambda c, params, **kw: dict(
            game=c.game, mean=-21.0, std=0.0, min=-21.0, max=-21.0, mean_length=800.0, action_distribution={"NOOP": 1.0}
        ),
    )
    run_dir = tmp_path / "my-run"
    shutil.copytree(PRETRAINED / "pong", run_dir)  # a run directory outside pretrained/
    (ckpt,) = (run_dir / "checkpoints").iterdir()
    evaluate.main([str(run_dir), "--episodes", "1"])
    written = json.loads((run_dir / f"eval-{ckpt.name}.json").read_text())
    assert written["mean"] == -21.0 and written["checkpoint"] == str(ckpt)
    evaluate.main([str(ckpt), "--episodes", "1", "--json-out", str(tmp_path / "elsewhere" / "e.json")])
    assert json.loads((tmp_path / "elsewhere" / "e.json").read_text())["checkpoint"] == str(ckpt)
    loose = shutil.copytree(ckpt, tmp_path / "loose")  # a checkpoint directory on its own: print only
    evaluate.main([str(loose), "--episodes", "1"])
    assert sorted(p.name for p in loose.iterdir()) == sorted(p.name for p in ckpt.iterdir())


def test_default_json_out_rule(tmp_path):
    run_dir = tmp_path / "run"
    for sub in ("checkpoints/step_000000001000", "best"):
        (run_dir / sub).mkdir(parents=True)
    assert evaluate.default_json_out(run_dir / "best") is None  # not a run dir yet: no config.json, metrics.jsonl
    (run_dir / "config.json").write_text("{}")
    (run_dir / "metrics.jsonl").write_text("")
    assert evaluate.default_json_out(run_dir / "best") == (run_dir / "eval-best.json").resolve()
    assert (
        evaluate.default_json_out(run_dir / "checkpoints" / "step_000000001000")
        == (run_dir / "eval-step_000000001000.json").resolve()
    )
    loose = tmp_path / "downloaded"
    loose.mkdir()
    assert evaluate.default_json_out(loose) is None
    (shipped,) = (PRETRAINED / "pong" / "checkpoints").iterdir()
    assert evaluate.default_json_out(shipped) is None


# --- plot ----------------------------------------------------------------------------------------------------


def fake_run(path: Path, evals: list[tuple[int, float, float, float]], scores: list[float]) -> Path:
    """metrics.jsonl with the record shapes loop.py writes: episode, train (wall_s) and eval (mean, std, wall_s)."""
    path.mkdir(parents=True)
    records = [dict(kind="start", env_step=0, note="fresh run")]
    for i, score in enumerate(scores):
        records.append(dict(kind="episode", env_step=(i + 1) * 1000, score=score, length=800, episode=i + 1))
        records.append(dict(kind="train", env_step=(i + 1) * 1000, wall_s=(i + 1) * 6.0, loss=0.1))
    records += [
        dict(kind="eval", env_step=s, mean=m, std=sd, min=m - sd, max=m + sd, wall_s=w) for s, m, sd, w in evals
    ]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_plot_draws_one_or_several_runs_into_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    a = fake_run(tmp_path / "a", [(2000, -20.0, 1.0, 12.0), (4000, -5.0, 3.0, 24.0)], [-21, -20, -19, -10, -3])
    b = fake_run(tmp_path / "b", [(3000, -18.0, 2.0, 20.0)], [-21, -21, -15])
    out = plot.main([str(a), str(b), "--out", str(tmp_path / "figs" / "curve.png"), "--hlines", "18", "20"])
    assert png_size(out) == (round(plot.FIGSIZE[0] * plot.DPI), round(plot.FIGSIZE[1] * plot.DPI))
    assert png_size(plot.plot_runs([a], tmp_path / "one.png")) == png_size(out)
    # A run known only by its summary's evaluations (the study's default baseline) draws beside them.
    with_reference = plot.plot_runs([a], tmp_path / "ref.png", references=[("summary", [1000, 3000], [-20.0, 2.0])])
    assert png_size(with_reference) == png_size(out)


def test_plot_curves_and_rolling_mean():
    x = np.array([1.0, 3.0, 5.0, 7.0, 9.0])
    np.testing.assert_allclose(plot.rolling_mean(x, 2), [1, 2, 4, 6, 8])
    np.testing.assert_allclose(plot.rolling_mean(x, 100), np.cumsum(x) / np.arange(1, 6))


def test_plot_minutes_of_an_episode_come_from_the_train_clock(tmp_path):
    d = plot.curves(fake_run(tmp_path / "r", [(2500, 1.0, 0.5, 15.0)], [1, 2, 3]))
    np.testing.assert_allclose(d["episode_minutes"], [0.1, 0.2, 0.3])  # train records: 6 s per 1000 steps
    np.testing.assert_allclose(d["eval_minutes"], [0.25])  # an eval has its own wall_s


def test_plot_errors_are_clear(tmp_path, monkeypatch):
    with pytest.raises(plot.PlotError, match="no metrics.jsonl records"):
        plot.curves(tmp_path)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    with pytest.raises(plot.PlotError, match="plotting needs matplotlib"):
        plot.plot_runs([tmp_path], tmp_path / "x.png")
