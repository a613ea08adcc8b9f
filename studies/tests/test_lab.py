"""The lab's own tests: its plans, its arithmetic (checked against numbers worked by hand), its figure
placeholders, the carry that moves a run across machines, and that the committed pages are what the committed
runs give."""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import subprocess
import sys
import time
import types

import numpy as np
import pytest

import train
from jax_ddqn import checkpoint, replay, run_lock
from jax_ddqn.config import ADDED_FIELDS, from_dict, to_dict
from jax_ddqn.learner import LearnerState
from jax_ddqn.run_dir import RESUME_CHANGES
from studies import figures, lab, pages, plans, rundata
from studies.data_efficient import report as data_efficient
from studies.overestimation import report as overestimation
from studies.sticky import report as sticky


def test_every_plan_loads_and_names_each_run_once():
    runs = plans.every_run()
    assert {run.study for run in runs.values()} == set(plans.studies())
    assert "fast-s0" in runs and runs["fast-s0-25-1"].cpu == "25/1"


def test_a_plan_with_an_unknown_field_is_refused_naming_it(tmp_path, monkeypatch):
    (tmp_path / "x").mkdir()
    (tmp_path / "x/plan.toml").write_text("total_steps = 1\neval_every = 1\n[runs.a]\nflags = []\nstep = 3\n")
    monkeypatch.setattr(plans, "LAB", tmp_path)
    plans.settings.cache_clear()
    try:
        with pytest.raises(plans.PlanError, match=r"run a has unknown fields \['step'\]"):
            plans.runs("x")
    finally:
        plans.settings.cache_clear()


def test_every_planned_run_parses_as_train_py_flags():
    """A plan's flags are train.py's: a misspelt flag fails here, not hours into a session."""
    for run in plans.every_run().values():
        if not run.ended:  # the tuning history's flags name fields of its day
            train.parse([*run.train_flags(), "--run-dir", "/tmp/x"])


def test_every_planned_run_with_committed_files_parses_to_the_config_it_ran():
    """A plan's flags rebuild the config its committed run ran (config.json), every field but the run directory,
    the progress bar and what a resume may change: a preset's defaults moving under a plan (as `python train.py`'s
    did, from `ddqn` to `fast`) would make its command run another recipe than its figures describe."""
    free = {"run_dir", "progress", *RESUME_CHANGES}
    checked = 0
    for key, run in plans.every_run().items():
        saved_file = run.archive / "config.json"
        if run.study == "pong_tuning" or not saved_file.exists():  # the tuning history's flags are of its day
            continue
        saved_fields = json.loads(saved_file.read_text())["config"]
        saved = to_dict(from_dict(saved_fields))
        parsed = to_dict(train.parse([*run.train_flags(), "--run-dir", "/tmp/x"])[0])
        added = set(ADDED_FIELDS) - set(saved_fields)  # a field the run predates: it resumes with its old value
        assert {k: v for k, v in parsed.items() if k not in free | added and saved[k] != v} == {}, key
        checked += 1
    assert checked >= 40


def test_fast_preset_is_the_config_the_study_measured():
    """Its figures come from the runs fast-s0..2, which ran the `ddqn` preset with these flags: the preset must
    be that config, or the figures beside it describe another one."""
    fast_s0 = plans.find("extensions/fast-s0")
    measured, _ = train.parse(list(fast_s0.flags))
    shipped, _ = train.parse(["--preset", "fast", "--seed", "0"])
    assert dataclasses.replace(measured, preset="fast") == shipped


def test_overestimation_rows_average_the_seeds_that_reached_each_step():
    """A seed still running must not cut the finished seeds' curves short (it did: steps were intersected)."""
    done = {"env_step": np.array([25_000, 50_000, 75_000]), "gap": np.array([1.0, 2.0, 3.0])}
    running = {"env_step": np.array([25_000]), "gap": np.array([5.0])}
    steps, at = overestimation.across_seeds([done, running], ("gap",))
    assert steps == [25_000, 50_000, 75_000]
    assert [v.tolist() for v in at["gap"]] == [[1.0, 5.0], [2.0], [3.0]]


def test_overestimation_per_run_row_averages_from_gap_from_and_names_its_span(monkeypatch):
    """Each run's single gap figure leaves out the random-play evaluations before gap_from and says which it
    averaged, so a run still running is not read as covering the whole span."""
    steps = np.array([25_000, 50_000, 75_000, 100_000])
    d = {
        "env_step": steps,
        "q_taken_mean": np.array([9.0, 1.0, 2.0, 3.0]),
        "overestimation": np.array([9.0, 0.5, 1.0, 1.5]),
        "mean": np.array([-21.0, -5.0, 18.5, 12.0]),
    }
    evals = [{"kind": "eval", "env_step": int(s), "mean": float(m)} for s, m in zip(steps, d["mean"])]
    monkeypatch.setattr(rundata, "records", lambda name: evals)
    _, _, row = overestimation.per_run_gap_rows({"dqn-s0": d}, 50_000)
    assert row == "| dqn-s0 | 3 (50k-100k) | 2.000 | +1.000 | 75k | 12.0 (100k) |"


@pytest.mark.parametrize(
    "runs, expected",
    [
        # (state, agent steps now, agent steps of the first eval >= 18 or None) per seed; 10 s per 1k agent steps
        (
            {"a": ("done", 300_000, 100_000), "b": ("done", 300_000, 225_000), "c": ("done", 300_000, 150_000)},
            "150k, 25 min",
        ),
        (
            {"a": ("done", 300_000, None), "b": ("done", 300_000, None), "c": ("partial", 50_000, None)},
            "not reached by 300k on 2 of 3 seeds",
        ),
        (
            {"a": ("done", 300_000, 150_000), "b": ("done", 300_000, None), "c": ("partial", 250_000, None)},
            "pending (1 seed(s) still running)",
        ),
        (
            {"a": ("done", 300_000, 150_000), "b": ("done", 300_000, 200_000), "c": ("partial", 100_000, None)},
            "pending (1 seed(s) still running)",
        ),
        (
            {"a": ("done", 300_000, 150_000), "b": ("done", 300_000, 200_000), "c": ("partial", 250_000, None)},
            "200k, 33 min",
        ),
    ],
)
def test_seed_median_is_final_only_once_no_running_seed_can_move_it(runs, expected, monkeypatch):
    """A preset's 'median of 3 seeds' is computed, not written in: a seed still running counts only once neither
    its best nor its worst outcome could change the median."""

    def records(name):
        _, now, hit = runs[name]
        evals = [
            {"kind": "eval", "env_step": step, "mean": 18.5 if step == hit else 0.0, "wall_s": step / 100}
            for step in range(25_000, now + 1, 25_000)
        ]
        return [*evals, {"kind": "train", "env_step": now, "wall_s": now / 100}]

    planned = {n: plans.RunPlan("s", n, (), 300_000, 25_000) for n in runs}
    monkeypatch.setattr(rundata, "records", records)
    monkeypatch.setattr(rundata, "progress", lambda name: runs[name][:2])
    monkeypatch.setattr(rundata, "find", planned.__getitem__)
    assert rundata.seed_median(list(runs), 18) == expected


def fake_run(monkeypatch, records: list[dict]) -> None:
    monkeypatch.setattr(rundata, "records", lambda name: records)
    monkeypatch.setattr(rundata, "saved_config", lambda name: {"config": {"warmup_env_steps": 0}})


def test_returns_average_training_scores_by_bucket_and_speed_after_a_step(monkeypatch):
    """The training-return averages and ms per agent step the notes quote come from `lab.py returns`, checked
    here against numbers worked by hand."""
    rs = [
        {"kind": "episode", "env_step": step, "score": score}
        for step, score in ((10, 1.0), (40, 3.0), (50, 10.0), (99, 20.0), (100, -4.0))
    ]
    rs += [
        {"kind": "train", "env_step": step, "updates": updates, "steps_per_s": sps}
        for step, updates, sps in ((20, 0, 1.0), (60, 5, 100.0), (120, 9, 200.0), (140, 12, 400.0))
    ]
    fake_run(monkeypatch, rs)
    assert rundata.training_returns("x", 50) == [(0, 2.0, 2), (50, 15.0, 2), (100, -4.0, 1)]
    text = rundata.returns_text("x", 50, after=100)
    assert "50 15.0 (2 episodes)" in " ".join(text.split()) and text.endswith("after 100): 3.3")  # 1000/300
    assert figures.render("[[returns x 50 0 100]], [[return x 50 50]], [[ms x 100]]", "t") == "2.0 to 15.0, 15.0, 3.3"


def test_figures_read_the_evaluation_at_a_step_and_refuse_a_step_it_lacks(monkeypatch):
    evals = [
        {"kind": "eval", "env_step": 75_000, "mean": 2.84, "std": 9.0, "min": -21.0, "max": 20.0, "wall_s": 600.0},
        {"kind": "eval", "env_step": 150_000, "mean": 19.4, "std": 0.94, "min": 18.0, "max": 21.0, "wall_s": 1200.0},
    ]
    fake_run(monkeypatch, evals)
    text = "[[eval r 75k]]; [[evalpm r 150k]]; [[evalmin r 75k]] beside [[evalmax r 75k]]; [[first r 18]] in "
    text += "[[firstmin r 18]] min; [[best r]]; [[first r 20]]"
    assert figures.render(text, "t") == "2.8; 19.4 +- 0.9; -21 beside 20; 150k in 20 min; 19.4 at 150k; not reached"
    with pytest.raises(
        figures.FigureError, match=r"t: \[\[eval r 100k\]\]: r has no eval at 100k .* it has: 75k, 150k"
    ):
        figures.render("[[eval r 100k]]", "t")
    with pytest.raises(figures.FigureError, match="unknown figure"):
        figures.render("[[mean r 75k]]", "t")


def test_the_lowest_evaluation_after_the_first_at_a_bar_is_read_after_it_only(monkeypatch):
    """Catches: the lowest over every evaluation (the -3.0 before the first 18), or from the first itself."""
    means = {25_000: -3.0, 50_000: 18.5, 75_000: 16.2, 100_000: 17.0, 125_000: 20.0}
    fake_run(monkeypatch, [{"kind": "eval", "env_step": s, "mean": m, "std": 0.0} for s, m in means.items()])
    assert figures.render("[[lowestafter r 18]]; [[lowestafter r 19.9]]; [[lowestafter r 21]]", "t") == (
        "16.2 at 75k; none after it; no first >= 21"
    )


def test_two_runs_are_the_same_until_their_first_episode_that_differs(monkeypatch):
    """Catches: counting equal scores alone (b's third game has a's score at another length), stopping at the
    shorter run's end without saying so, and a run with no episodes read as one that parts at once."""

    def games(*played):
        return [{"kind": "episode", "env_step": s, "score": g, "length": n} for s, g, n in played]

    trunk = [(800, -21.0, 800), (1_700, -20.0, 900)]
    runs = {
        "a": games(*trunk, (2_600, -19.0, 900), (3_400, -21.0, 800)),
        "b": games(*trunk, (2_650, -19.0, 950)),
        "c": games(*trunk),
        "d": games((800, -21.0, 801)),
        "e": [{"kind": "train", "env_step": 1_000}],
    }
    monkeypatch.setattr(rundata, "records", lambda name: runs[name])
    agreed = "the same 2 training episodes, to agent step 1,700"
    expected = {
        "a b": f"{agreed}, then apart",
        "a c": f"{agreed}, all that c played",
        "c a": f"{agreed}, all that c played",
        "a d": "apart from the first episode",
    }
    assert {pair: figures.render(f"[[sameuntil {pair}]]", "t") for pair in expected} == expected
    with pytest.raises(figures.FigureError, match="e has no training episodes"):
        figures.render("[[sameuntil a e]]", "t")


def test_lengths_pair_each_game_with_its_own_length_lowest_score_first(monkeypatch):
    games = dict(returns=[20.0, -21.0, 3.0, -21.0], lengths=[2056, 808, 2616, 757])
    fake_run(monkeypatch, [{"kind": "eval", "env_step": 100_000, "mean": -4.75, "std": 0, **games}])
    assert figures.render("[[lengths r 100k]]", "t") == "-21 (757), -21 (808), 3 (2616), 20 (2056)"
    fake_run(monkeypatch, [{"kind": "eval", "env_step": 100_000, "mean": 0.0, "std": 0, "returns": [1.0]}])
    with pytest.raises(figures.FigureError, match="records no games with their lengths"):
        figures.render("[[lengths r 100k]]", "t")


def test_games_and_games2_read_their_own_evaluation_kind(monkeypatch):
    first = {"kind": "eval", "env_step": 100_000, "mean": 0.0, "std": 0, "returns": [20.0, -21.0, 20.0]}
    fake_run(monkeypatch, [first, {**first, "kind": "eval2", "returns": [-21.0, -21.0, 5.0]}])
    assert figures.render("[[games r 100k]]; [[games2 r 100k]]", "t") == "-21, 20 x2; -21 x2, 5"


def test_sections_split_a_markdown_file_by_run(tmp_path, monkeypatch):
    (tmp_path / "s").mkdir()
    (tmp_path / "s/notes.md").write_text("# Notes\n\nintro\n\n## a-s0\n\nfirst\nsecond\n\n## b-s0\n\nthird\n")
    monkeypatch.setattr(pages, "LAB", tmp_path)
    monkeypatch.setattr(pages.figures, "render", lambda text, where: text)
    assert pages.sections("s", "notes.md") == {"a-s0": "first\nsecond", "b-s0": "third"}


def test_carry_rebuilds_a_partial_run_to_resume_from_its_newest_learner(tmp_path, live_run):
    """runs/ does not outlive a session's machine: `archive` commits a partial run's newest learner and best/
    without the replay, and `run` rebuilds the run directory from them, so the next session resumes where this
    one stopped instead of starting over (tests/test_reliability.py resumes a checkpoint without replay: the
    buffer refills from empty). A done run keeps no carry."""
    run = live_run("a-s0")
    state = LearnerState(
        params={"w": np.arange(6.0).reshape(2, 3)},
        target_params={"w": np.zeros((2, 3))},
        opt_state=(),
        update_count=np.int32(7),
        rng=np.zeros(2, np.uint32),
    )
    buffer = replay.init(16, 2, (4, 4), 2)
    saved = [checkpoint.save(run.live, s, state, {"counters": {"env_steps": s}}, buffer) for s in (500, 1_000)]
    checkpoint.save_best(run.live, 500, state, {})

    assert "partial (1,000 agent steps)" in lab.archive(run)
    carry = run.archive / lab.CARRY
    assert sorted(p.name for p in (carry / "checkpoints").iterdir()) == [saved[-1].name]
    assert not list(carry.rglob("replay.npz")) and (carry / "best/learner.msgpack").is_file()
    newest = carry / "checkpoints" / saved[-1].name
    assert checkpoint.read_meta(newest) == {**checkpoint.read_meta(saved[-1]), "has_replay": False}
    assert (newest / "learner.msgpack").read_bytes() == (saved[-1] / "learner.msgpack").read_bytes()

    shutil.rmtree(tmp_path / "runs")  # the next session's machine
    assert lab.command(run)[2:] == [*run.train_flags(), "--run-dir", "runs/studies/s/a-s0"]
    assert lab.restore_from_carry(run) and not lab.restore_from_carry(run)
    assert lab.command(run)[2:4] == ["--resume", "runs/studies/s/a-s0"]
    assert checkpoint.resolve(run.live).name == saved[-1].name and (run.live / "best/meta.json").is_file()
    assert rundata.progress("a-s0") == ("partial", 1_000)


def test_a_run_planned_without_a_carry_commits_none_and_will_not_start_over_unasked(tmp_path, monkeypatch, live_run):
    """A partial run whose plan says `no_carry` archives its config and metrics but no learner (its checkpoints
    stay in runs/), and on a machine without its live directory `run` refuses in one line instead of training
    from step 0 over the committed metrics. Catches: a carry archived whatever the plan says, or a silent restart."""
    run = live_run("big-s0", no_carry="too big")
    state = LearnerState({"w": np.ones(3)}, {"w": np.zeros(3)}, (), np.int32(7), np.zeros(2, np.uint32))
    checkpoint.save(run.live, 1_000, state, {"counters": {"env_steps": 1_000}}, replay.init(16, 2, (4, 4), 2))
    checkpoint.save_best(run.live, 500, state, {})

    assert "no carry: its checkpoints stay in runs/studies/s/big-s0 (too big)" in lab.archive(run)
    assert not (run.archive / lab.CARRY).exists() and (run.archive / "metrics.jsonl").is_file()
    assert "(no carry: only where runs/ holds its checkpoints)" in pages.status_table({run.name: run})

    shutil.rmtree(tmp_path / "runs")  # the next session's machine
    monkeypatch.setattr(lab.os, "execv", lambda *a: pytest.fail("started over from step 0"))
    with pytest.raises(SystemExit, match="partial at 1,000 agent steps, but this machine has no runs/studies/s/big-s0"):
        lab.start(run)


def test_status_lists_every_planned_run_with_the_command_that_continues_it():
    out = subprocess.run(
        [sys.executable, "studies/lab.py", "status"], capture_output=True, text=True, check=True, cwd=plans.ROOT
    ).stdout
    for name in plans.every_run():
        assert name in out
    assert "python studies/lab.py run extensions/fast-s1-25-1   (on a CPU of family/model 25/1 only)" in out


def test_protocol_reads_one_protocol_of_a_committed_protocols_result(tmp_path, monkeypatch):
    monkeypatch.setattr(figures, "ROOT", tmp_path)
    (tmp_path / "studies" / "s").mkdir(parents=True)
    one = dict(mean=-11.13, std=12.4, eps=0.05, sticky_action_prob=0.0, returns=[20.0, -21.0, 20.0])
    other = dict(mean=0.3, std=18.9, eps=0.01, sticky_action_prob=0.0, returns=[3.0])
    (tmp_path / "studies" / "s" / "p.json").write_text(json.dumps({"protocols": [other, one]}))
    assert (
        figures.render("[[protocol s/p.json 0.05 0]]; [[protocol s/p.json 0.01 0]]", "t")
        == "-11.1 +- 12.4; 0.3 +- 18.9"
    )
    assert figures.render("[[protocolgames s/p.json 0.05 0]]", "t") == "-21, 20 x2"
    with pytest.raises(figures.FigureError, match="has no protocol eps 0.05 sticky 0.25; it has: eps 0.01 sticky 0"):
        figures.render("[[protocol s/p.json 0.05 0.25]]", "t")
    with pytest.raises(figures.FigureError, match="no studies/s/q.json"):
        figures.render("[[protocol s/q.json 0.05 0]]", "t")


def test_a_shipped_agents_figures_read_its_own_files(tmp_path, monkeypatch):
    monkeypatch.setattr(figures, "ROOT", tmp_path)
    agent = tmp_path / "pretrained" / "a"
    agent.mkdir(parents=True)
    fresh = dict(mean=19.63, std=0.92, min=18.0, max=21.0, shipped_from=dict(env_steps=502_000))
    (agent / "eval.json").write_text(json.dumps(fresh))
    periodic = [dict(kind="eval", env_step=s, mean=m) for s, m in ((477_000, 8.5), (502_000, 20.2), (527_000, 19.0))]
    (agent / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in periodic))
    protocols = [
        dict(eps=0.01, sticky_action_prob=0.0, episodes=30, mean=20.03, std=0.8, min=18.0, max=21.0),
        dict(eps=0.05, sticky_action_prob=0.25, episodes=30, mean=4.53, std=4.5514, min=-7.0, max=12.0),
    ]
    (agent / "eval-protocols.json").write_text(json.dumps({"protocols": protocols}))
    assert figures.render("[[agent pretrained/a]]; [[agentbest pretrained/a]]", "t") == (
        "19.6 +- 0.9 (min 18, max 21); 20.2 at 502k"
    )
    assert figures.render("[[protocol pretrained/a/eval-protocols.json 0.05 0.25]]", "t") == "4.5 +- 4.6"
    assert figures.render("[[protocols pretrained/a/eval-protocols.json]]", "t").splitlines()[2:] == [
        "| 0.01 | p = 0.0 | 30 | 20.0 +- 0.8 | 18 | 21 |",
        "| 0.05 | p = 0.25 | 30 | 4.5 +- 4.6 | -7 | 12 |",
    ]
    with pytest.raises(figures.FigureError, match="studies/a is not a shipped agent"):
        figures.render("[[agent studies/a]]", "t")
    (agent / "metrics.jsonl").write_text(json.dumps(periodic[0]) + "\n")
    with pytest.raises(figures.FigureError, match="no one evaluation at its checkpoint's 502000 agent steps"):
        figures.render("[[agentbest pretrained/a]]", "t")


def test_a_recipe_whose_runs_play_the_average_at_the_main_protocol_gets_a_row_for_each_net(monkeypatch):
    """A run whose eval2 plays the averaged net on eval's games (same step, eps, sticky actions, seed) is two
    recipes' seed: the seeds table gives the online net's row (eval) and the average's (eval2), each with its own
    first >= 18 and median. Another second protocol (eps 0.05, another seed) keeps the one row. The page's target
    (a median of three seeds) reads each net of every recipe with three. Figures by hand."""

    def evals(kind, policy, hits, eps=0.01, seed=7):
        return [
            {"kind": kind, "policy": policy, "env_step": step, "eps": eps, "sticky_action_prob": 0.0, "seed": seed,
             "mean": 18.5 if step in hits else 0.0, "min": 0.0, "wall_s": step / 100}
            for step in (25_000, 50_000, 75_000)
        ]  # fmt: skip

    data = {
        "r-s0": evals("eval", "online", {75_000}) + evals("eval2", "averaged", {50_000}),
        "r-s1": evals("eval", "online", set()) + evals("eval2", "averaged", {25_000, 75_000}),
        "q-s0": evals("eval", "online", {50_000}) + evals("eval2", "online", set(), eps=0.05, seed=8),
        "q-s1": evals("eval", "online", {25_000}) + evals("eval2", "online", set(), eps=0.05, seed=8),
    }
    planned = {n: plans.RunPlan("s", n, (), 75_000, 25_000) for n in data}
    monkeypatch.setattr(rundata, "records", data.__getitem__)
    monkeypatch.setattr(rundata, "progress", lambda name: ("done", 75_000))
    monkeypatch.setattr(rundata, "find", planned.__getitem__)
    assert rundata.averaged_at_main_protocol("r-s0") and not rundata.averaged_at_main_protocol("q-s0")
    data["r-s2"] = evals("eval", "online", {50_000}) + evals("eval2", "averaged", {50_000})
    groups = {"r": ["r-s0", "r-s1", "r-s2"], "q": ["q-s0", "q-s1"]}  # q: two seeds, so no median of three
    assert data_efficient.target_text(groups) == "met by r: averaged net (eval2) (median 50k)"
    assert data_efficient.target_text(groups, within=40_000) == (
        "not met so far: the soonest median of 3 seeds is 50k (r: averaged net (eval2))"
    )
    table = data_efficient.seeds_table({"r": ["r-s0", "r-s1"], "q": ["q-s0", "q-s1"]}).splitlines()[2:]
    assert table == [
        "| r: online net (eval) | r-s0: 75k; r-s1: not by 75k | not reached by 75k on 1 of 2 seeds |",
        "| r: averaged net (eval2) | r-s0: 50k, then lowest 0.0 at 75k (< 15); "
        "r-s1: 25k, then lowest 0.0 at 50k (< 15) | 50k, 8 min |",
        "| q | q-s0: 50k, then lowest 0.0 at 75k (< 15); q-s1: 25k, then lowest 0.0 at 50k (< 15) | 50k, 8 min |",
    ]


def test_the_sticky_pages_bars_read_every_evaluation_under_their_protocol(monkeypatch):
    """The headline's bars come from the runs: the soonest evaluation of either kind at the bar's eps and sticky
    actions, flagged when later than its budget; else the best under that protocol; else that none ran it."""

    def e(kind, step, mean, eps, sticky_p):
        return {"kind": kind, "env_step": step, "mean": mean, "eps": eps, "sticky_action_prob": sticky_p}

    data = {
        "a": [e("eval", 100_000, 17.0, 0.01, 0.25), e("eval2", 100_000, 19.0, 0.01, 0.0)],
        "b": [e("eval", 50_000, 12.0, 0.05, 0.25), e("eval2", 600_000, 16.5, 0.01, 0.25)],
    }
    monkeypatch.setattr(rundata, "records", data.__getitem__)
    target = dict(bar=16, within=500_000, eps=0.01, sticky_action_prob=0.25)
    assert sticky.bar_text(["a", "b"], target, []) == (
        "first reached at 100k agent steps (a, eps 0.01, sticky p = 0.25)"
    )
    assert sticky.bar_text(["b"], target, []) == (
        "first reached at 600k agent steps (b, eps 0.01, sticky p = 0.25), later than 500k"
    )
    moonshot = dict(bar=18, eps=0.05, sticky_action_prob=0.25)
    assert sticky.bar_text(["a", "b"], moonshot, []) == (
        "not reached; the best at eps 0.05, sticky p = 0.25 is 12.0 (b at 50k)"
    )
    assert sticky.bar_text(["a"], moonshot, []) == "no run is evaluated at eps 0.05, sticky p = 0.25 yet"
    # a probe of a checkpoint counts under its own protocol only, at its learner's agent steps
    probed = [(e("probe", 375_000, 14.5, 0.05, 0.25), "b's online net, 30 episodes")]
    probed += [(e("probe", 375_000, 99.0, 0.01, 0.0), "b's online net, 30 episodes")]
    assert sticky.bar_text(["a"], moonshot, probed) == (
        "not reached; the best at eps 0.05, sticky p = 0.25 is 14.5 (b's online net, 30 episodes at 375k)"
    )


def test_a_sticky_probe_is_read_with_the_run_that_holds_its_checkpoint(monkeypatch, tmp_path):
    """Catches: a probe credited to the wrong run or to none; a probe without its learner's agent steps read as if
    it had them (it could sit beside the wrong point of a curve)."""
    planned = {name: plans.RunPlan("sticky", name, (), 500_000, 25_000) for name in ("x-s0", "x-s1")}
    (tmp_path / "probes").mkdir()
    monkeypatch.setattr(sticky, "HERE", tmp_path)
    row = dict(eps=0.01, sticky_action_prob=0.25, episodes=30, mean=7.5)
    probe = dict(checkpoint="studies/sticky/runs/x-s1/carry/best", env_steps=375_000, policy="online", protocols=[row])
    (tmp_path / "probes" / "x-s1-375k.json").write_text(json.dumps(probe))
    assert sticky.probes(planned) == [(dict(row, env_step=375_000), "x-s1's online net, 30 episodes")]
    elsewhere = dict(probe, checkpoint="runs/elsewhere/best")
    undated = {k: v for k, v in probe.items() if k != "env_steps"}
    for bad, error in ((elsewhere, "must lie in one planned run's directory"), (undated, "names no env_steps")):
        (tmp_path / "probes" / "x-s1-375k.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=error):
            sticky.probes(planned)


def test_every_seed_at_20_by_500k_is_measured_only_once_every_seed_ran_there(monkeypatch):
    from studies import index

    reached = {"a": 500_000, "b": 500_000, "c": 300_000}
    first_20 = {"a": 425_000, "b": float("inf"), "c": 250_000}
    monkeypatch.setattr(rundata, "progress", lambda n: ("done", reached[n]))
    monkeypatch.setattr(rundata, "first_steps_to", lambda n, bar: first_20[n])
    assert index.every_20_by_500k(["a", "b", "c"])[1:] == ("not measured: the seeds ran to 500k, 500k, 300k", None)
    reached["c"] = 500_000
    assert index.every_20_by_500k(["a", "b", "c"])[1:] == ("2 of 3 seeds", False)
    first_20["b"] = 500_000
    assert index.every_20_by_500k(["a", "b", "c"])[1:] == ("3 of 3 seeds", True)


def test_stop_sigterms_the_runs_trainer_once_its_evaluation_is_logged(tmp_path, monkeypatch):
    """`lab.py stop RUN --after-eval STEP` ends a run on the step its pages compare at: the process that holds the
    run's lock gets SIGTERM (train.py checkpoints, then exits) only after the evaluation at STEP is in metrics.jsonl.
    Catches: a stop before that evaluation (at an earlier one), a stop of a directory nothing trains in, a wait for
    a step that is not on the evaluation grid."""
    monkeypatch.setattr(plans, "LIVE", tmp_path / "runs/studies")
    run = plans.RunPlan("s", "a-s0", ("--seed", "0"), 2_000, 500)
    with pytest.raises(plans.PlanError, match="not training on this machine"):
        lab.stop(run, None)
    run.live.mkdir(parents=True)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; from jax_ddqn.run_lock import "
         "lock_run_dir; lock_run_dir(Path(sys.argv[1])); print('held', flush=True); time.sleep(60)", str(run.live)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline() == "held\n"
        assert run_lock.holder_pid(run.live) == holder.pid
        with pytest.raises(plans.PlanError, match="every 500 agent steps"):
            lab.stop(run, 750)
        metrics = run.live / "metrics.jsonl"
        metrics.write_text(json.dumps({"kind": "eval", "env_step": 500}) + "\n")
        polls = []

        def sleep(_):  # each poll: the trainer still runs; the 1,000 evaluation is written at the third
            assert holder.poll() is None
            polls.append(1)
            if len(polls) == 3:
                metrics.write_text(metrics.read_text() + json.dumps({"kind": "eval", "env_step": 1_000}) + "\n")

        monkeypatch.setattr(lab, "time", types.SimpleNamespace(sleep=sleep))
        assert "SIGTERM to PID" in lab.stop(run, 1_000)
        assert len(polls) == 3 and holder.wait(timeout=10) == -15
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    assert run_lock.holder_pid(run.live) is None  # the lock went with the process


def test_a_queue_trains_its_runs_in_turn_on_one_core_and_ends_at_one_that_stops_short(tmp_path, monkeypatch):
    """`lab.py queue --core 1 A B C D`: A is being trained by another process (a `pair`), so the queue waits for it;
    B is done, so it is passed over; C is trained pinned to core 1 and comes out done; D is trained and stops short
    (a SIGTERM), so the queue ends there and E never starts. Catches: starting a run another process holds, a run
    trained again once done, a next run started on the core of one that was stopped, a run on another core."""
    monkeypatch.setattr(plans, "LIVE", tmp_path / "runs/studies")
    monkeypatch.setattr(lab, "ROOT", tmp_path)  # the runs' logs
    monkeypatch.setattr(lab.os, "sched_getaffinity", lambda pid: {0, 1})
    queue = {name: plans.RunPlan("s", name, ("--seed", "0"), 2_000, 500) for name in ("a", "b", "c", "d", "e")}
    monkeypatch.setattr(rundata, "find", lambda name: queue[name])

    def reach(name: str, step: int, end: bool) -> None:
        queue[name].live.mkdir(parents=True, exist_ok=True)
        records = [{"kind": "train", "env_step": step}] + ([{"kind": "end", "env_step": step}] if end else [])
        (queue[name].live / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))

    reach("a", 1_000, end=False)
    reach("b", 2_000, end=True)
    polls = []

    def held_by(run_dir):  # a's trainer holds it for two polls, then ends done
        return 4321 if run_dir == queue["a"].live and len(polls) < 2 else None

    def sleep(_):
        polls.append(1)
        if len(polls) == 2:
            reach("a", 2_000, end=True)

    trained = []

    def train(cmd, **how):
        trained.append(cmd)
        name = cmd[-1].split("/")[1]
        reach(name, 2_000 if name == "c" else 1_500, end=name == "c")
        return types.SimpleNamespace(returncode=0 if name == "c" else -15)

    monkeypatch.setattr(lab.run_lock, "holder_pid", held_by)
    monkeypatch.setattr(lab, "time", types.SimpleNamespace(sleep=sleep))
    monkeypatch.setattr(lab.subprocess, "run", train)
    said = lab.run_queue(list(queue.values()), core=1)
    assert said == "s/d exited -15, partial at 1,500 agent steps: the queue ends"
    assert [cmd[-1] for cmd in trained] == ["s/c", "s/d"] and len(polls) == 2
    assert all(cmd[:6] == ["nice", "-n", "10", "taskset", "-c", "1"] for cmd in trained)
    assert sorted(p.name for p in (tmp_path / "runs").glob("*.log")) == ["c.log", "d.log"]
    with pytest.raises(plans.PlanError, match=r"core 2 is not one this process may use: \[0, 1\]"):
        lab.run_queue(list(queue.values()), core=2)


def evals_of(*means: float, every: int = 250) -> list[dict]:
    return [{"kind": "eval", "env_step": every * (k + 1), "mean": m} for k, m in enumerate(means)]


RULE = {"reached": 18, "floor": 15}


@pytest.mark.parametrize(
    "means,budget,settles_at",
    [
        ((10, 18.5, 16, 15, 19), 1_000, None),  # holds: 15 is not below the floor
        ((10, 14, 18.5, 16), 500, None),  # 14 came before the first 18: not a fall
        ((18.5, 12, 16, 17), 750, 750),  # fell at 500, kept on to the budget's evaluation
        ((18.5, 17, 16, 12, 19), 500, 1_000),  # fell at 1,000, past the budget: stopped there
        ((18.5, 12), 1_000, None),  # fell, but the budget's evaluation is not in yet
        ((18.5, 12, 16, 17), 600, 750),  # a budget off the grid: the first evaluation past it
    ],
)
def test_a_run_settles_at_its_fall_or_at_the_budget_after_it(means, budget, settles_at):
    """Worked by hand, the stability rule's stop: the first evaluation below the floor after the first >= 18, held
    on to the plan's comparison budget. Catches: a fall counted before the first 18, the floor itself counted as a
    fall, a stop before the budget's evaluation (which the paired comparisons read), a run that holds stopped."""
    at = lab.settling_eval(evals_of(*means), RULE, budget)
    assert (at and at["env_step"]) == settles_at


def test_a_queue_stops_a_run_that_fell_and_passes_over_its_arm(tmp_path, monkeypatch):
    """`lab.py queue --core 0 w-s0 w-s1 x-s0 x-s1 y-s0` in a study whose plan has a stability rule: w-s0, trained by
    another process, reached the budget after a fall while the queue waited, so the queue passes over w-s1; x-s0
    falls after its first 18 and is SIGTERMed at the budget's evaluation; x-s1, of the same arm, is passed over;
    y-s0 trains on. Catches: a fallen run left to train to its total, the queue ending at a run the rule stopped,
    the arm's next seed started, another arm's run passed over."""
    lab_dir = tmp_path / "studies"
    (lab_dir / "s").mkdir(parents=True)
    (lab_dir / "s" / "plan.toml").write_text(
        'stability = { reached = 18, floor = 15 }\ncomparisons = [{ metric = "eval_auc", budget = 750 }]\n'
    )
    monkeypatch.setattr(plans, "LAB", lab_dir)
    monkeypatch.setattr(plans, "LIVE", tmp_path / "runs/studies")
    monkeypatch.setattr(lab, "ROOT", tmp_path)
    monkeypatch.setattr(lab.os, "sched_getaffinity", lambda pid: {0, 1})
    names = ("w-s0", "w-s1", "x-s0", "x-s1", "y-s0")
    queue = {name: plans.RunPlan("s", name, ("--seed", "0"), 2_000, 250) for name in names}
    monkeypatch.setattr(rundata, "find", lambda name: queue[name])
    killed, trained, training, polls = [], [], [], []

    def write(name: str, records: list[dict]) -> None:
        queue[name].live.mkdir(parents=True, exist_ok=True)
        (queue[name].live / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))

    def holder(run_dir):  # w-s0's own trainer holds it for two polls; the fake trainer's run until its SIGTERM
        if run_dir == queue["w-s0"].live:
            return 999 if len(polls) < 2 else None
        return 4321 if training and not killed else None

    def train(cmd, **how):  # x-s0 falls at 500 and trains on until the watcher's SIGTERM; y-s0 runs to its end
        name = cmd[-1].split("/")[1]
        trained.append(name)
        if name == "y-s0":
            write(name, [*evals_of(10, 18.5, 12), {"kind": "end", "env_step": 2_000}])
            return types.SimpleNamespace(returncode=0)
        write(name, evals_of(10, 18.5, 12, 16))
        training.append(name)
        deadline = time.monotonic() + 10
        while not killed and time.monotonic() < deadline:
            time.sleep(0.01)
        return types.SimpleNamespace(returncode=-15)

    def sleep(_):  # w-s0's budget evaluation (750) comes in while the queue waits; then `stop` ends it
        polls.append(1)
        if len(polls) == 2:
            write("w-s0", evals_of(18.5, 12, 16))

    write("w-s0", evals_of(18.5, 12))
    monkeypatch.setattr(lab.run_lock, "holder_pid", holder)
    monkeypatch.setattr(lab.os, "kill", lambda pid, sig: killed.append((pid, sig)))
    monkeypatch.setattr(lab, "time", types.SimpleNamespace(sleep=sleep))
    monkeypatch.setattr(lab.subprocess, "run", train)
    said = lab.run_queue(list(queue.values()), core=0, poll_s=0.01)
    assert trained == ["x-s0", "y-s0"] and killed == [(4321, signal.SIGTERM)] and len(polls) == 2
    assert said == "the queue's 5 run(s) are done, ended, fallen or passed over"
