"""The study runs (#20 and #23 on Pong, #22's Breakout): which are needed, which are done, how to continue the
rest, and their pages.

    python benchmarks/study.py status              # every planned run: steps reached, and the command to go on
    nohup python benchmarks/study.py run NAME &    # start NAME, or resume it from its latest checkpoint
    python benchmarks/study.py archive             # copy every run's config.json + metrics.jsonl (+ carry) into the repo
    python benchmarks/study.py report              # docs/results/overestimation.md, extensions.md, sticky.md, breakout.md
    python benchmarks/study.py returns NAME --every 50000 --after 537000   # training-return averages, ms per step

Each run lives in runs/study/NAME and is an ordinary run directory (config.json with commit and machine,
metrics.jsonl, checkpoints with the replay buffer), so `python train.py --resume runs/study/NAME` continues it
while the directory exists. runs/ is not in git and did not survive from one session's machine to the next, so
`archive` copies each run's config.json and metrics.jsonl to docs/results/study/NAME/, which is committed; status
and report read a run from there when runs/study/NAME is gone. For a run not yet done it also keeps its carry:
the newest checkpoint and best/ without the replay buffer (a few MB), from which `run` rebuilds runs/study/NAME on
a machine that lacks it and resumes, the buffer refilling from empty (the run's notes say where that happened).
Training evaluations record, besides the score, the mean predicted Q(s_t, a_t) of the played
actions and the realised discounted return G_t of the same steps (jax_ddqn.evaluate, value_estimates), which is
what the overestimation page reads.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from jax_ddqn import checkpoint
from jax_ddqn.machine import describe, machine_info

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs/study"
ARCHIVE = ROOT / "docs/results/study"
KEPT_FILES = ("config.json", "metrics.jsonl")
CARRY = "carry"  # ARCHIVE/NAME/carry/{checkpoints/step_N, best}: a partial run's learner, no replay
RESULTS = ROOT / "docs/results"
STEPS = 300_000
EVAL_EVERY = 25_000

FAST_FLAGS = ["--n-step", "3", "--eps-decay-env-steps", "50000"]
# #23: the fast preset trained with sticky actions, evaluated at eps 0.05 with them and at eps 0.01 without.
STICKY_FLAGS = [
    *FAST_FLAGS,
    "--sticky-action-prob",
    "0.25",
    "--eval-eps",
    "0.05",
    "--second-eval-eps",
    "0.01",
    "--second-eval-sticky-action-prob",
    "0",
]
# name -> the flags that make it differ from the default preset (seed included).
PLANNED: dict[str, list[str]] = {
    **{f"dqn-s{s}": ["--target", "max", "--seed", str(s)] for s in range(3)},
    **{f"ddqn-s{s}": ["--target", "double", "--seed", str(s)] for s in range(3)},
    # Each extension alone, from the default preset (section 2 of the issue). Noisy nets explore by their noise,
    # so epsilon is 0 after the random warm-up.
    "nstep3-s0": ["--n-step", "3", "--seed", "0"],
    "dueling-s0": ["--dueling", "--seed", "0"],
    "per-s0": ["--per-alpha", "0.6", "--seed", "0"],
    "noisy-s0": ["--noisy", "--eps-start", "0", "--eps-end", "0", "--seed", "0"],
    # Preset candidates for the fastest wall-clock to 18 (the 150k-step target): n-step 3, the extension
    # ahead of the default from 125k to 210k on seed 0, with epsilon annealed over 50k agent steps instead of
    # 150k, so less of the first 150k is near-random play (epsilon is 0.74 at 50k under the default's schedule).
    **{f"fast-s{s}": [*FAST_FLAGS, "--seed", str(s)] for s in range(3)},
    # fast-s0 took 72 minutes to 150k at about 29 ms per agent step, most of it the one update per agent step. If
    # the default costs the same per step (not yet measured on this machine), a preset reaching 18 at 150k takes
    # about 0.55x the time of the default's median 275k steps, not half. This one updates every 2nd agent step
    # (half the updates, about half the cost per step) and is screened on seed 0 before any more seeds.
    "lean-s0": [*FAST_FLAGS, "--env-steps-per-update", "2", "--seed", "0"],
    # #23's sticky-action agent (pretrained/pong-sticky): the fast candidate trained and evaluated under sticky
    # actions (p = 0.25), its main evaluation at eps 0.05 (the shipping bar's protocol) and a second at eps 0.01
    # without sticky actions (the easy protocol the other runs use), so one curve shows what robustness costs.
    "sticky-s0": [*STICKY_FLAGS, "--seed", "0"],
    # sticky-s0 held 0-1.5 at eps 0.05 with sticky actions from 175k to 300k, its training returns 3-10: this one
    # keeps 100k transitions instead of 10k (Dopamine and CleanRL keep 1M), so each update averages over more of
    # the noisy game's outcomes and less of the last few minutes' play.
    "sticky-r100k-s0": [*STICKY_FLAGS, "--replay-capacity", "100000", "--seed", "0"],
    # #22's second game: the fast preset on Breakout with its per-game defaults (the full frame), to 1M agent steps
    # (TOTAL_STEPS), evaluated every 50k (RUN_EVAL_EVERY): its episodes are longer than Pong's, and 1M needs fewer
    # points. It keeps 100k transitions, not the preset's 10k: on Pong under sticky actions, the harder task we
    # have measured, the 10k buffer held at 1.4 by 300k where 100k reached 6.4 (sticky-s0 against sticky-r100k-s0),
    # and a run of 1M steps would otherwise learn from its last 1% only.
    "breakout-s0": ["--preset", "fast", "--game", "breakout", "--replay-capacity", "100000", "--seed", "0"],
    # The fast seeds again, on the CPU model that ran the default's (SAME_CPU_RERUNS below).
    **{f"fast-s{s}-25-1": [*FAST_FLAGS, "--seed", str(s)] for s in range(3)},
}
ALGORITHMS = {"dqn": "DQN (max target)", "ddqn": "Double DQN"}
DEFAULT_NOW = "ddqn-s0"  # the default preset's seed 0 at the current code: the extensions' curve to beat
EXTENSIONS = {
    "nstep3-s0": "n-step 3",
    "dueling-s0": "dueling",
    "per-s0": "prioritized (alpha 0.6)",
    "noisy-s0": "noisy nets (eps 0)",
}
CANDIDATES = {
    **{f"fast-s{s}": f"n-step 3, epsilon over 50k (seed {s})" for s in range(3)},
    "lean-s0": "n-step 3, epsilon over 50k, an update every 2nd agent step (seed 0)",
}
# The wall-clock target compares minutes on one machine. The fast seeds first ran on an AMD EPYC 23/1 and the
# default's seeds at this code (ddqn-s0..2) on a 25/1, so each fast seed runs again on a 25/1, to the agent step of
# its first evaluation >= 18 (TOTAL_STEPS): a seed replays bit for bit on these AMD EPYCs (docs/reproducibility.md),
# which the page checks evaluation by evaluation against the first run.
SAME_CPU = "25/1"  # the cpu_family_model of machine.machine_info()
SAME_CPU_RERUNS = {f"fast-s{s}-25-1": f"fast-s{s}" for s in range(3)}
MEDIAN_RERUN = "fast-s0-25-1"  # fast-s0's 150k is the median of the three seeds' agent steps to 18 (100k-225k)
# Agent steps each default seed ran on a 25/1, none reaching 18 there (ddqn-s2 then moved to a 23/49: EARLIER_LEGS).
DEFAULT_ON_SAME_CPU = {"ddqn-s0": 300_000, "ddqn-s1": 300_000, "ddqn-s2": 201_000}
# The default preset on seed 0 as the tuning study ran it (docs/results/pong-tuning.md, run tuneJ): its agent steps
# compare with these runs' (same config, evaluation every 25k); its minutes do not (another machine and commit).
BASELINE = RESULTS / "tuneJ-summary.json"
# The default's seeds 0-2 at the tuning commits: the same program as ddqn-s0..2 (docs/reproducibility.md).
TUNING_SEEDS = [RESULTS / f"{name}-summary.json" for name in ("tuneJ", "tuneJ-s1", "tuneJ-s2")]
# benchmarks/preset_ab.py: the two presets' cost per agent step, side by side in one run, on each machine measured
# (an AMD EPYC 23/49, then the 25/1 that reran fast-s0, with --out benchmarks/results/preset-ab-25-1.json).
PRESET_AB = [ROOT / "benchmarks/results/preset-ab.json", ROOT / "benchmarks/results/preset-ab-25-1.json"]
# #23's sticky-action runs (docs/results/sticky.md), each beside the same seed of the fast preset without them.
STICKY = {"sticky-s0": "fast-s0", "sticky-r100k-s0": "fast-s0"}
# Runs that go on past the study's STEPS: #23's bar is a first evaluation >= 18 under sticky actions at eps 0.05,
# which neither sticky run reached by 300k (their best: 1.4 and 6.4).
TOTAL_STEPS = {
    "sticky-s0": 600_000,
    "sticky-r100k-s0": 600_000,
    "breakout-s0": 1_000_000,
    # to each fast seed's first evaluation >= 18 (fast-s0, s1, s2: 150k, 225k, 100k)
    "fast-s0-25-1": 150_000,
    "fast-s1-25-1": 225_000,
    "fast-s2-25-1": 100_000,
}
RUN_EVAL_EVERY = {"breakout-s0": 50_000}
# What a run's metrics cannot say about how it ran: stops, resumes, pauses and what shared the machine.
RUN_NOTES = {
    "nstep3-s0": "its first 110k agent steps ran beside tests and helpers and stopped by SIGTERM at the end of one "
    "session; the next resumed it from that checkpoint with the replay restored (code of d7ce474). A "
    "resumed run's evaluations count from the resume step, so its later ones fall at 135k, 160k, ... "
    "instead of 125k, 150k. There it ran about 35 minutes beside a full test-suite run, 27 beside a CI "
    "run and about 30 more beside single test files, and was paused (SIGSTOP) from 14:52 to 15:14 "
    "and from 15:15 to 15:33 UTC on 2026-12-17 while a benchmark needed the machine: its minutes "
    "include those 40 paused minutes. It stopped "
    "by SIGTERM at 236k. The third session resumed it at 16:35 UTC (commit 7a72f46, whose evaluations "
    "are on a fresh run's grid again: 250k, 275k, 300k). Until 16:58 a stray second copy of it ran "
    "beside it (an earlier resume whose wrapper was stopped but whose train.py was not) and, from "
    "16:43, update timings too. That copy had its own handle on the old metrics file, so none of its "
    "records are in metrics.jsonl, but its evaluation at 261k (18.8) wrote best/, which is not "
    "committed.",
    "fast-s0": "started 2026-12-17 17:22 UTC at commit 9c497bb, alone on the machine (short single test files "
    "and page builds aside) at about 32-39 agent steps/s; stopped by SIGTERM at 161k at 18:40 UTC to "
    "leave the CPU to the final CI; resumed at 19:04 UTC (commit b9bc122, the same learner) and "
    "stopped by SIGTERM again at 182k at 19:14; resumed 2026-12-17 19:39 UTC (commit 920d725, the "
    "same learner), alone on the machine (a two-file test run aside for about 3 minutes), done at 300k "
    "at 20:44.",
    "fast-s1": "started 2026-12-17 22:14 UTC at commit 5e44069 and stopped by SIGTERM at 47k at 22:29 (the "
    "session's end); resumed 2026-12-17 22:59 UTC at commit 8647d99 (the same learner; its config.json "
    "records the resume's commit), alone on the machine (page edits aside), done at 300k at 00:52 UTC. "
    "Its minutes include both legs' training, not the 30 minutes between them.",
    "fast-s2": "started 2026-12-18 00:53 UTC at commit 3a1dc68 (the learner of a984412 and after), alone on "
    "the machine (page edits and one single-test run aside); stopped by SIGTERM at 79k at 01:22 UTC (the "
    "session's end), checkpoint and replay kept; resumed 2026-12-18 02:09 UTC at commit 4dad619 (the "
    "same learner), alone on the machine (page edits and a 12-second test run aside), done at 300k at "
    "04:00 UTC. Its minutes include both legs' training, not the 47 minutes between them.",
    "sticky-s0": "a first start (2026-12-18 04:14 UTC, commit b30f61e) reached 86k and was lost with its machine "
    "(runs/ did not survive to the next session; it had scored -20.4, -17.6 and -12.6 at eps 0.05 "
    "with sticky actions at 25k, 50k and 75k). Started again from scratch 2026-12-18 08:28 UTC at "
    "commit 0e0fe08 (the same learner), alone on the machine (page edits and a few "
    "single-test runs of seconds aside), done at 300k (its total then) at 09:25 UTC. Its "
    "evaluations to 75k repeat the lost start's to the decimal, on another CPU (AMD EPYC 25/1 here, "
    "23/1 there). Its carry (the 300k learner, no replay) is committed, to go on to 600k.",
    "sticky-r100k-s0": "started 2026-12-18 09:26 UTC at commit bac4db6 on the AMD EPYC 25/1 that ran sticky-s0, "
    "alone on the machine (page builds and two single-test runs of seconds aside), to 300k "
    "at 10:27 UTC (its total then); resumed 10:40 UTC at commit f71ffa1 (the same learner) with "
    "the replay restored, alone on the machine, and stopped by SIGTERM at 413k at 11:07 UTC (the "
    "session's end). Resumed 11:35 UTC at commit ee22833 (the same learner) with the replay "
    "restored, alone on the machine (page edits and a 5-second Breakout frame check aside), "
    "and stopped by SIGTERM at 512k at 12:04 UTC, after its 500k evaluation, to give the "
    "machine to breakout-s0. That leg ran at 14.9 ms per agent step against 10.6 before, on "
    "the same CPU model. Its carry (the 512k learner and best/, no replay) is committed.",
    "breakout-s0": "started 2026-12-18 12:04 UTC at commit b90a1b5 on an AMD EPYC 25/1, alone on the machine "
    "(page edits aside), and stopped by SIGTERM at 537k at 13:45 UTC (the session's end), after its "
    "500k evaluation; resumed 13:56 UTC at commit 7aa35c6 (the same learner) with the replay "
    "restored, alone on the machine, and stopped by SIGTERM at 632k at 14:11 UTC, after its 600k "
    "evaluation; resumed 2026-12-18 14:22 UTC at commit 5647280 with the replay restored, alone on "
    "the machine (page edits and one `ball_contrast.py` measurement of seconds aside), and done at "
    "1M at 15:23 UTC, at 9.7 ms per agent step on that leg (`study.py returns breakout-s0 --after "
    "632000`).",
    "ddqn-s0": "started 2026-12-18 15:23 UTC at commit 0286cf0 on an AMD EPYC 25/1, alone on the machine (page "
    "edits and a 16-second test run aside), and done at 300k at 16:16 UTC, at 10.0 ms per agent step "
    "(`study.py returns ddqn-s0 --after 10000`).",
    "ddqn-s1": "started 2026-12-18 17:35 UTC at commit a151748 on an AMD EPYC 25/1, alone on the machine but for "
    "a 3-minute run of two test files (test_seeds, test_reliability) at 17:38 and page edits, and done "
    "at 300k at 18:32 UTC, at 10.6 ms per agent step (`study.py returns ddqn-s1 --after 10000`).",
    "ddqn-s2": "started 2026-12-18 19:18 UTC at commit e876c2c on an AMD EPYC 25/1, alone on the machine (page "
    "edits aside), and stopped by SIGTERM at 151k at 19:42 UTC, after its 150k evaluation, to leave the "
    "CPU to a CI run; 8.9 ms per agent step on that leg. Its carry (the "
    "151k learner and best/, no replay) was committed. Resumed 19:51 UTC at commit b9ec5c7 (the same "
    "learner) with the replay restored, alone on the machine, and stopped by SIGTERM at 201k at 20:00 "
    "UTC, after its 200k evaluation, for the session's end, at 9.7 ms per agent step on that leg (`study.py "
    "returns ddqn-s2 --after 151000`). Resumed 2026-12-18 20:48 UTC at commit 4b028e0 on an AMD "
    "EPYC 23/49 (Zen 2), rebuilt from its carry (that machine had lost runs/): the carry holds no "
    "replay, so the run refilled its 10k-transition buffer from empty, acting at its epsilon of 0.01 "
    "and making no updates for 10k agent steps (201k to 211k), which an unbroken run would not have "
    "done. From 20:57 to 21:08 UTC two 20k-step probe runs (docs/reproducibility.md) shared the CPU. "
    "Done at 300k at 21:13 UTC, at 14.7 ms per agent step on that leg (`study.py returns ddqn-s2 "
    "--after 211000`).",
    "dqn-s0": "started 2026-12-18 16:16 UTC at commit 2bd98e4 (with uncommitted edits to study.py's page code "
    "only) on an AMD EPYC 25/1, alone on the machine (page edits aside), and stopped by SIGTERM at 201k "
    "at 16:45 UTC, after its 200k evaluation, for the session's end; 8.8 ms per agent step (`study.py "
    "returns dqn-s0 --after 10000`). Resumed 2026-12-18 17:19 UTC at commit 8853c49 (the same "
    "learner) with the replay restored, alone on the machine (about 2 minutes of single test runs "
    "aside), and done at 300k at 17:37 UTC, at 10.1 ms per agent step on that leg (`study.py returns "
    "dqn-s0 --after 201000`). Before that leg, three resumes started by mistake trained in the same "
    "run directory at once for up to 5 minutes (nothing then stopped a second process there; "
    "jax_ddqn/run_lock.py does now). They were killed before any evaluation, and the directory was "
    "rolled back to the 201k checkpoint (metrics cut back to it, their 204k checkpoint removed; the "
    "201k checkpoint and best/ were untouched). The TensorBoard events of the first leg went with "
    "theirs; metrics.jsonl, which the pages read, kept every record.",
    "dqn-s2": "started 2026-12-18 21:13 UTC at commit 4b028e0 on an AMD EPYC 23/49 (Zen 2), and done at 300k at "
    "22:21 UTC, at 12.2 ms per agent step over the run (`study.py returns dqn-s2 --after 10000`). Not "
    "alone: a 2-minute smoke test of preset_ab.py (21:18-21:20 UTC) and a fresh-clone CI run (21:51-22:07 "
    "UTC, 198 tests) shared the CPU, so its minutes are an upper bound.",
    "dqn-s1": "started 2026-12-18 18:32 UTC at commit 73658e7 on an AMD EPYC 25/1, alone on the machine (page "
    "edits aside), and done at 300k at 19:18 UTC, at 8.6 ms per agent step (`study.py returns dqn-s1 "
    "--after 10000`).",
    "dueling-s0": "started 2026-12-19 00:58 UTC at commit f434d63 on an AMD EPYC 23/49 (Zen 2), chained after "
    "per-s0, alone on the machine (page builds and one 11-second test run aside); stopped by SIGTERM at "
    "151k at 01:42 UTC to leave the CPU to a CI run; resumed at 01:55 UTC (commit d277417, the same "
    "learner) with its replay restored, alone on the machine, and stopped by SIGTERM again at 189k at "
    "02:09 UTC (the session's end), its checkpoint kept (and its learner in the carry). Its minutes "
    "include both legs' training, not the 13 minutes between them. A session discarded an earlier "
    "start at 52k. A third leg (resumed 02:26 UTC at commit 6332474 on the same 23/49, its replay "
    "restored) reached about 225k and was lost with its machine before anything of it was committed, "
    "so no page holds it. Resumed 2026-12-19 07:54 UTC at commit e1d12b8 on an AMD EPYC 26/2 (Zen 5, "
    "AVX-512), rebuilt from its 189k carry: the carry holds no replay, so the run refilled its "
    "10k-transition buffer from empty, acting at its epsilon of 0.01 and making no updates for 10k "
    "agent steps (189k to 199k), which an unbroken run would not have done. Alone on the machine "
    "(page reads aside), done at 300k at 08:08 UTC, at 8.3 ms per agent step on that leg (`study.py "
    "returns dueling-s0 --after 199000`) against 18.8 on the 23/49. So its minutes add up legs on two "
    "CPU models (not the lost leg's) and compare with no other row's; config.json records the last "
    "leg's machine and commit.",
    "noisy-s0": "a first start (2026-12-19 08:08 UTC, commit e1d12b8, on an AMD EPYC 26/2, Zen 5) reached about "
    "25k and was lost with its machine; its partial archive (22,888 agent steps, committed in 8d08f47) "
    "was replaced by this run's. Its episodes part from this run's at the ninth (agent step 12.7k, "
    "just after learning starts at 10k): another CPU, another sample. Started again from scratch "
    "2026-12-21 03:11 UTC at commit 8d08f47 on an AMD EPYC 25/1 (Zen 3), the CPU model of ddqn-s0, "
    "alone on the machine but for a 21-second test file (03:14 UTC), page builds and a fresh-clone CI "
    "run (03:44-04:02 UTC, 198 tests), which slowed it from about 6.5 to 18 minutes per 25k agent "
    "steps around 150k, so its minutes are an upper bound. Done at 300k at 04:44 UTC, at 15.1 ms per "
    "agent step from 160k on, alone (`study.py returns noisy-s0 --after 160000`).",
    "fast-s0-25-1": "started 2026-12-21 04:44 UTC at commit 3b7c798 (the learner of fast-s0's commits) on the "
    "AMD EPYC 25/1 VM that ran noisy-s0 just before, chained after it; alone on the machine but for "
    "an archive and two page builds (about 04:45 and 04:52 UTC; the second slowed its 30k-35k window "
    "from about 55 to 26 agent steps/s) and commits; done at 150k (its total: fast-s0's first "
    "evaluation >= 18) at 05:30 UTC, in 45.1 minutes, evaluations included. Then `python "
    "benchmarks/preset_ab.py --steps 10000 --rounds 2 --out benchmarks/results/preset-ab-25-1.json` "
    "ran on the same VM, alone (05:30-05:45 UTC).",
    "per-s0": "started 2026-12-18 23:21 UTC at commit f434d63 on an AMD EPYC 23/49 (Zen 2), alone on the machine "
    "(a 20-second `duplicates` scan and page reads aside), and done at 300k at 00:58 UTC on 2026-12-19. "
    "An earlier start the session before was killed at 10k, before its first checkpoint, and removed.",
    "lean-s0": "started 2026-12-17 21:02 UTC at commit c62430a (its study.py entry was committed just after, in "
    "bb065e7), alone on the machine from start to end (300k at 22:13).",
}
# Runs whose legs ran on more than one CPU model: config.json records only the last, so the tables name the others.
EARLIER_LEGS = {
    "ddqn-s2": "to 201k: AMD EPYC (family/model 25/1), commits e876c2c, b9ec5c7",
    "dueling-s0": "to 189k: AMD EPYC (family/model 23/49), commits f434d63, d277417",
}
BARS = (18, 20)
# What the finished runs say so far, read off their evaluations (one seed each: a lead, not a verdict).
FINDINGS = {
    "nstep3-s0": "n-step 3 was ahead of the default from 135k to 185k (5.2, 1.0, 12.3 against the default's -12.3 "
    "at 150k and 4.8 at 175k), but reached 18 later (275k against 225k), swung on the way (-4.2 at "
    "235k, games of both 21 and -21) and ended at 13.2 at 300k (the default: 16.5).",
    "fast-s0": "epsilon over 50k with n-step 3 left the random-play phase early: 2.8 at 75k, 5.5 at 100k, 13.9 "
    "at 125k and 19.4 +- 0.9 at 150k, its first evaluation >= 18, where the default's seed 0 was at "
    "-15.2, -14.7, -14.0 and -12.3. From there it held 18.5-19.1 at every evaluation to 300k but one: "
    "-12.2 at 250k (eight games of -21 or -15, two of 20), so it never reached 20 (the default's seed 0: "
    "19.7 at 275k). Seed 0 meets the 150k-step target and misses the 300k one for 20; both targets are "
    "medians of 3 seeds.",
    "fast-s1": "slower than seed 0: 4.2 at 75k, 8.1 at 100k, 12.1 at 125k, 13.1 at 150k (misses the 150k-step "
    "target on this seed), 9.0 +- 10.2 at 175k (games of 20 and 21 beside -9), 16.8 at 200k, then its "
    "first evaluation >= 18 at 225k (18.6) and 18.0-18.9 at every evaluation to 300k, never 20. The "
    "default's seed 1 (tuneJ-s1) was at -5.4 at 150k and first reached 18 at 300k (19.5). Two seeds: "
    "150k and 225k to 18, so the median of 3 is fast-s2's figure clamped to [150k, 225k]; neither "
    "seed reached 20 by 300k, so that target is missed whatever seed 2 does.",
    "fast-s2": "the fastest seed to 18 and the least steady: -1.7 at 75k, then 18.1 +- 3.6 at 100k (its first "
    "evaluation >= 18, in 43 minutes; the default's seed 2, tuneJ-s2, was at -17.9 there and first "
    "reached 18 at 275k), then 17.1, 13.7, 11.0, 19.5 at 200k, 2.1 at 225k (games of -19 beside 21), "
    "17.4, 11.4 and 19.0 at 300k, never 20. Three seeds reached 18 at 100k, 150k and 225k: a median of "
    "150k in 72 minutes, which meets the 150k-step target; none reached 20 by 300k, which misses that "
    "target. Whether those 72 minutes (on an AMD EPYC 23/1) are half the default's on the same machine is "
    "not measured: the default's seeds at this code (ddqn-s0..2) ran on a 25/1. The estimate below "
    "the candidates' table (the two presets' cost per agent step measured side by side, times their "
    "agent steps to 18) puts them at most 0.46 of the default's (0.44-0.50 round by round).",
    "sticky-s0": "under its own protocol (eps 0.05, sticky actions) it rose from -20.4 at 25k to 1.4 at 150k and "
    "then held between -1.8 and 1.4 to 300k (1.3 +- 5.6 there, best game 12); its training episodes "
    "(sticky, eps 0.01) averaged 4 to 10 per 25k from 175k on. Under the easy protocol (eps 0.01, no "
    "sticky actions) the same learner reached 13.8 at 100k and first 18.4 at 200k (fast-s0, trained "
    "without sticky actions: 150k), then swung to 4.0 +- 16.9 at 300k (games of -21 beside 19). "
    "Training with sticky actions did not make it hold up under them by 300k: the bar of 18 at eps "
    "0.05 with sticky actions is 17 points away, and the curve was flat for its last 125k.",
    "sticky-r100k-s0": "the 100k replay learned more slowly at first and then kept rising: under its own "
    "protocol -7.6 at 75k (sticky-s0: -12.6), -1.6 at 150k (1.4), -7.0 at 200k (-1.8), then "
    "-0.6, -0.7, 6.4 at 275k (its best; sticky-s0: -1.5) and 3.9 +- 4.3 at 300k (1.3). Its "
    "training episodes averaged -4.9 per 25k at 200k, 0.5 at 225k and 6.9 at 275k, still "
    "climbing where sticky-s0's had levelled at 4-10. Under the easy protocol it first came "
    "near 18 at 275k (17.9) and never reached it by 300k (sticky-s0: 200k). A lead on one seed: "
    "the bigger replay is the one of the two to take on towards 600k. Resumed past 300k: 6.2 "
    "at 325k, 4.0, 9.3 at 375k (its best) and 1.8 at 400k; then 5.4, 6.8, 1.6 and 4.1 +- 5.8 "
    "at 500k. Its training episodes (sticky, eps 0.01) averaged 9.4 to 10.0 per 25k from 375k "
    "to 500k: the climb had stopped. Under the easy protocol it held 14.0 to 19.5 from 425k. "
    "Stopped at 512k, 14 points short of the bar of 18 with neither curve rising, so more "
    "steps of this run alone are not a plan to reach it soon (for scale, Dopamine's Rainbow "
    "needs about 4.5M agent steps for 18 in training returns under sticky actions).",
    "breakout-s0": "it learned fast and then stopped climbing, and ended at 1M about half-way to the target of "
    "30: 10.8 at 50k (random play: about 1.7), 17.2 at 100k, then between 8.6 and 17.0 at every "
    "evaluation to 950k, and 17.2 +- 4.5 at 1M, which ties 100k's as its best (best single games: "
    "30). Its training episodes (eps 0.01 after 50k, a lost life a terminal) averaged 15.6 per 100k "
    "from 100k to 200k, 11.5 to 14.9 per 100k from 200k to 800k, and 15.3 and 16.1 in the last two "
    "(`study.py returns breakout-s0 --every 100000`): flat from 100k, perhaps rising a little at the "
    "end. What may limit it, measured in part: at 42x42 over the full frame one input pixel covers "
    "about 4x5 native pixels, more than Breakout's 2x4 ball, and the ball keeps 42% of its native "
    "contrast (46 of 110 grey levels; 64x64 keeps 76%, 84x84 96%: `python "
    "benchmarks/ball_contrast.py --sizes 42 64 84`). Whether that is what stops the learning is not "
    "tested; the next run to try is Breakout at 84x84 (or 64x64) as its per-game screen default, "
    "which costs more per update (not measured).",
    # The overestimation page's summary (not a run): what the DQN and Double DQN runs say so far.
    "overestimation": "three seeds each, to 300k. Every seed of both predicted more than it realised at every "
    "evaluation (the gap's min over seeds was above 0 throughout), and DQN's mean predicted Q "
    "was above Double DQN's at every one (1.93 against 1.26 at 300k). At 25k, still at random "
    "play, the gaps were alike (+2.18 and +2.13); from 50k on DQN's mean gap was the larger at "
    "every evaluation, 1.1 to 3.1 times Double DQN's, and every DQN seed's gap was above every "
    "Double DQN seed's at 6 of the 9 evaluations from 100k to 300k (not at 175k, 250k and 275k, where "
    "the ranges overlap). Each run whole, its mean gap over 50k-300k: DQN +1.44, +1.75 and "
    "+1.60, Double DQN +0.91, +0.99 and +1.03, every DQN seed above every Double DQN seed (with "
    "three seeds each, a one-sided permutation test gives p = 1/20 = 0.05, the least three "
    "seeds each can give). That is the overestimation van Hasselt et al. report, and Double "
    "DQN's smaller one, measured on Pong. It did not buy a better score by 300k: all three DQN "
    "seeds reached a first evaluation >= 18 (250k, 175k and 250k) and no Double DQN seed did "
    "(17.7, 13.3 and 17.0 at 300k, their best). But DQN's evaluations fell back (20.0, 6.4 and "
    "5.0 at 300k; dqn-s2: 19.0 at 250k, 4.0 at 275k), while Double DQN's were at their best at "
    "300k, a mean of 16.0 against DQN's 10.5 there: which scores better over a longer run these "
    "three seeds do not settle.",
    "per-s0": "prioritized replay (alpha 0.6, beta 0.4 to 1) was behind the default's seed 0 (ddqn-s0, the current "
    "code) until 175k (-14.9 at 100k against -5.8, -5.6 at 175k against -3.1), then reached a first "
    "evaluation >= 18 at 225k (18.2 +- 1.7), as the tuning run's seed 0 did and where ddqn-s0 was at "
    "-4.6 (it was still short at 300k, 17.7). After that 17.0, 15.2 (one game of -14) and 17.0 at 300k, "
    "never 20. Within the default's six seeds' spread to 18 (225k, 275k, 300k, 3 not by 300k): one seed "
    "does not say that prioritized replay helps here. Its cost per update is 1.03x the default's "
    "(docs/extensions-cost.md); the 19.2 ms per agent step of this run and the default's on other runs "
    "do not compare, as the same CPU model has run the default at 12 to 19 ms.",
    "dueling-s0": "the dueling head was behind the default's seed 0 at the current code (ddqn-s0) to 125k (-16.1 "
    "at 100k against -5.8, -14.5 at 125k against -12.1), then ahead from 150k: 8.5 and 14.7 at 150k "
    "and 175k against -5.8 and -3.1, 4.3 at 200k (just after the resume that refilled its replay "
    "with no updates, its run note) and a first evaluation >= 18 at 225k (18.7 +- 2.8), where "
    "ddqn-s0 was at -4.6 and which ddqn-s0 did not reach by 300k. The tuning run's seed 0 (tuneJ) and "
    "per-s0 also first reached 18 at 225k. After that 17.2, 19.7 +- 0.5 at 275k (tuneJ: 19.7 there "
    "too) and 16.1 at 300k (one game of 2), never 20. Within the default's six seeds' spread to 18 "
    "(225k, 275k, 300k, 3 not by 300k): one seed does not say that the dueling head helps here. Its "
    "cost per update at 42x42 is 1.00x the default's (docs/extensions-cost.md).",
    "noisy-s0": "noisy nets (factorised, sigma0 0.5; epsilon 0 after the random warm-up, the noise its only "
    "exploration) were ahead of the default's seed 0 at the current code on the same CPU model "
    "(ddqn-s0) at 10 of the 12 evaluations: -14.5 at 50k against -19.6, 5.7 at 150k against -5.8, "
    "16.3 +- 3.0 at 225k (its best) against -4.6; behind at 100k (-14.5 against -5.8) and at 300k, "
    "where it fell to 8.7 +- 10.5 (games of -13 and -9 beside 19) and ddqn-s0 reached 17.7. It never "
    "reached 18 by 300k, the one extension that did not (dueling-s0 and per-s0 at 225k, nstep3-s0 at "
    "275k; ddqn-s0 did not either). Its training episodes averaged 14.7 to 16.9 per 25k from 200k on "
    "(`study.py returns noisy-s0`). It cost 15.1 ms per agent step from 160k on, alone (the table's "
    "16.0 counts the CI run's minutes), against ddqn-s0's 9.9 on the same CPU model (1.5x), where its "
    "update alone measured 1.05x the default's (docs/extensions-cost.md): "
    "the rest, not broken down, is elsewhere (fresh noise at every acting step is one candidate). One "
    "seed, the slowest per step and short of 18: no case for it here.",
    "fast-s0-25-1": "the median seed replayed bit for bit on the default's CPU model: its 83 episodes, 6 "
    "evaluations and every learner record both runs logged to 150k equal fast-s0's on the 23/1 "
    "(19.4 +- 0.9 at 150k), so `fast`'s agent steps to 18 hold on both. Its 45.1 minutes there are "
    "0.85 of the 52.7 that the default's seeds on 25/1 VMs spent at the least without reaching 18: "
    "not shown to be half. VMs of one model differ, though: over its run it went at about 18 ms per "
    "agent step, where side by side on the same VM (preset-ab-25-1.json) the first 10k learning "
    "steps cost `fast` 12.5 ms and `default` 14.2 (0.88x; 0.71-1.11x round by round), and ddqn-s0 "
    "averaged 9.9 over its run on another VM. Seeds 1 and 2 were not rerun (the session's time).",
    "lean-s0": "half the updates ran at about twice fast-s0's agent steps per second, but needed twice the agent "
    "steps: its first evaluation >= 18 came at 300k (18.7), in about as many minutes as fast-s0's at "
    "150k. On the way its evaluations were bimodal (-4.9 +- 18.4 at 75k, -0.2 +- 17.4 at 175k, -4.1 at "
    "200k: games of 20 beside games of -21) while its training episodes at the same steps scored 7-21. "
    "A lead, not a verdict: a fixed snapshot of a near-greedy policy on the deterministic game (no "
    "sticky actions) can repeat one losing rally every point. No wall-clock gain on seed 0, so no more "
    "seeds.",
}


def total_steps(name: str) -> int:
    return TOTAL_STEPS.get(name, STEPS)


def flags(name: str) -> list[str]:
    """train.py's flags for `name`, from the default preset."""
    return [
        *PLANNED[name],
        "--total-steps",
        str(total_steps(name)),
        "--eval-every",
        str(RUN_EVAL_EVERY.get(name, EVAL_EVERY)),
        "--no-progress",
    ]


def command(name: str) -> list[str]:
    """The train.py command that starts `name`, or resumes it (to its total steps) when it has a checkpoint."""
    run_dir = RUNS / name
    if (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir()):
        return [
            sys.executable,
            "train.py",
            "--resume",
            str(run_dir.relative_to(ROOT)),
            "--total-steps",
            str(total_steps(name)),
            "--no-progress",
        ]
    return [sys.executable, "train.py", *flags(name), "--run-dir", str(run_dir.relative_to(ROOT))]


def run_files(name: str) -> Path:
    """The run's own directory while it exists, else its committed copy."""
    return RUNS / name if (RUNS / name / "metrics.jsonl").exists() else ARCHIVE / name


def records(name: str) -> list[dict]:
    path = run_files(name) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def evaluations(name: str) -> list[dict]:
    return [r for r in records(name) if r["kind"] == "eval"]


def progress(name: str) -> tuple[str, int]:
    """(done | partial | not started, agent steps reached)."""
    rs = records(name)
    if not rs:
        return "not started", 0
    if any(r["kind"] == "end" and r["env_step"] >= total_steps(name) for r in rs):
        return "done", total_steps(name)
    return "partial", max(r["env_step"] for r in rs)


def status(where: dict[str, tuple[str, int]]) -> str:
    """The table `status` prints, from each planned run's `progress`."""
    lines = [f"{'run':<16} {'state':<12} {'agent steps':>11}  command to continue"]
    for name, (state, steps) in where.items():
        if state == "done":
            cmd = ""
        elif name in SAME_CPU_RERUNS:  # `run` checks the CPU model, which a bare train.py command would not
            cmd = f"python benchmarks/study.py run {name}   (on an AMD EPYC {SAME_CPU} only)"
        elif rebuildable(name):
            cmd = f"python benchmarks/study.py run {name}   (rebuilds runs/study/{name} from its carry, then resumes)"
        else:
            cmd = " ".join(["python", *command(name)[1:]])
        lines.append(f"{name:<16} {state:<12} {steps:>11,}  {cmd}")
    return "\n".join(lines)


def eval_table(name: str) -> dict[str, np.ndarray]:
    evals = [r for r in records(name) if r["kind"] == "eval" and "q_taken_mean" in r]
    return {
        key: np.array([e[key] for e in evals], float)
        for key in ("env_step", "mean", "q_taken_mean", "return_mean", "overestimation", "wall_s")
    }


def saved_config(name: str) -> dict:
    """The run's config.json: its config, commit and machine."""
    return json.loads((run_files(name) / "config.json").read_text())


def seeds_machines(names: list[str]) -> str:
    """The CPU model(s) the started runs of `names` ran on, for a line that says whether their minutes compare."""
    machines = sorted(
        {describe(saved_config(name).get("machine", {})) for name in names if progress(name)[0] != "not started"}
    )
    return " and ".join(machines) or "no machine yet"


def run_machine(name: str) -> str:
    """The machine and commit of the run's last leg (its config.json), after any earlier legs on another CPU."""
    info = saved_config(name)
    last = f"{describe(info.get('machine', {}))}, commit {(info.get('git_commit') or '?')[:7]}"
    return f"{EARLIER_LEGS[name]}; then {last}" if name in EARLIER_LEGS else last


def archive() -> None:
    """Copy each started run's small files into the repo (the curve and table inputs) and, while it is not done,
    its carry (the newest learner and best/, no replay)."""
    for name in PLANNED:
        if not (RUNS / name / "metrics.jsonl").exists():
            continue
        (ARCHIVE / name).mkdir(parents=True, exist_ok=True)
        for file in KEPT_FILES:
            shutil.copyfile(RUNS / name / file, ARCHIVE / name / file)
        state, steps = progress(name)
        carry = ARCHIVE / name / CARRY
        shutil.rmtree(carry, ignore_errors=True)
        newest = checkpoint.list_checkpoints(RUNS / name)[-1:]
        if state != "done" and newest:
            checkpoint.save_learner_copy(newest[0], carry / "checkpoints")
            if (RUNS / name / checkpoint.BEST / "meta.json").is_file():
                shutil.copytree(RUNS / name / checkpoint.BEST, carry / checkpoint.BEST)
        kept = f", carry {newest[0].name}" if carry.is_dir() else ""
        print(f"{name}: {state} ({steps:,} agent steps) -> {ARCHIVE / name}{kept}")


def rebuildable(name: str) -> bool:
    """This machine lacks runs/study/NAME, and a committed carry can rebuild it."""
    return not (RUNS / name).exists() and (ARCHIVE / name / CARRY / "checkpoints").is_dir()


def restore_from_carry(name: str) -> bool:
    """Rebuild runs/study/NAME from its committed files and carry when the machine lacks it; True if it did."""
    if not rebuildable(name):
        return False
    carry, run_dir = ARCHIVE / name / CARRY, RUNS / name
    run_dir.mkdir(parents=True)
    for file in KEPT_FILES:
        shutil.copyfile(ARCHIVE / name / file, run_dir / file)
    shutil.copytree(carry / "checkpoints", run_dir / "checkpoints")
    if (carry / checkpoint.BEST).is_dir():
        shutil.copytree(carry / checkpoint.BEST, run_dir / checkpoint.BEST)
    return True


def first_at(evals: list[dict], bar: float) -> dict | None:
    return next((e for e in evals if e["mean"] >= bar), None)


def first_at_text(evals: list[dict], bar: float) -> str:
    """A table cell: the first evaluation >= bar as agent steps (minutes), or that none got there."""
    e = first_at(evals, bar)
    return "not reached" if e is None else f"{e['env_step'] / 1000:.0f}k ({e['wall_s'] / 60:.0f} min)"


def learning_ms_per_step(name: str, after: int | None = None) -> float | None:
    """Median ms per agent step over the run's logging windows that updated (evaluations excluded), from agent
    step `after` on; by default from 5k steps past the warm-up, once learning runs at full pace."""
    if after is None:
        after = saved_config(name)["config"]["warmup_env_steps"] + 5_000
    sps = [
        r["steps_per_s"] for r in records(name) if r["kind"] == "train" and r["updates"] > 0 and r["env_step"] > after
    ]
    return 1000 / float(np.median(sps)) if sps else None


def training_returns(name: str, every: int) -> list[tuple[int, float, int]]:
    """(bucket start, mean training return, episodes) for each `every` agent steps that ended an episode: the
    training-return averages the run notes quote."""
    scores: dict[int, list[float]] = {}
    for r in records(name):
        if r["kind"] == "episode":
            scores.setdefault(r["env_step"] // every * every, []).append(r["score"])
    return [(start, float(np.mean(s)), len(s)) for start, s in sorted(scores.items())]


def returns_text(name: str, every: int, after: int) -> str:
    """What `study.py returns` prints: the training-return averages and the learning speed after `after`."""
    lines = [f"{name}: training returns (episode scores, as trained) per {every:,} agent steps"]
    lines += [f"  {start:>9,}  {mean:6.1f}  ({n} episodes)" for start, mean, n in training_returns(name, every)]
    ms = learning_ms_per_step(name, after)
    speed = "-" if ms is None else f"{ms:.1f}"
    lines.append(f"  ms per agent step (median over learning windows after {after:,}): {speed}")
    return "\n".join(lines)


def best_eval_text(evals: list[dict]) -> str:
    """A table cell: the best evaluation mean and where it came."""
    best = max(evals, key=lambda e: e["mean"], default=None)
    return "-" if best is None else f"{best['mean']:.1f} at {best['env_step'] / 1000:.0f}k"


def extension_row(label: str, flags: str, state: str, evals: list[dict], ms: float | None, machine: str) -> str:
    return (
        f"| {label} | `{flags}` | {state} | {first_at_text(evals, 18)} | {first_at_text(evals, 20)} | {best_eval_text(evals)} | "
        f"{'-' if ms is None else f'{ms:.1f}'} | {machine} |"
    )


def extension_rows(labels: dict[str, str], where: dict[str, tuple[str, int]]) -> list[str]:
    """A table row for each started run of `labels` (name -> label)."""
    return [
        extension_row(
            label,
            " ".join(PLANNED[name]),
            f"{where[name][0]} ({where[name][1]:,} steps)",
            evaluations(name),
            learning_ms_per_step(name),
            run_machine(name),
        )
        for name, label in labels.items()
        if where[name][0] != "not started"
    ]


def seed_median_figures(names: list[str], bar: float) -> tuple[float, float] | None:
    """(agent steps, minutes) of the median over seeds of the first evaluation >= bar, each a median of the seeds'
    own figures; inf where the median seed never got there, None while a seed still running could move it. A seed
    that never got there counts as later than any that did; one still running that has not got there yet can only
    get there later than where it is now."""

    def median(firsts):
        return tuple(sorted(f[i] for f in firsts)[len(firsts) // 2] for i in (0, 1))

    known, soonest = [], []
    for name in names:
        rs, (state, steps_now) = records(name), progress(name)
        hit = first_at([r for r in rs if r["kind"] == "eval"], bar)
        if hit is not None:
            known.append((hit["env_step"], hit["wall_s"] / 60))
        elif state == "done":
            known.append((np.inf, np.inf))
        else:
            soonest.append((steps_now, max((r.get("wall_s", 0) for r in rs), default=0) / 60))
    latest = median(known + [(np.inf, np.inf)] * len(soonest))
    return None if soonest and median(known + soonest) != latest else latest


def seed_median(names: list[str], bar: float) -> str:
    """A table cell: `seed_median_figures`, or why there is none."""
    figures = seed_median_figures(names, bar)
    if figures is None:
        running = sum(progress(name)[0] != "done" and first_at(evaluations(name), bar) is None for name in names)
        return f"pending ({running} seed(s) still running)"
    steps, minutes = figures
    if not np.isfinite(steps):
        missed = sum(progress(name)[0] == "done" and first_at(evaluations(name), bar) is None for name in names)
        return f"not reached by {max(map(total_steps, names)) // 1000}k on {missed} of {len(names)} seeds"
    return f"{steps / 1000:.0f}k, {minutes:.0f} min"


def first_steps_to(name: str, bar: float) -> float:
    """Agent steps to the run's first evaluation >= bar; inf if it never got there."""
    hit = first_at(evaluations(name), bar)
    return np.inf if hit is None else hit["env_step"]


def preset_costs(ab: dict) -> tuple[float, float, list[float]]:
    """(default's ms per agent step, fast's, fast/default round by round) of one preset_ab.py run."""
    ms_of = {(g["round"], g["preset"]): 1000 / g["steps_per_s"] for g in ab["legs"]}
    per_round = sorted(ms_of[r, "fast"] / ms_of[r, "default"] for r in {g["round"] for g in ab["legs"]})
    return ab["ms_per_agent_step"]["default"], ab["ms_per_agent_step"]["fast"], per_round


def wall_clock_estimate() -> str:
    """The extensions page's paragraph on the half-the-minutes target: the presets' cost per agent step measured
    side by side in one run on each machine measured, times their agent steps to a first evaluation >= 18 (which do
    not depend on the machine's speed). The default's six seeds (ddqn-s0..2 and the tuning
    runs') pool; with three that never got there by 300k only their lower median is known, a lower bound."""
    measured = [json.loads(path.read_text()) for path in PRESET_AB if path.exists()]
    if not measured:
        return (
            "Their cost per agent step side by side on one machine: not measured yet "
            "(`python benchmarks/preset_ab.py`)."
        )
    fast = sorted(first_steps_to(f"fast-s{s}", BARS[0]) for s in range(3))[1]
    if not np.isfinite(fast):
        return "`fast`'s median seed did not reach 18 by 300k, so it has no minutes to 18 to compare."
    tuning = [(json.loads(f.read_text()).get("first_eval_ge_18") or {}).get("env_step", np.inf) for f in TUNING_SEEDS]
    default = sorted([first_steps_to(f"ddqn-s{s}", BARS[0]) for s in range(3)] + tuning)
    lower = default[len(default) // 2 - 1]
    reached = ", ".join(f"{d / 1000:.0f}k" for d in default if np.isfinite(d))
    costs, bounds = [], []
    for ab in measured:
        ms_default, ms_fast, per_round = preset_costs(ab)
        ratio = fast * ms_fast / (lower * ms_default)
        bounds.append(ratio)
        costs.append(
            f"`{ab['command']}`, {ab['date']}, commit {ab['git_commit'][:7]}, {describe(ab['machine'])}: "
            f"`default` {ms_default:.2f} ms, `fast` {ms_fast:.2f} ms ({ab['ratio']:.2f}x; "
            f"{per_round[0]:.2f}-{per_round[-1]:.2f}x round by round), so `fast`'s learning minutes to 18 "
            f"are at most {ratio:.2f} of the default's there ({fast / 1000:.0f}k x {ms_fast:.2f} ms against "
            f"{lower / 1000:.0f}k x {ms_default:.2f} ms; {fast * per_round[0] / lower:.2f}-"
            f"{fast * per_round[-1] / lower:.2f} round by round)"
        )
    verdict = "within" if max(bounds) <= 0.5 else "over"
    return (
        f"Their cost per agent step, measured side by side in one run on each machine, over each fresh run's "
        f"first {measured[0]['legs'][0]['learning_steps'] // 1000}k learning steps, no evaluation: "
        + "; and ".join(costs)
        + ". Agent steps "
        f"to a first evaluation >= 18 do not depend on a machine's speed (a seed replays bit for bit on the AMD "
        f"EPYCs compared, and on another kind of CPU is another sample of the same program: "
        f"docs/reproducibility.md): `fast`'s median is {fast / 1000:.0f}k; the default's six seeds (ddqn-s0..2 "
        f"and the tuning runs tuneJ-s0..2, one program) reached it at {reached} and "
        f"{sum(not np.isfinite(d) for d in default)} not by 300k, a median of at least {lower / 1000:.0f}k. "
        f"So on every machine measured `fast`'s learning minutes to 18 are at most {max(bounds):.2f} of the "
        f"default's, {verdict} the target of half. Evaluations add to both and are not counted "
        f"here ({fast // EVAL_EVERY:.0f} by {fast / 1000:.0f}k against at least {lower // EVAL_EVERY:.0f}). An "
        f"estimate from measured parts, not the two presets' full runs on one machine."
    )


def evaluations_match(name: str, first: str) -> str:
    """A table cell: whether the rerun's evaluations equal the first run's, to the last bit, where both have one."""

    def evals(run):
        return [(r["env_step"], r["mean"], r.get("q_taken_mean")) for r in evaluations(run)]

    own, theirs = evals(name), evals(first)
    differs = next((i for i, (a, b) in enumerate(zip(own, theirs)) if a != b), None)
    if differs is None:
        return f"yes, all {len(own)}" if own else "-"
    return (
        f"no: at {own[differs][0] / 1000:.0f}k {own[differs][1]:.1f} against {theirs[differs][1]:.1f}, so it "
        f"is another sample of the preset"
    )


def minutes_to(name: str, steps: int) -> float:
    """The run's training wall-clock (evaluations included) at its last record at or before agent step `steps`."""
    return max(r["wall_s"] for r in records(name) if "wall_s" in r and r["env_step"] <= steps) / 60


def same_cpu_wall_clock() -> tuple[str, str]:
    """The extensions page's section on the half-the-minutes target measured on one CPU model: the fast seeds rerun
    on the default's seeds' CPU, against the default's minutes there. The default never reached 18 by 300k at this
    code, so its minutes to 18 are bounded below by the minutes each seed ran there without reaching it. Returns the
    section and the headline's clause."""
    rows = []
    for name, first in SAME_CPU_RERUNS.items():
        state, steps = progress(name)
        machine = describe(saved_config(name)["machine"]) if state != "not started" else "-"
        rows.append(
            f"| {first.removeprefix('fast-s')} | {first_at_text(evaluations(first), 18)} | "
            f"{state} ({steps:,} steps) | {first_at_text(evaluations(name), 18)} | "
            f"{evaluations_match(name, first)} | {machine} |"
        )
    bounds = {name: minutes_to(name, steps) for name, steps in DEFAULT_ON_SAME_CPU.items()}
    lower = sorted(bounds.values())[len(bounds) // 2]
    fast = seed_median(list(SAME_CPU_RERUNS), 18)
    all_seeds = seed_median_figures(list(SAME_CPU_RERUNS), 18)
    median_seed = first_at(evaluations(MEDIAN_RERUN), 18)
    if all_seeds is not None and np.isfinite(all_seeds[1]):
        minutes, which = all_seeds[1], "median"
    elif median_seed is not None:
        minutes, which = median_seed["wall_s"] / 60, "median seed's"
    else:
        minutes, which = None, ""
    if minutes is None:
        verdict = "not known yet."
        headline = "half the default's minutes estimated, not yet measured on one machine (below the candidates' table)"
    else:
        within = minutes <= lower / 2
        verdict = (
            f"{minutes / lower:.2f} of the default's lower bound: {'within' if within else 'over'} the "
            f"target of half"
            + (
                ", measured on one CPU model."
                if within
                else " as far as this bound can tell (the default's true minutes to 18 are longer)."
            )
        )
        headline = (
            f"half the default's minutes {'met' if within else 'not shown'} on one CPU model: the {which} "
            f"{minutes:.0f} min against the default's more than {lower:.0f} there (below the candidates' "
            f"table)"
        )
    if which == "median seed's":
        others = ", ".join(first.removeprefix("fast-s") for n, first in SAME_CPU_RERUNS.items() if n != MEDIAN_RERUN)
        fast = (
            f"not measured (seeds {others} not rerun "
            f"to their first evaluation >= 18); seed {SAME_CPU_RERUNS[MEDIAN_RERUN].removeprefix('fast-s')}, the median seed of the three in agent "
            f"steps, took {minutes:.1f} min to its own there"
        )
    spent = ", ".join(
        f"{name} {bounds[name]:.1f} min to {steps / 1000:.0f}k" for name, steps in DEFAULT_ON_SAME_CPU.items()
    )
    first_on = seeds_machines(list(SAME_CPU_RERUNS.values()))
    return (
        f"""### The wall-clock target on one CPU model

The `fast` seeds again, on an AMD EPYC {SAME_CPU} (Zen 3), the CPU model that ran the default's seeds at this code,
each to the agent step of its first evaluation >= 18 (`python benchmarks/study.py run fast-sN-25-1`; `run` refuses
another CPU model). Same protocol and minutes as above.

| seed | first run (fast-sN, on {first_on}): first eval >= 18 | again on a {SAME_CPU} (fast-sN-{SAME_CPU.replace("/", "-")}) | its first eval >= 18 there | its evaluations the same as the first run's | machine |
| --- | --- | --- | --- | --- | --- |
{chr(10).join(rows)}

`fast` on the {SAME_CPU}, median of 3 seeds: {fast}. The default's seeds there reached no evaluation >= 18 in the
agent steps each ran on that CPU model ({spent}; evaluations included), so each one's minutes to 18 there are
more than that, and their median more than {lower:.1f} min: half of it is more than {lower / 2:.1f} min. `fast`'s
{which or "median"} minutes are {verdict} The same CPU model is not the same VM: on one model the default has run
at 12 to 19 ms per agent step (per-s0's finding above); the two presets' costs side by side on the rerun's VM are
in the paragraph above.""",
        headline,
    )


def extensions_report() -> None:
    """docs/results/extensions.md: each extension alone, and the preset candidates, against the default preset,
    from whatever has run."""
    where = {name: progress(name) for name in {**EXTENSIONS, **CANDIDATES, **SAME_CPU_RERUNS}}
    started = [name for name, (state, _) in where.items() if state != "not started"]
    base = json.loads(BASELINE.read_text())
    base_evals = [e for e in base["evals"] if e["env_step"] <= STEPS]
    baseline = extension_row(
        "none (`default`, run tuneJ)",
        "--seed 0",
        "done (600k)",
        base_evals,
        None,
        f"{describe(base['machine'], base.get('cpus'))}, commit {base['git_commit'][:7]}",
    )
    # The default's seed 0 at the current code, from the overestimation study: the same program as tuneJ, another
    # sample of it (docs/reproducibility.md), and a run whose curve and minutes are on record.
    current = extension_rows({DEFAULT_NOW: "none (`default`, run ddqn-s0)"}, {DEFAULT_NOW: progress(DEFAULT_NOW)})
    singles = [name for name in EXTENSIONS if name in started]
    candidates = [name for name in CANDIDATES if name in started]
    reference = [("default (tuneJ)", [e["env_step"] for e in base_evals], [e["mean"] for e in base_evals])]
    from jax_ddqn.plot import plot_runs

    for names, picture, title in (
        (singles, "extensions.png", "each extension alone"),
        (candidates, "candidates.png", "the preset candidates"),
    ):
        if names:
            plot_runs(
                [run_files(name) for name in [DEFAULT_NOW, *names]],
                RESULTS / picture,
                hlines=BARS,
                references=reference,
                title=f"Pong from the default preset: {title} (seed in each name)",
            )
    notes = "\n".join(f"- `{name}`: {RUN_NOTES[name]}" for name in started if name in RUN_NOTES)
    findings = "\n".join(f"- `{name}`: {FINDINGS[name]}" for name in started if name in FINDINGS)
    no_candidate = "| none started" + " | -" * 7 + " |"  # the table's eight columns
    fast, default = [f"fast-s{s}" for s in range(3)], [f"ddqn-s{s}" for s in range(3)]
    fast_done = sum(where[name][0] == "done" for name in fast)
    fast_18, fast_20 = seed_median(fast, 18), seed_median(fast, 20)
    default_18 = (
        "not yet measured (a seed has not started)"
        if any(progress(name)[0] == "not started" for name in default)
        else seed_median(default, 18)
    )
    fast_on, default_on = seeds_machines(fast), seeds_machines(default)
    same_machine = (
        "the same CPU model, so the minutes compare"
        if fast_on == default_on
        else "different CPU models, so their minutes do not compare. Below: an estimate from the two "
        "presets' costs measured side by side, and the median seed run again on the default's CPU model"
    )
    same_cpu, same_cpu_headline = same_cpu_wall_clock()
    if all(where[name][0] == "done" for name in {**EXTENSIONS, **CANDIDATES}):
        headline = (
            f"**Done: each extension alone on seed 0 and every preset candidate, to 300k agent steps. One "
            f"seed per extension is a lead, not a verdict. The preset is `fast` in `config.py` (n-step 3, "
            f"epsilon over 50k), 3 seeds; against the targets, medians of 3 seeds: a first evaluation >= 18 "
            f"at {fast_18} (target 150k), >= 20 {fast_20} (target 300k), and {same_cpu_headline}.**"
        )
    else:
        headline = (
            f"**In progress: one seed per extension is the plan, and not every run has finished (status "
            f"below). Not yet a result. The lead candidate, n-step 3 with epsilon over 50k, is the `fast` "
            f"preset in `config.py`; {fast_done} of its 3 seeds have run to 300k (its medians against the "
            f"targets are below the candidates' table).**"
        )
    page = EXTENSIONS_PAGE.format(
        headline=headline,
        rows="\n".join([baseline, *current, *extension_rows(EXTENSIONS, where)]),
        findings=findings or "- no run has finished yet",
        candidate_rows="\n".join(extension_rows(CANDIDATES, where)) or no_candidate,
        fast_18=fast_18,
        fast_20=fast_20,
        default_18=default_18,
        fast_on=fast_on,
        default_on=default_on,
        same_machine=same_machine,
        wall_clock=wall_clock_estimate(),
        same_cpu=same_cpu,
        status=status(where),
        notes=notes or "- none",
        picture="![curves](extensions.png)" if singles else "(no run has started yet)",
        candidate_picture="![curves](candidates.png)" if candidates else "",
    )
    (RESULTS / "extensions.md").write_text(page)
    print(f"wrote {RESULTS / 'extensions.md'}" + (" and its pictures" if started else ""))


EXTENSIONS_PAGE = """# What each extension buys on Pong, alone

{headline}

Each run is the `default` preset (Double DQN, 42x42, a3c42, replay 10k, one update per agent step) with one
switch, seed 0, to 300k agent steps. Evaluation every 25k agent steps: 10 episodes, eps 0.01, no sticky actions,
up to 30 no-op starts (evaluation returns, not training returns). Minutes are the training loop's wall-clock,
evaluations included; ms per agent step is the median over logging windows once learning runs. Both were measured
on a 2-core VM shared with other work (tests, other runs), so they are upper bounds, not speed figures; the agent
steps are what compares. Generated by `python benchmarks/study.py report` from the runs' committed
metrics (docs/results/study/NAME/).

| extension | flags beyond `default` | state | first eval >= 18: agent steps (minutes) | first >= 20 | best eval (at) | ms per agent step | machine, commit |
| --- | --- | --- | --- | --- | --- | --- | --- |
{rows}

{picture}

The two `default` rows are its seed 0 twice: run tuneJ of the tuning study (evaluated every 25k steps as here,
shown to 300k steps, its minutes from another machine; black crosses), and ddqn-s0 of the overestimation study at
the current code (its run note is on [that page](overestimation.md)). One program, two samples of it: their
trajectories part at 14.6k agent steps on different CPUs ([docs/reproducibility.md](../reproducibility.md)).

What the runs say so far:

{findings}

## Preset candidates

Combinations meant for the issue's preset targets (median of 3 seeds: first evaluation >= 18 within 150k agent
steps and in at most half of `default`'s wall-clock on the same machine, >= 20 within 300k). Seed 0 first; a
candidate that misses on seed 0 gets no more seeds. Same protocol and columns as above.

| candidate | flags beyond `default` | state | first eval >= 18: agent steps (minutes) | first >= 20 | best eval (at) | ms per agent step | machine, commit |
| --- | --- | --- | --- | --- | --- | --- | --- |
{candidate_rows}

{candidate_picture}

The `fast` preset (seeds 0-2 of the first candidate) against the targets, medians of the seeds' own figures:

| median of 3 seeds | `fast` | target |
| --- | --- | --- |
| first eval >= 18: agent steps, minutes | {fast_18} | 150k; half of `default`'s minutes on the same machine |
| first eval >= 20 | {fast_20} | 300k |
| `default` (ddqn-s0..2), first eval >= 18 | {default_18} | - |

The `fast` seeds ran on {fast_on}; the `default` seeds on {default_on}: {same_machine}.

{wall_clock}

{same_cpu}

## How each run ran

{notes}

## Status of the planned runs

```
{status}
```
"""


def sticky_report() -> None:
    """docs/results/sticky.md: the sticky-action runs under both their protocols, from whatever has run."""
    where = {name: progress(name) for name in STICKY}
    started = [name for name, (state, _) in where.items() if state != "not started"]
    rows, evals, bests = [], [], []
    for name in started:
        rs = records(name)
        main, easy = ([r for r in rs if r["kind"] == kind] for kind in ("eval", "eval2"))
        bests.append(f"{name} {max(e['mean'] for e in main):.1f} by {where[name][1] // 1000}k")
        plain = evaluations(STICKY[name])
        ms = learning_ms_per_step(name)
        rows.append(
            f"| {name} | {where[name][0]} ({where[name][1]:,} steps) | {first_at_text(main, 18)} | "
            f"{first_at_text(easy, 18)} | {first_at_text(plain, 18)} ({STICKY[name]}) | {'-' if ms is None else f'{ms:.1f}'} | {run_machine(name)} |"
        )
        easy_at = {e["env_step"]: f"{e['mean']:.1f} +- {e['std']:.1f}" for e in easy}
        evals += [
            f"| {name} | {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.0f} | {e['mean']:.1f} +- "
            f"{e['std']:.1f} | {easy_at.get(e['env_step'], '-')} |"
            for e in main
        ]
    if started:
        from jax_ddqn.plot import plot_runs

        plot_runs(
            [run_files(name) for name in started],
            RESULTS / "sticky.png",
            hlines=(18,),
            title="Pong, fast preset trained with sticky actions (p = 0.25): evaluation at eps 0.05 with "
            "sticky actions, and at eps 0.01 without",
        )
    page = STICKY_PAGE.format(
        rows="\n".join(rows) or "| none started" + " | -" * 6 + " |",
        bests=", ".join(bests) or "none started",
        evals="\n".join(evals) or "| - | - | - | - | - |",
        picture="![curves](sticky.png)" if started else "(no run has started yet)",
        findings="\n".join(f"- `{name}`: {FINDINGS[name]}" for name in started if name in FINDINGS) or "- none yet",
        notes="\n".join(f"- `{name}`: {RUN_NOTES[name]}" for name in started if name in RUN_NOTES) or "- none",
        status=status(where),
    )
    (RESULTS / "sticky.md").write_text(page)
    print(f"wrote {RESULTS / 'sticky.md'}" + (" and sticky.png" if started else ""))


STICKY_PAGE = """# Pong with sticky actions (issue #23)

**Stopped short of the bar: neither run reached a first evaluation >= 18 at eps 0.05 with sticky actions (their best:
{bests}), and no agent is shipped from them. Issue #23 is blocked: Dopamine's Rainbow needs about
4.5M agent steps for 18 under sticky actions, 12-24 hours of one seed at these machines' 10-19 ms per agent step,
against 3-hour sessions on machines that change. The runs are not being continued; their status is below.**

| run | state | first eval >= 18, eps 0.05, sticky p = 0.25: agent steps (minutes) | first >= 18, eps 0.01, no sticky actions | the same seed without sticky actions in training: first >= 18, eps 0.01, no sticky | ms per agent step | machine, commit |
| --- | --- | --- | --- | --- | --- | --- |
{rows}

{picture}

Each run is the `fast` preset (`--n-step 3 --eps-decay-env-steps 50000`) trained with sticky actions
(`--sticky-action-prob 0.25`, ALE's repeat_action_probability: at every emulator frame the previous action is
repeated with probability 0.25, Machado et al. 2018, as Dopamine and ALE's v5 envs play) to 300k agent steps
(each then on to 600k at most, `TOTAL_STEPS` in study.py); sticky-r100k-s0 also keeps 100k transitions in its
replay instead of the preset's 10k (`--replay-capacity 100000`). Every 25k agent steps a run is evaluated twice on
the same episode seeds: 10 episodes at eps 0.05 with sticky actions (the protocol of the shipping bar, >= 18 over
30 episodes by `python -m jax_ddqn.evaluate RUN/best --protocols --episodes 30`), and 10 at eps 0.01 without them
(the easy protocol of the rest of the Pong study, so the cost of training for robustness shows beside it). Both
evaluation returns, up to 30 no-op starts, full games. Minutes are the training loop's wall-clock, evaluations
included; they compare only between runs on the same machine (a run's CPU is in its row here, and the fast runs'
in [extensions.md](extensions.md)), while agent steps compare across machines. Generated by
`python benchmarks/study.py report` from the committed metrics (docs/results/study/NAME/).

| run | agent steps | minutes | eps 0.05, sticky p = 0.25 | eps 0.01, no sticky actions |
| --- | --- | --- | --- | --- |
{evals}

What the runs say so far:

{findings}

## How each run ran

{notes}

## Status

```
{status}
```
"""


def breakout_report() -> None:
    """docs/results/breakout.md: the second game's run, from whatever has run."""
    name = "breakout-s0"
    state, steps = progress(name)
    evals = evaluations(name)
    rows = [
        f"| {e['env_step'] / 1000:.0f}k | {e['wall_s'] / 60:.0f} | {e['mean']:.1f} +- {e['std']:.1f} | "
        f"{e['min']:g} | {e['max']:g} |"
        for e in evals
    ]
    if evals:
        from jax_ddqn.plot import plot_runs

        plot_runs(
            [run_files(name)],
            RESULTS / "breakout-curve.png",
            hlines=(30,),
            title="Breakout, fast preset with replay 100k, seed 0: evaluation (10 episodes, eps 0.01) "
            "and training scores",
        )
    page = BREAKOUT_PAGE.format(
        headline=(
            "**In progress: the run has not reached 1M agent steps (status below). Not yet a result.**"
            if state != "done"
            else f"**Done: 1M agent steps. The target, an evaluation mean >= 30, was "
            f"{'reached' if first_at(evals, 30) else 'not reached'}: best {best_eval_text(evals)}.**"
        ),
        summary=(
            f"| {name} | {state} ({steps:,} agent steps) | {first_at_text(evals, 30)} | "
            f"{best_eval_text(evals)} | "
            f"{run_machine(name) if state != 'not started' else '-'} |"
        ),
        picture="![curve](breakout-curve.png)" if evals else "(no evaluation yet)",
        command=" ".join(["python train.py", *flags(name), "--run-dir", f"runs/study/{name}"]),
        evals="\n".join(rows) or "| - | - | - | - | - |",
        findings=FINDINGS.get(name, "none yet"),
        so_far="" if state == "done" else " so far",
        notes=RUN_NOTES.get(name, "none"),
        status=status({name: (state, steps)}),
    )
    (RESULTS / "breakout.md").write_text(page)
    print(f"wrote {RESULTS / 'breakout.md'}" + (" and breakout-curve.png" if evals else ""))


BREAKOUT_PAGE = """# Breakout, the second game (issue #22)

{headline}

| run | state | first eval >= 30: agent steps (minutes) | best eval (at) | machine, commit |
| --- | --- | --- | --- | --- |
{summary}

{picture}

The `fast` preset (Double DQN, n-step 3, epsilon annealed over 50k agent steps, one update per agent step) with
a 100k replay instead of its 10k (why: the comment on breakout-s0 in study.py), on Breakout with its per-game
defaults: the full frame (no crop), resized to 42x42, 4 actions, a lost life a terminal for learning only.
Target: an evaluation mean >= 30. For scale: random play scores about 1.7, and Dopamine's published DQN, under
sticky actions, is at about 18 in training returns by 1M agent steps (another protocol: a landmark, not a
comparison). Evaluation every 50k agent steps: 10 episodes, eps 0.01, no sticky actions, up to 30 no-op starts,
full games (all five lives); evaluation returns, not training returns. Minutes are the training loop's
wall-clock, evaluations included, on the machine named above.

```bash
{command}
```

| agent steps | minutes | eval mean +- std | min | max |
| --- | --- | --- | --- | --- |
{evals}

What it says{so_far}: {findings}

How it ran: {notes}

Generated by `python benchmarks/study.py report` from the run's committed metrics (docs/results/study/breakout-s0/);
the curve is `python -m jax_ddqn.plot runs/study/breakout-s0 --out docs/results/breakout-curve.png` drawn from
the same metrics.

```
{status}
```
"""


def across_seeds(tables: list[dict[str, np.ndarray]], keys) -> tuple[list[int], dict[str, list[np.ndarray]]]:
    """Every evaluation step any seed has, and per key the values at each step of the seeds that reached it (the
    overestimation table's seeds column): a seed still running never hides the finished seeds' later steps."""
    steps = sorted(set().union(*(t["env_step"].tolist() for t in tables)))
    at = {
        key: [
            np.array([t[key][t["env_step"].tolist().index(s)] for t in tables if s in t["env_step"].tolist()])
            for s in steps
        ]
        for key in keys
    }
    return steps, at


GAP_FROM = 50_000  # the per-run gap averages start here: at 25k both algorithms still play at random


def per_run_gap_rows(data: dict[str, dict[str, np.ndarray]]) -> list[str]:
    """A row per run for the overestimation page: its mean predicted Q and mean gap over its evaluations from
    GAP_FROM on, where a single number per seed lets seeds be compared whole, then its score milestones."""
    rows = [
        "| run | evaluations averaged | mean predicted Q(s,a) | mean gap | first eval >= 18 | last eval (at) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, d in data.items():
        kept = d["env_step"] >= GAP_FROM
        if not kept.any():
            continue
        hit = first_steps_to(name, BARS[0])
        first = f"{hit // 1000:.0f}k" if np.isfinite(hit) else "not reached"
        rows.append(
            f"| {name} | {int(kept.sum())} ({GAP_FROM // 1000}k-{int(d['env_step'][kept].max()) // 1000}k) | "
            f"{d['q_taken_mean'][kept].mean():.3f} | {d['overestimation'][kept].mean():+.3f} | {first} | "
            f"{d['mean'][-1]:.1f} ({int(d['env_step'][-1]) // 1000}k) |"
        )
    return rows


def report() -> None:
    """Overestimation page from whatever evaluations the DQN and Double DQN runs have so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    where = {name: progress(name) for name in PLANNED if name.split("-s")[0] in ALGORITHMS}
    data = {name: eval_table(name) for name, (state, _) in where.items() if state != "not started"}
    data = {name: d for name, d in data.items() if len(d["env_step"])}
    if not data:
        # A page whose figures no committed run backs would mislead (runs lost with a machine before `archive`).
        for stale in ("overestimation.png", "overestimation-data.json"):
            (RESULTS / stale).unlink(missing_ok=True)
        (RESULTS / "overestimation.md").write_text(
            OVERESTIMATION_PAGE.format(
                state="**Not started: no DQN or Double DQN run has an evaluation yet.**\n\n",
                results="",
                status=status(where),
            )
        )
        print(f"no DQN or Double DQN run has an evaluation here: wrote {RESULTS / 'overestimation.md'} without data")
        return
    fig, (ax_q, ax_score) = plt.subplots(1, 2, figsize=(11, 4))
    rows = []
    for (algo, label), color in zip(ALGORITHMS.items(), ("tab:red", "tab:blue")):
        seeds = {n: d for n, d in data.items() if n.startswith(f"{algo}-s")}
        if not seeds:
            continue
        steps, at = across_seeds(list(seeds.values()), ("mean", "q_taken_mean", "return_mean", "overestimation"))
        mean, low, high = (
            {key: np.array([reduce(v) for v in at[key]]) for key in at} for reduce in (np.mean, np.min, np.max)
        )
        for key, style, what in (("q_taken_mean", "-", "predicted Q(s, a)"), ("return_mean", "--", "realised G")):
            ax_q.plot(steps, mean[key], style, color=color, label=f"{label}: {what}")
            ax_q.fill_between(steps, low[key], high[key], color=color, alpha=0.15, lw=0)
        fewest, most = min(len(v) for v in at["mean"]), max(len(v) for v in at["mean"])
        seeds_shown = f"{most} seed{'s' if most > 1 else ''}" if fewest == most else f"{fewest}-{most} seeds"
        ax_score.plot(steps, mean["mean"], "-o", ms=3, color=color, label=f"{label} ({seeds_shown})")
        ax_score.fill_between(steps, low["mean"], high["mean"], color=color, alpha=0.15, lw=0)
        for i, s in enumerate(steps):
            rows.append(
                (
                    label,
                    int(s),
                    len(at["mean"][i]),
                    mean["q_taken_mean"][i],
                    mean["return_mean"][i],
                    mean["overestimation"][i],
                    low["overestimation"][i],
                    high["overestimation"][i],
                    mean["mean"][i],
                )
            )
    ax_q.set(
        xlabel="agent steps",
        ylabel="value (clipped rewards, gamma 0.99)",
        title="predicted Q vs realised return, greedy evaluation episodes",
    )
    ax_score.set(xlabel="agent steps", ylabel="evaluation mean score", title="score (band: min-max over seeds)")
    for ax in (ax_q, ax_score):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "overestimation.png", dpi=90)
    plt.close(fig)

    (RESULTS / "overestimation-data.json").write_text(
        json.dumps(
            {
                name: {k: v.tolist() for k, v in d.items()} | {"machine": run_machine(name), "state": where[name][0]}
                for name, d in data.items()
            },
            indent=1,
        )
        + "\n"
    )
    table = [
        "| algorithm | agent steps | seeds | mean predicted Q(s,a) | mean realised G | gap (mean) | gap (min-max over seeds) | eval score (mean) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    table += [
        f"| {a} | {s:,} | {n} | {q:.3f} | {g:.3f} | {gap:+.3f} | {lo:+.3f} .. {hi:+.3f} | {score:.1f} |"
        for a, s, n, q, g, gap, lo, hi, score in rows
    ]
    runs = [
        f"| {name} | {where[name][0]} ({where[name][1]:,} steps) | {run_machine(name)} | "
        f"`python train.py {' '.join(flags(name))} --run-dir runs/study/{name}` |"
        for name in data
    ]
    done = sum(state == "done" for state, _ in where.values())
    state = (
        ""
        if done == len(where)
        else f"**In progress: {done} of {len(where)} planned runs done. The table "
        "holds what the evaluations so far say; it is not yet a result.**\n\n"
    )
    results = OVERESTIMATION_RESULTS.format(
        table="\n".join(table),
        per_run="\n".join(per_run_gap_rows(data)),
        gap_from=GAP_FROM // 1000,
        runs="\n".join(runs),
        so_far=" so far" if state else "",
        findings=FINDINGS.get("overestimation", "nothing yet"),
        notes="\n".join(f"- `{name}`: {RUN_NOTES[name]}" for name in data if name in RUN_NOTES) or "- none yet",
    )
    page = OVERESTIMATION_PAGE.format(state=state, results=results, status=status(where))
    (RESULTS / "overestimation.md").write_text(page)
    print(f"wrote {RESULTS / 'overestimation.md'}, overestimation.png, overestimation-data.json")


OVERESTIMATION_PAGE = """# Does Double DQN overestimate less than DQN on Pong?

{state}Plain DQN (`--target max`) against Double DQN (`--target double`), otherwise the `default` preset, on Pong to
300k agent steps. At every evaluation (every 25k agent steps; 10 episodes, eps 0.01, no sticky actions, up to 30
no-op starts, full games, no life-loss terminals) the run records the mean over every step of the greedy episodes
of the predicted Q(s_t, a_t) for the action played, and the realised discounted return G_t of the same steps
(clipped rewards, gamma 0.99, no bootstrap past the episode's end); the gap is predicted minus realised
(van Hasselt et al. 2016, figure 1). Generated by `python benchmarks/study.py report` from the runs below.

{results}## Status of the planned runs

```
{status}
```
"""
# The page's figures, table and run list: left out while no run has an evaluation.
OVERESTIMATION_RESULTS = """![predicted vs realised](overestimation.png)

{table}

Each run whole: its mean over its evaluations from {gap_from}k on (at 25k both algorithms still play at random).

{per_run}

What it says{so_far}: {findings}

## Runs

| run | state | machine, commit | command |
| --- | --- | --- | --- |
{runs}

The page compares agent steps, not minutes: runs may run in different sessions, each on the machine named beside it.
How each ran:

{notes}

"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    sub.add_parser("status")
    run = sub.add_parser("run")
    run.add_argument("name", choices=sorted(PLANNED))
    returns = sub.add_parser("returns", help="a run's training-return averages and speed, as its notes quote them")
    returns.add_argument("name", choices=sorted(PLANNED))
    returns.add_argument("--every", type=int, default=EVAL_EVERY, help="agent steps per average")
    returns.add_argument("--after", type=int, default=0, help="speed from windows after this agent step only")
    sub.add_parser("archive")
    sub.add_parser("report")
    args = parser.parse_args()
    if args.what == "status":
        print(status({name: progress(name) for name in PLANNED}))
    elif args.what == "run":
        RUNS.mkdir(parents=True, exist_ok=True)
        # Replaced by train.py, not its parent: the PID that `nohup ... &` prints is the training run's, so a
        # SIGTERM sent to it checkpoints and stops the run (a parent would die and leave train.py running).
        os.chdir(ROOT)
        here = machine_info()
        if args.name in SAME_CPU_RERUNS and here["cpu_family_model"] != SAME_CPU:
            sys.exit(
                f"{args.name} times the fast preset on an AMD EPYC {SAME_CPU}, the CPU model of the default's "
                f"seeds; this machine is {describe(here)}. Run it on a {SAME_CPU}, or leave it."
            )
        if restore_from_carry(args.name):
            print(f"{args.name}: runs/study/{args.name} rebuilt from {ARCHIVE / args.name / CARRY} (no replay)")
        cmd = command(args.name)
        os.execv(cmd[0], cmd)
    elif args.what == "returns":
        print(returns_text(args.name, args.every, args.after))
    elif args.what == "archive":
        archive()
    else:
        report()
        extensions_report()
        sticky_report()
        breakout_report()


if __name__ == "__main__":
    main()
