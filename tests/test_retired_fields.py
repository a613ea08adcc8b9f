"""Run directories written before an option was removed still load: config.json for --resume, meta.json to evaluate."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from jax_ddqn import evaluate
from jax_ddqn import run_dir as run_dir_module
from jax_ddqn.config import ADDED_FIELDS, RETIRED_FIELDS, Config, ConfigError, from_dict, preset, to_dict

ROOT = Path(__file__).resolve().parents[1]


def test_retired_fields_are_no_config_fields():
    assert not set(RETIRED_FIELDS) & {f.name for f in dataclasses.fields(Config)}


def test_a_saved_float32_compute_dtype_loads_and_another_is_refused():
    c = preset("tiny", seed=3)
    saved = dict(to_dict(c), compute_dtype="float32")  # as every config.json before the option went
    assert from_dict(saved) == c
    with pytest.raises(ConfigError, match=r"invalid compute_dtype='bfloat16': the option was removed"):
        from_dict(dict(saved, compute_dtype="bfloat16"))


def test_an_old_run_directory_resumes_with_its_config(tmp_path):
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    saved = dict(to_dict(preset("tiny", run_dir=str(run_dir))), compute_dtype="float32")
    (run_dir / "config.json").write_text(json.dumps(dict(config=saved, git_commit=None), indent=1))
    assert run_dir_module.load_run_config(run_dir) == preset("tiny", run_dir=str(run_dir))


def test_the_shipped_agent_written_with_compute_dtype_still_loads():
    meta = json.loads(next((ROOT / "pretrained/pong/checkpoints").glob("step_*/meta.json")).read_text())
    assert meta["config"]["compute_dtype"] == "float32"  # what makes this test one about the retired field
    c, params, _ = evaluate.load_agent(ROOT / "pretrained/pong")
    assert c.game == "pong" and params


def test_a_config_saved_before_a_field_was_added_loads_with_what_it_ran():
    """A run saved before eval_seeds existed evaluated on its own seeds: it resumes doing so, while a new run (and
    a saved config that names the field) gets what it asks for."""
    assert ADDED_FIELDS == {"eval_seeds": "per_run"} and preset("tiny").eval_seeds == "shared"
    saved = {k: v for k, v in to_dict(preset("tiny", seed=3)).items() if k not in ADDED_FIELDS}
    assert from_dict(saved) == preset("tiny", seed=3, eval_seeds="per_run")
    assert from_dict(dict(saved, eval_seeds="shared")) == preset("tiny", seed=3)
