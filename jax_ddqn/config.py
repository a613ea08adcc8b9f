"""Typed, validated training configuration and the named presets."""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Annotated, Literal, get_args

import tyro

# Each choice is named once, as a Literal (tyro's --help and choices); the tuples are for validation messages.
Architecture = Literal["nature", "seed-text", "a3c42", "a3c42-slim", "impala", "tiny"]
ConvImpl = Literal["im2col", "xla"]
EpsSchedule = Literal["linear", "per-episode"]
Loop = Literal["compiled", "host"]
TargetRule = Literal["double", "max", "munchausen"]
Head = Literal["scalar", "quantile", "hl_gauss"]
PolicyNet = Literal["online", "averaged"]
ARCHITECTURES: tuple[str, ...] = get_args(Architecture)
CONV_IMPLS: tuple[str, ...] = get_args(ConvImpl)
EPS_SCHEDULES: tuple[str, ...] = get_args(EpsSchedule)
LOOPS: tuple[str, ...] = get_args(Loop)
TARGET_RULES: tuple[str, ...] = get_args(TargetRule)
HEADS: tuple[str, ...] = get_args(Head)
POLICY_NETS: tuple[str, ...] = get_args(PolicyNet)
NATIVE_HEIGHT = 210  # ALE screen rows
NATIVE_WIDTH = 160  # ALE screen columns
MIN_KEPT_ROWS = 50
# The first evaluation seed of eval_seeds "shared" (the agent step is added): far from every run's own seeds.
SHARED_EVAL_SEED = 1_000_000_000

# Native rows (top, bottom) a game's default crop drops; a game not listed keeps the whole frame. Pong's score bar
# and borders carry nothing the agent needs, but other games play up to the edges (Ms. Pac-Man's maze starts at row 0).
GAME_CROPS: dict[str, tuple[int, int]] = {"pong": (34, 16)}
CROP_FIELDS = ("crop_top", "crop_bottom")


def game_id(game: str) -> str:
    """snake_case ROM id for a game name as users type it: Pong, MsPacman, ms-pacman, PongNoFrameskip-v4."""
    snake = "".join("_" + ch.lower() if ch.isupper() else ch for ch in game).strip("_").replace("-", "_")
    return snake.removesuffix("_no_frameskip_v4").removesuffix("no_frameskip_v4")


def game_crop(game: str) -> tuple[int, int]:
    """(crop_top, crop_bottom) that `game` gets when the config leaves them unset."""
    return GAME_CROPS.get(game_id(game), (0, 0))


def _crop_hint(default: str) -> str:
    crops = ", ".join(f"{game} {top}/{bottom}" for game, (top, bottom) in GAME_CROPS.items())
    return f"(default: the game's: {crops}, every other game 0/0)" if default == "None" else f"(default: {default})"


@dataclasses.dataclass(frozen=True)
class Config:
    """Every setting of a run. Field docstrings are the `--help` text.

    Schedules carry their unit in the name: `_env_steps` counts agent steps summed
    over all envs (one agent step = `frame_skip` emulator frames), `_updates`
    counts gradient updates.
    """

    # --- run -------------------------------------------------------------------
    preset: str = "ddqn"
    """Named preset the other defaults came from (ddqn, fast, seed, cleanrl, tiny); `python train.py` without
    --preset runs DEFAULT_PRESET, and these field defaults are `ddqn`'s."""
    game: str = "pong"
    """ALE game, snake_case ROM name (pong, breakout, ms_pacman, ...)."""
    seed: int = 0
    """Root seed: network init, exploration and env no-op starts all derive from it."""
    num_seeds: int = 1
    """Train seeds seed, seed+1, ... side by side in one compiled program (act and learn vmapped over a seed
    axis, one ALE env of num_seeds x num_envs lanes); seed k's run is RUN_DIR/s<k>/, an ordinary run directory
    (compiled loop only)."""
    num_devices: int = 1
    """Data parallel over D devices (compiled loop only): each device steps its own num_envs lanes (its own
    AtariVectorEnv), keeps its own replay shard of replay_capacity and samples its own batch_size per update;
    gradients are summed over the devices, so every device holds the same parameters and an update sees a global
    batch of D x batch_size. num_envs, replay_capacity, batch_size and env_steps_per_update are per device; the
    _env_steps schedules count every device's agent steps (D x num_envs per iteration). On a CPU,
    JAX_NUM_CPU_DEVICES=D simulates D devices."""
    total_env_steps: Annotated[int, tyro.conf.arg(aliases=("--total-steps",))] = 600_000
    """Agent steps to train for, summed over all envs (`ddqn` and `fast`: 600k, past where `ddqn`'s Pong seeds first
    evaluated >= 20, studies/pong_tuning/README.md)."""
    run_dir: str = ""
    """Where config, metrics, TensorBoard events and checkpoints go (default runs/<game>-<preset>-s<seed>)."""
    overwrite: bool = False
    """Allow writing into a run directory that already holds a different run."""
    loop: Loop = "compiled"
    """compiled: act, step ALE (its XLA FFI call), add and learn inside one jitted lax.scan per chunk of up to 1000
    env steps that ends on every log, eval and checkpoint boundary, where Ctrl-C is also answered (linear epsilon
    and im2col convs only); host: step the envs from Python, overlapping them with the learner. Same results."""

    # --- environment -----------------------------------------------------------
    num_envs: int = 8
    """Parallel emulators in the training AtariVectorEnv (one replay lane each)."""
    num_env_threads: int = 2
    """C++ threads ALE steps the envs on."""
    screen_size: int = 42
    """Square side of the grayscale, resized observation (42 as the report, 84 as DQN)."""
    crop_top: Annotated[int | None, tyro.conf.arg(help_behavior_hint=_crop_hint)] = None
    """Rows of the native 210-row frame dropped from the top before resizing (34 drops Pong's score bar; 0 keeps
    all); left unset, the game's (GAME_CROPS), an int once the config is built."""
    crop_bottom: Annotated[int | None, tyro.conf.arg(help_behavior_hint=_crop_hint)] = None
    """Rows of the native frame dropped from the bottom before resizing (16 drops Pong's lower border; 0 keeps
    all); left unset, the game's (GAME_CROPS), an int once the config is built."""
    frame_stack: int = 4
    """Frames per observation."""
    frame_skip: int = 4
    """Emulator frames per agent step (max-pooled over the last two)."""
    noop_max: int = 30
    """Up to this many no-op actions at episode start."""
    sticky_action_prob: float = 0.0
    """ALE repeat_action_probability (0.25 is the Machado et al. protocol; 0 is NoFrameskip-v4)."""
    max_episode_frames: int = 108_000
    """Truncate an episode after this many emulator frames (30 min of play)."""
    terminal_on_life_loss: bool = True
    """In training only: a lost life ends bootstrapping (the game itself goes on)."""
    clip_rewards: bool = True
    """Learn from sign-clipped rewards; raw game scores are logged either way."""

    # --- network ---------------------------------------------------------------
    architecture: Architecture = "a3c42"
    """nature: conv 32/64/64 + dense 512 (report's code); seed-text: 64/128/128 + 1024 (report's text);
    a3c42: 4 x conv 32 3x3/2 SAME + dense 256 (made for 42x42); a3c42-slim: the same with 16 channels; impala:
    IMPALA's ResNet torso, 3 stacks of 16/32/32 channels with 2 residual blocks each, + dense 512 (Dopamine's
    ImpalaDQNNetwork); tiny: for tests."""
    conv_impl: ConvImpl = "im2col"
    """Same network either way: im2col (slices + matmul, faster on CPU) or XLA's native convolution."""

    # --- replay ----------------------------------------------------------------
    replay_capacity: int = 10_000
    """Transitions held (a multiple of num_envs: each env owns capacity/num_envs slots)."""
    warmup_env_steps: int = 10_000
    """Random-action transitions collected before learning starts."""
    batch_size: int = 32
    """Transitions per gradient update."""

    # --- learner ---------------------------------------------------------------
    gamma: float = 0.99
    """Discount factor."""
    learning_rate: float = 2.5e-4
    """Adam learning rate at update 0."""
    lr_decay_every_updates: int = 100_000
    """Staircase decay period (the report's StepLR step_size), in updates."""
    lr_decay_factor: float = 1.0
    """Multiply the learning rate by this every period (1.0 = constant)."""
    adam_eps: float = 1e-8
    """Adam epsilon (1e-8: PyTorch's and CleanRL's; Dopamine uses 1.5e-4)."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip."""
    huber_delta: float = 1.0
    """Huber loss threshold."""
    env_steps_per_update: int = 1
    """Replay ratio: one gradient update per this many agent steps."""
    updates_per_env_step: int = 1
    """Replay ratio above one: this many gradient updates per agent step (with env_steps_per_update 1). BBF's replay
    ratio of 64 samples per step at batch 32 is 2 here; SR-SPR and BBF pair ratios above one with resets."""
    target_tau: float = 1.0
    """Polyak factor applied every target_update_every_updates (1.0 = hard copy)."""
    target_update_every_updates: int = 1000
    """Period of the tau target update, in updates (1 = soft update each step)."""
    target_hard_copy_every_updates: int = 0
    """Extra hard copy every this many updates (0 = never; the report's code uses both)."""
    adam_restart_on_sync: bool = False
    """At each hard copy of the online net into the target (every target_update_every_updates with target_tau 1,
    or every target_hard_copy_every_updates), restart Adam: its moments zero and its count 0, so the next step is
    bias-corrected afresh (Asadi et al. 2023, "Resetting the Optimizer in Deep RL"): each sync starts a new
    regression problem, and moments from the old one point the wrong way."""

    # --- extensions (the report's future work; all off by default) ----------------
    target: TargetRule = "double"
    """double: r + gamma Q_target(s', argmax_a Q_online(s', a)) (Double DQN); max: r + gamma max_a Q_target(s', a)
    (plain DQN, to measure what Double DQN buys); munchausen: r + munchausen_alpha * clip(tau log pi(a|s), -1, 0)
    + gamma * soft value of Q_target(s') at temperature tau (M-DQN, Vieillard et al. 2020; no double selection)."""
    munchausen_alpha: float = 0.9
    """target=munchausen: weight of the scaled log-policy bonus (the paper's, Acme's and Dopamine's 0.9)."""
    munchausen_tau: float = 0.03
    """target=munchausen: entropy temperature of the target net's softmax policy, in Q units (the paper's 0.03)."""
    head: Head = "scalar"
    """scalar: one Q-value per action; quantile: num_quantiles quantiles of the return per action, learned with the
    quantile Huber loss (QR-DQN, Dabney et al. 2018), Q their mean (acting, evaluation); hl_gauss: a histogram's
    logits per action, learned by cross-entropy against the scalar target spread as a Gaussian over the bins
    (HL-Gauss: Imani & White 2018, Farebrother et al. 2024), Q its mean. Either with target double or max."""
    num_quantiles: int = 200
    """head=quantile: quantiles per action, at the midpoints tau_i = (2i - 1) / 2N (Dopamine's QR-DQN: 200)."""
    quantile_kappa: float = 1.0
    """head=quantile: the quantile Huber loss's threshold kappa (Dabney et al.'s and Dopamine's 1)."""
    hl_gauss_bins: int = 51
    """head=hl_gauss: bins of each action's histogram, equal over [hl_gauss_min, hl_gauss_max] (C51's 51 atoms)."""
    hl_gauss_min: float = -10.0
    """head=hl_gauss: the support's low end; a target below it is clipped to it (C51's support: -10)."""
    hl_gauss_max: float = 10.0
    """head=hl_gauss: the support's high end; a target above it is clipped to it (C51's support: 10)."""
    hl_gauss_sigma_ratio: float = 0.75
    """head=hl_gauss: the Gaussian's sigma over the bin width (Farebrother et al. 2024's 0.75)."""
    n_step: int = 1
    """Steps of reward summed before bootstrapping, computed at sample time from the flat buffer (1 = one-step)."""
    dueling: bool = False
    """Dueling head: Q = V + A - mean_a A (Wang et al. 2016), for every architecture."""
    noisy: bool = False
    """Factorised-Gaussian noisy dense layers (Fortunato et al. 2018), fresh noise per update and acting step."""
    noisy_sigma0: float = 0.5
    """Initial noise scale of the noisy layers (sigma0 / sqrt(fan_in))."""
    layer_norm: bool = False
    """LayerNorm between each conv or hidden dense layer and its ReLU (over the channels at each position of a conv
    map, over the units of a dense layer; learned scale and bias); the output layer is left alone. As in PQN's
    network (Gallici et al. 2024, purejaxql's pqn_atari.py), which leans on it to drop the target network; here
    the target network stays."""
    per_alpha: float = 0.0
    """Prioritized replay exponent: sample in proportion to |TD|^alpha (0 = uniform replay, no sum tree)."""
    per_beta_start: float = 0.4
    """Importance-weight exponent at the first update, annealed linearly to 1 at total_env_steps."""
    per_eps: float = 1e-6
    """Added to |TD| before the exponent, so no transition's priority is exactly zero."""
    reset_every_updates: int = 0
    """Every this many updates, re-initialise the dense layers and shrink-and-perturb the conv encoder toward a
    fresh draw, online and target nets alike, the optimizer restarted but for the encoder's moments (SR-SPR, BBF;
    jax_ddqn/resets.py; 0 = never). BBF resets every 20k agent steps at 2 updates per agent step: 40000 here."""
    reset_shrink: float = 0.5
    """reset_every_updates: the fraction of its weights the encoder keeps at a reset, the rest a fresh draw's
    (BBF's shrink 0.5 and perturb 0.5; SR-SPR's 0.8 and 0.2; 0 = a full reset)."""
    anneal_horizon_updates: int = 0
    """BBF's receding horizon (jax_ddqn/horizon.py): over this many updates from the first and from every reset,
    n-step falls from anneal_n_step_from to n_step and gamma rises from anneal_gamma_from to gamma, log-spaced
    (0 = off: n_step and gamma throughout). BBF anneals 10 -> 3 and 0.97 -> 0.997 over 10000 updates."""
    anneal_n_step_from: int = 10
    """anneal_horizon_updates: the n-step a reset restarts from (BBF's max_update_horizon 10); >= n_step."""
    anneal_gamma_from: float = 0.97
    """anneal_horizon_updates: the discount a reset restarts from (BBF's min_gamma 0.97); in (0, gamma]."""
    policy_average_tau: float = 0.0
    """Keep a Polyak average of the online params, avg <- (1 - tau) avg + tau online after every update, for
    evaluation (eval_policy, second_eval_policy) or acting (act_policy); 0 = none kept. Training learns with the
    online net either way. The online net's greedy policy churns from one snapshot to the next (studies/
    data_efficient/README.md, the snapshot probe); the average over about 1/tau updates is steadier, as BBF acts
    with its EMA target (tau 0.005) and Polyak averaging of iterates smooths SGD's."""
    act_policy: PolicyNet = "online"
    """The net training acts with (epsilon-greedy): online (DQN's) or averaged (the Polyak average
    policy_average_tau keeps; BBF acts with its EMA target, target_action_selection). Unlike eval_policy this
    changes the data, so the run's training is no longer the online-acting run's."""
    augment_pad: int = 0
    """Random-shift augmentation of every sampled batch (DrQ, Kostrikov et al. 2020; DrQ(eps), Agarwal et al. 2021):
    obs_tm1 and obs_t, each with its own shifts, are edge-padded by this many pixels and cropped back to screen_size
    at an offset uniform on 0..2*augment_pad per axis, one per stack, shared by its frames (0 = off). DrQ pads 4 at
    84x84; 2 is the same fraction of a 42x42 frame."""

    # --- exploration -----------------------------------------------------------
    eps_schedule: EpsSchedule = "linear"
    """linear: anneal over eps_decay_env_steps; per-episode: multiply by eps_decay_factor per finished episode
    (report)."""
    eps_start: float = 1.0
    """Initial exploration rate (after warm-up, which is uniformly random)."""
    eps_end: float = 0.01
    """Final exploration rate."""
    eps_decay_env_steps: int = 150_000
    """Linear schedule: agent steps (after warm-up) to go from eps_start to eps_end."""
    eps_decay_factor: float = 0.995
    """Per-episode schedule: eps <- max(eps_end, eps * factor) after each training episode."""

    # --- evaluation, logging, checkpoints ---------------------------------------
    eval_every_env_steps: Annotated[int, tyro.conf.arg(aliases=("--eval-every",))] = 50_000
    """Evaluate on separate envs (no life-loss terminals) every this many agent steps (0 = never)."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    eval_eps: float = 0.01
    """Exploration rate during evaluation."""
    eval_seeds: Literal["shared", "per_run"] = "shared"
    """The games each evaluation plays. shared: those of its agent step, the same in every run (env seeds and
    no-op draws from SHARED_EVAL_SEED + the agent step), so two runs' evaluations at one step play the same games
    and a paired comparison of recipes (studies/compare.py) differs by the recipes, not the games; per_run: from
    seed + 100,000 + the iteration, the rule before this field, which runs saved without it keep on resume."""
    eval_policy: PolicyNet = "online"
    """The net evaluated, whose best evaluation is kept in RUN_DIR/best and which `jax_ddqn.evaluate` plays: online
    (the net training learns) or averaged (the Polyak average policy_average_tau keeps)."""
    second_eval_eps: float | None = None
    """Also evaluate at every evaluation under a second protocol at this exploration rate (e.g. 0.05, as the Nature
    DQN and CleanRL evaluate), logged as kind "eval2" (None = no second evaluation; best/ follows the first)."""
    second_eval_sticky_action_prob: float = 0.25
    """Sticky-action probability of the second evaluation (0.25: Machado et al. 2018, ALE v5, Dopamine)."""
    second_eval_policy: PolicyNet = "online"
    """The net the second evaluation plays (as eval_policy): with eval_policy online and the same eps, the two
    evaluations compare the online net and its average on the same games."""
    log_every_env_steps: int = 5_000
    """Write learner metrics every this many agent steps."""
    checkpoint_every_env_steps: Annotated[int, tyro.conf.arg(aliases=("--checkpoint-every",))] = 50_000
    """Checkpoint every this many agent steps (and always at the end)."""
    checkpoint_buffer: bool = True
    """Also save the replay buffer (capacity x about 1.8 kB at 42x42, 7 kB at 84x84), so a resumed run goes on
    learning at once instead of refilling warmup_env_steps with no updates (acting at the run's epsilon then)."""
    stop_on_nonfinite: bool = True
    """Stop with the last good checkpoint kept when the loss or Q turns NaN/inf (else skip and go on)."""
    progress: bool = True
    """Show a live progress bar."""

    def __post_init__(self) -> None:
        # An unset crop becomes the game's here, so config.json and every consumer see concrete rows. Note that
        # dataclasses.replace(c, game=...) keeps the resolved crop; pass crop_top=None, crop_bottom=None to re-resolve.
        for name, rows in zip(CROP_FIELDS, game_crop(self.game)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, rows)
        validate(self)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (self.frame_stack, self.screen_size, self.screen_size)


class ConfigError(Exception):
    """An impossible or inconsistent setting, named by its field."""


def _require(ok: bool, field: str, value, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"invalid {field}={value!r}: {allowed}")


def validate(c: Config) -> None:
    """Fail before any work starts, naming the field and what is allowed."""
    _require(c.preset in PRESET_NAMES, "preset", c.preset, allowed_presets(c.preset))
    _require(c.architecture in ARCHITECTURES, "architecture", c.architecture, f"must be one of {ARCHITECTURES}")
    _require(c.conv_impl in CONV_IMPLS, "conv_impl", c.conv_impl, f"must be one of {CONV_IMPLS}")
    _require(
        not (c.layer_norm and c.architecture == "impala"),
        "layer_norm",
        c.layer_norm,
        "must be off with architecture='impala' (its residual torso has no LayerNorm placement built)",
    )
    _require(c.eps_schedule in EPS_SCHEDULES, "eps_schedule", c.eps_schedule, f"must be one of {EPS_SCHEDULES}")
    _require(c.loop in LOOPS, "loop", c.loop, f"must be one of {LOOPS}")
    _require(c.target in TARGET_RULES, "target", c.target, f"must be one of {TARGET_RULES}")
    _require(c.head in HEADS, "head", c.head, f"must be one of {HEADS}")
    _require(
        c.head == "scalar" or c.target in ("double", "max"),
        "target",
        c.target,
        f"must be 'double' or 'max' with head={c.head!r} (Munchausen targets are built for the scalar head only)",
    )
    _require(
        math.isfinite(c.hl_gauss_min) and math.isfinite(c.hl_gauss_max) and c.hl_gauss_min < c.hl_gauss_max,
        "hl_gauss_max",
        c.hl_gauss_max,
        f"must be finite and above hl_gauss_min={c.hl_gauss_min}, itself finite (the histogram's support)",
    )
    for name in ("act_policy", "eval_policy", "second_eval_policy"):
        _require(getattr(c, name) in POLICY_NETS, name, getattr(c, name), f"must be one of {POLICY_NETS}")
    _require(c.num_seeds >= 1, "num_seeds", c.num_seeds, "must be >= 1")
    _require(
        c.num_seeds == 1 or c.loop == "compiled",
        "num_seeds",
        c.num_seeds,
        "must be 1 with loop='host' (seeds share one compiled program; use --loop compiled)",
    )
    _require(c.num_devices >= 1, "num_devices", c.num_devices, "must be >= 1")
    _require(
        c.num_devices == 1 or c.loop == "compiled",
        "num_devices",
        c.num_devices,
        "must be 1 with loop='host' (the devices each run the compiled chunk; use --loop compiled)",
    )
    _require(
        c.num_devices == 1 or c.num_seeds == 1,
        "num_devices",
        c.num_devices,
        f"must be 1 with num_seeds={c.num_seeds} (seeds on several devices are not built)",
    )
    if c.loop == "compiled":
        # Per-episode epsilon depends on episodes ending mid-chunk; XLA's convolutions crawl inside a scan.
        _require(
            c.eps_schedule == "linear",
            "eps_schedule",
            c.eps_schedule,
            "must be 'linear' with loop='compiled' (use --loop host for it)",
        )
        _require(
            c.conv_impl == "im2col",
            "conv_impl",
            c.conv_impl,
            "must be 'im2col' with loop='compiled' (use --loop host for it)",
        )
    for name in (
        "total_env_steps",
        "num_envs",
        "num_env_threads",
        "frame_stack",
        "frame_skip",
        "replay_capacity",
        "batch_size",
        "lr_decay_every_updates",
        "env_steps_per_update",
        "updates_per_env_step",
        "target_update_every_updates",
        "eval_episodes",
        "log_every_env_steps",
        "max_episode_frames",
        "n_step",
        "num_quantiles",
        "hl_gauss_bins",
    ):
        _require(getattr(c, name) > 0, name, getattr(c, name), "must be > 0")
    for name in (
        "noop_max",
        "warmup_env_steps",
        "eps_decay_env_steps",
        "eval_every_env_steps",
        "checkpoint_every_env_steps",
        "target_hard_copy_every_updates",
        "reset_every_updates",
        "anneal_horizon_updates",
    ):
        _require(getattr(c, name) >= 0, name, getattr(c, name), "must be >= 0")
    for name in CROP_FIELDS:
        _require(
            isinstance(getattr(c, name), int) and getattr(c, name) >= 0,
            name,
            getattr(c, name),
            "must be an int >= 0 (or unset for the game's)",
        )
    # The larger crop is named: `--crop-top 300` on Pong is about crop_top, not the game's crop_bottom of 16.
    name, other = ("crop_top", "crop_bottom") if c.crop_top > c.crop_bottom else ("crop_bottom", "crop_top")
    _require(
        NATIVE_HEIGHT - c.crop_top - c.crop_bottom >= MIN_KEPT_ROWS,
        name,
        getattr(c, name),
        f"crop_top + crop_bottom must leave at least {MIN_KEPT_ROWS} of the {NATIVE_HEIGHT} native rows, so "
        f"{name} <= {max(NATIVE_HEIGHT - MIN_KEPT_ROWS - getattr(c, other), 0)} with {other}={getattr(c, other)}",
    )
    _require(c.screen_size >= 36, "screen_size", c.screen_size, "must be >= 36 (the conv stack needs it)")
    _require(0.0 <= c.gamma <= 1.0, "gamma", c.gamma, "must be in [0, 1]")
    _require(0.0 < c.target_tau <= 1.0, "target_tau", c.target_tau, "must be in (0, 1]")
    for name in ("learning_rate", "adam_eps", "max_grad_norm", "huber_delta", "quantile_kappa", "hl_gauss_sigma_ratio"):
        v = getattr(c, name)
        _require(math.isfinite(v) and v > 0, name, v, "must be a finite number > 0")
    _require(0.0 < c.lr_decay_factor <= 1.0, "lr_decay_factor", c.lr_decay_factor, "must be in (0, 1]")
    _require(
        math.isfinite(c.noisy_sigma0) and c.noisy_sigma0 > 0,
        "noisy_sigma0",
        c.noisy_sigma0,
        "must be a finite number > 0",
    )
    _require(
        math.isfinite(c.per_alpha) and c.per_alpha >= 0,
        "per_alpha",
        c.per_alpha,
        "must be a finite number >= 0 (0 = uniform replay)",
    )
    _require(0.0 <= c.munchausen_alpha <= 1.0, "munchausen_alpha", c.munchausen_alpha, "must be in [0, 1]")
    _require(
        math.isfinite(c.munchausen_tau) and c.munchausen_tau > 0,
        "munchausen_tau",
        c.munchausen_tau,
        "must be a finite number > 0",
    )
    _require(0.0 <= c.reset_shrink <= 1.0, "reset_shrink", c.reset_shrink, "must be in [0, 1]")
    _require(
        c.reset_every_updates == 0 or c.lr_decay_factor == 1.0,
        "reset_every_updates",
        c.reset_every_updates,
        f"must be 0 with lr_decay_factor={c.lr_decay_factor} (a reset restarts the optimizer and its learning-rate "
        "schedule; keep the rate constant with resets)",
    )
    if c.adam_restart_on_sync:
        _require(
            c.target_tau == 1.0 or c.target_hard_copy_every_updates > 0,
            "adam_restart_on_sync",
            c.adam_restart_on_sync,
            f"needs a hard copy to restart at: target_tau=1 or target_hard_copy_every_updates > 0 (target_tau is "
            f"{c.target_tau}, target_hard_copy_every_updates 0)",
        )
        _require(
            c.lr_decay_factor == 1.0,
            "adam_restart_on_sync",
            c.adam_restart_on_sync,
            f"needs lr_decay_factor=1 (it is {c.lr_decay_factor}): a restart rebuilds the optimizer state and with "
            "it the learning-rate schedule's count",
        )
    if c.anneal_horizon_updates:
        _require(
            c.anneal_n_step_from >= c.n_step,
            "anneal_n_step_from",
            c.anneal_n_step_from,
            f"must be >= n_step={c.n_step} (the horizon anneals from it down to n_step)",
        )
        _require(
            c.gamma < 1.0,
            "gamma",
            c.gamma,
            "must be < 1 with anneal_horizon_updates (1 - gamma is annealed on a log scale)",
        )
        _require(
            0.0 < c.anneal_gamma_from <= c.gamma,
            "anneal_gamma_from",
            c.anneal_gamma_from,
            f"must be in (0, gamma={c.gamma}] (the discount anneals from it up to gamma)",
        )
    _require(0.0 <= c.policy_average_tau < 1.0, "policy_average_tau", c.policy_average_tau, "must be in [0, 1)")
    played = (c.act_policy, c.eval_policy) + ((c.second_eval_policy,) if c.second_eval_eps is not None else ())
    if c.policy_average_tau:
        _require(
            "averaged" in played,
            "policy_average_tau",
            c.policy_average_tau,
            "must be 0 unless the average is played (act_policy, eval_policy or second_eval_policy averaged, the "
            "second with second_eval_eps set): nothing else reads it",
        )
    for name in ("act_policy", "eval_policy", "second_eval_policy"):
        _require(
            getattr(c, name) == "online" or c.policy_average_tau > 0,
            name,
            getattr(c, name),
            "can be averaged only with policy_average_tau > 0 (no average is kept without it)",
        )
    _require(0.0 <= c.per_beta_start <= 1.0, "per_beta_start", c.per_beta_start, "must be in [0, 1]")
    _require(math.isfinite(c.per_eps) and c.per_eps > 0, "per_eps", c.per_eps, "must be a finite number > 0")
    _require(
        isinstance(c.augment_pad, int) and 0 <= c.augment_pad < c.screen_size,
        "augment_pad",
        c.augment_pad,
        f"must be an int in [0, screen_size={c.screen_size}) (0 = no augmentation)",
    )
    _require(0.0 <= c.sticky_action_prob < 1.0, "sticky_action_prob", c.sticky_action_prob, "must be in [0, 1)")
    if c.second_eval_eps is not None:
        _require(0.0 <= c.second_eval_eps <= 1.0, "second_eval_eps", c.second_eval_eps, "must be in [0, 1] (or unset)")
    _require(
        0.0 <= c.second_eval_sticky_action_prob < 1.0,
        "second_eval_sticky_action_prob",
        c.second_eval_sticky_action_prob,
        "must be in [0, 1)",
    )
    for name in ("eps_start", "eps_end", "eval_eps"):
        _require(0.0 <= getattr(c, name) <= 1.0, name, getattr(c, name), "must be in [0, 1]")
    _require(c.eps_end <= c.eps_start, "eps_end", c.eps_end, f"must be <= eps_start={c.eps_start}")
    _require(0.0 < c.eps_decay_factor <= 1.0, "eps_decay_factor", c.eps_decay_factor, "must be in (0, 1]")
    _require(
        c.replay_capacity % c.num_envs == 0,
        "replay_capacity",
        c.replay_capacity,
        f"must be a multiple of num_envs={c.num_envs} (each env owns an equal lane)",
    )
    slots_per_lane = c.replay_capacity // c.num_envs
    need = c.frame_stack + window_steps(c) + 1
    _require(
        slots_per_lane >= need,
        "replay_capacity",
        c.replay_capacity,
        f"must leave each of the {c.num_envs} lanes at least frame_stack+n_step+1={need} slots (n_step the "
        "longest window, anneal_n_step_from with anneal_horizon_updates)",
    )
    _require(
        c.warmup_env_steps <= c.replay_capacity,
        "warmup_env_steps",
        c.warmup_env_steps,
        f"must be <= replay_capacity={c.replay_capacity}",
    )
    # Each lane must hold a few valid transitions per sampled batch before learning starts.
    _require(
        c.batch_size <= max(c.warmup_env_steps, c.num_envs * (c.frame_stack + 2)),
        "batch_size",
        c.batch_size,
        f"must be <= warmup_env_steps={c.warmup_env_steps}",
    )
    _require(
        c.num_envs % c.env_steps_per_update == 0 or c.env_steps_per_update % c.num_envs == 0,
        "env_steps_per_update",
        c.env_steps_per_update,
        f"must divide num_envs={c.num_envs} or be a multiple of it (one env step moves all envs)",
    )
    _require(
        c.updates_per_env_step == 1 or c.env_steps_per_update == 1,
        "updates_per_env_step",
        c.updates_per_env_step,
        f"must be 1 when env_steps_per_update={c.env_steps_per_update} > 1 (set one side of the replay ratio)",
    )


def updates_per_iteration(c: Config) -> tuple[int, int]:
    """(updates per learning call, env iterations between calls) for the replay ratio."""
    if c.num_envs >= c.env_steps_per_update:
        return c.num_envs * c.updates_per_env_step // c.env_steps_per_update, 1
    return 1, c.env_steps_per_update // c.num_envs


def window_steps(c: Config) -> int:
    """The most steps a sampled n-step window spans: n_step, or the anneal's first n when the horizon anneals."""
    return max(c.n_step, c.anneal_n_step_from) if c.anneal_horizon_updates else c.n_step


def env_steps_per_iteration(c: Config) -> int:
    """Agent steps one loop iteration takes: every lane of every device steps once."""
    return c.num_envs * c.num_devices


def default_run_dir(c: Config) -> str:
    seeds = f"s{c.seed}" if c.num_seeds == 1 else f"s{c.seed}-{c.seed + c.num_seeds - 1}"
    return c.run_dir or f"runs/{c.game}-{c.preset}-{seeds}"


def seed_configs(c: Config) -> list[Config]:
    """The single-seed runs a `num_seeds` run trains side by side: seed k's is `c` with seed=k, in RUN_DIR/s<k>."""
    top = default_run_dir(c)
    return [
        dataclasses.replace(c, seed=seed, num_seeds=1, run_dir=f"{top}/s{seed}")
        for seed in range(c.seed, c.seed + c.num_seeds)
    ]


PRESETS: dict[str, dict] = {
    # Pure Double DQN (one-step targets) tuned for fast Pong on 2 CPU cores (studies/pong_tuning/README.md, run
    # tuneJ): the field defaults above, the crop the game's (GAME_CROPS). Named `default` until `fast` became the
    # preset train.py runs (RENAMED_PRESETS). The other presets name every field they take from elsewhere, network
    # and crop included.
    "ddqn": {},
    # `ddqn` with 3-step returns and epsilon annealed over 50k agent steps instead of 150k: the extensions study's
    # fastest candidate to a first evaluation >= 18 over three seeds (runs fast-s0..2), and the preset train.py
    # runs (DEFAULT_PRESET). Its figures are on studies/extensions/README.md and the results index, studies/results.md.
    "fast": dict(n_step=3, eps_decay_env_steps=50_000),
    # The report's code listing (what actually ran), not its text; gamma is unset there, 0.99 here.
    "seed": dict(
        architecture="nature",
        crop_top=0,
        crop_bottom=0,
        replay_capacity=50_000,
        batch_size=32,
        learning_rate=2.5e-4,
        lr_decay_every_updates=5000,
        lr_decay_factor=0.95,
        env_steps_per_update=4,
        target_tau=0.01,
        target_update_every_updates=1,
        target_hard_copy_every_updates=1000,
        eps_schedule="per-episode",
        eps_decay_factor=0.995,
        adam_eps=1e-8,
        num_envs=8,
        loop="host",  # per-episode epsilon needs the host loop
    ),
    # CleanRL's dqn_atari settings, for like-for-like speed comparisons.
    "cleanrl": dict(
        architecture="nature",
        crop_top=0,
        crop_bottom=0,
        screen_size=84,
        replay_capacity=1_000_000,
        batch_size=32,
        learning_rate=1e-4,
        adam_eps=1e-8,
        env_steps_per_update=4,
        target_tau=1.0,
        target_update_every_updates=250,
        warmup_env_steps=80_000,
        eps_decay_env_steps=1_000_000,
        num_envs=4,
        total_env_steps=10_000_000,
        checkpoint_buffer=False,  # 1M transitions at 84x84 are 6.6 GiB per checkpoint
    ),
    # Seconds-scale runs for tests and notebooks.
    "tiny": dict(
        architecture="tiny",
        crop_top=0,
        crop_bottom=0,
        num_envs=4,
        env_steps_per_update=4,
        replay_capacity=4_000,
        warmup_env_steps=256,
        batch_size=16,
        total_env_steps=2_000,
        eps_decay_env_steps=1_000,
        target_update_every_updates=50,
        eval_every_env_steps=0,
        eval_episodes=2,
        log_every_env_steps=500,
        checkpoint_every_env_steps=1_000,
        max_episode_frames=2_000,
    ),
}
PRESET_NAMES = tuple(PRESETS)
# What `python train.py` runs without --preset: of the recipes measured over three seeds to 300k agent steps, the one
# whose median first evaluation >= 18 came soonest in agent steps (no two recipes' minutes were measured side by
# side on one machine: the results index gives each run's ms per agent step with its CPU model). Its figures against
# the data-efficient targets are on the results index
# (studies/results.md, "python train.py against the data-efficient targets"); the recipes screened to replace it are
# on studies/data_efficient/README.md.
DEFAULT_PRESET = "fast"
# Old preset names, each with its present one: saved configs (config.json, meta.json) that hold the old name load as
# the new one (the preset's fields are saved beside it, so nothing else changes); the CLI refuses the old name, naming
# the new one.
RENAMED_PRESETS = {"default": "ddqn"}


def present_name(name: str) -> str:
    """A preset's present name: itself, or what a renamed one is called now (for saved configs and results)."""
    return RENAMED_PRESETS.get(name, name)


def allowed_presets(name: str) -> str:
    """What an unknown preset name's error says is allowed (and what an old name is now called)."""
    renamed = f"preset {name!r} is now named {RENAMED_PRESETS[name]!r}; " if name in RENAMED_PRESETS else ""
    return f"{renamed}must be one of {PRESET_NAMES}"


def preset(name: str, **overrides) -> Config:
    """The named preset, with field overrides; raises ConfigError for unknown names or fields."""
    if name not in PRESETS:
        raise ConfigError(f"invalid preset={name!r}: {allowed_presets(name)}")
    fields = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ConfigError(f"unknown config field(s) {unknown}")
    return Config(**{"preset": name, **PRESETS[name], **overrides})


def cli_default(name: str) -> Config:
    """`preset(name)` as the CLI's defaults: its crop fields as the preset names them (None: the game's), so that
    `--game` picks the crop unless `--crop-top`/`--crop-bottom` is given. Only for tyro's `default=`: the config
    the CLI builds from it resolves (and validates) in `__post_init__`."""
    c = preset(name)
    unresolved = copy.copy(c)  # copy.copy skips __init__, so nothing re-resolves the crop
    for field in CROP_FIELDS:
        object.__setattr__(unresolved, field, PRESETS[name].get(field))
    return unresolved


def to_dict(c: Config) -> dict:
    return dataclasses.asdict(c)


# Fields that old config.json and meta.json files still hold, each with the one value the code now always uses, so
# those run directories (pretrained/pong, the studies' runs) still resume and evaluate.
RETIRED_FIELDS: dict[str, object] = {
    # bfloat16 layers made the update slower on the 2-core CPU, so the option went (docs/design.md).
    "compute_dtype": "float32",
}


# Fields added after runs were saved without them, each with the value those runs ran: a saved config that lacks
# one loads with it, so a run resumes as it started (a new run gets the field's default).
ADDED_FIELDS: dict[str, object] = {
    "eval_seeds": "per_run",
}


def from_dict(d: dict) -> Config:
    """A saved config (config.json, a checkpoint's meta.json): keys that name no field are dropped, a retired
    field must hold the value the code now always uses, and a renamed preset loads as its present name."""
    for name, kept in RETIRED_FIELDS.items():
        if name in d and d[name] != kept:
            raise ConfigError(f"invalid {name}={d[name]!r}: the option was removed; the code runs {name}={kept!r}")
    fields = {f.name for f in dataclasses.fields(Config)}
    kept = {**ADDED_FIELDS, **{k: v for k, v in d.items() if k in fields}}
    if "preset" in kept:
        kept["preset"] = present_name(kept["preset"])
    return Config(**kept)
