"""Learning curves of run directories: evaluation mean +- std and rolling training scores, per agent step and minute.

    python -m jax_ddqn.plot RUN_DIR [RUN_DIR ...] --out curve.png [--hlines 18 20] [--title TEXT]

Reads only metrics.jsonl, so it draws a run while it trains. Needs matplotlib: the plot extra
(`pip install -e '.[plot]'`), also in dev and notebooks.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import tyro

from jax_ddqn.run_log import METRICS_FILE, read_metrics

FIGSIZE = (11.0, 5.0)  # inches: two panels side by side, the legend below them
DPI = 90


class PlotError(RuntimeError):
    """Nothing to draw, or matplotlib missing."""


def rolling_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each point (fewer at the start), as the loop's rolling100."""
    c = np.cumsum(np.concatenate([[0.0], x]))
    lo = np.maximum(np.arange(1, len(x) + 1) - window, 0)
    return (c[1:] - c[lo]) / (np.arange(1, len(x) + 1) - lo)


def curves(run_dir: str | Path, window: int = 100) -> dict:
    """A run's evaluations and rolling training scores as arrays, each with agent steps and minutes.

    Episode records carry no clock, so their minutes are interpolated from the "train" records' wall_s
    (summed over resumed segments, as the loop writes it)."""
    records = read_metrics(run_dir)
    if not records:
        raise PlotError(f"{run_dir} has no {METRICS_FILE} records (is it a run directory?)")
    evals = [r for r in records if r["kind"] == "eval"]
    second = [r for r in records if r["kind"] == "eval2"]  # a second protocol (config second_eval_eps), if any
    episodes = [r for r in records if r["kind"] == "episode"]
    clock = sorted((r["env_step"], r["wall_s"]) for r in records if r["kind"] == "train" and "wall_s" in r)
    ep_steps = np.array([r["env_step"] for r in episodes], float)
    if clock:
        clock_steps, clock_s = np.array(clock, float).T
        ep_minutes = np.interp(ep_steps, np.concatenate([[0.0], clock_steps]), np.concatenate([[0.0], clock_s])) / 60
    else:
        ep_minutes = np.full(len(episodes), np.nan)
    return dict(
        eval_steps=np.array([e["env_step"] for e in evals], float),
        eval_minutes=np.array([e.get("wall_s", np.nan) for e in evals], float) / 60,
        eval_mean=np.array([e["mean"] for e in evals], float),
        eval_std=np.array([e["std"] for e in evals], float),
        eval2_steps=np.array([e["env_step"] for e in second], float),
        eval2_minutes=np.array([e.get("wall_s", np.nan) for e in second], float) / 60,
        eval2_mean=np.array([e["mean"] for e in second], float),
        eval2_protocol=(f"eps {second[0]['eps']}, sticky p = {second[0]['sticky_action_prob']}" if second else ""),
        episode_steps=ep_steps,
        episode_minutes=ep_minutes,
        episode_rolling=rolling_mean(np.array([r["score"] for r in episodes], float), window),
    )


def _labels(run_dirs: list[Path]) -> list[str]:
    names = [p.name for p in run_dirs]
    return names if len(set(names)) == len(names) else [str(p) for p in run_dirs]


def plot_runs(
    run_dirs, out: str | Path, *, hlines=(), title: str | None = None, window: int = 100, references=()
) -> Path:
    """Draw every run into one PNG at `out`: panel 1 against agent steps, panel 2 against minutes of training.
    Each run is one colour: its evaluation means (line, markers, +- std band), a second protocol's means if it
    ran one (dash-dot, squares), and its training-episode scores (rolling `window`-episode mean, thin). `hlines`
    marks target scores (Pong's 18 and 20, say).
    `references` are (label, agent steps, evaluation means) of runs known only by a summary, drawn black on the
    agent-steps panel alone (their minutes came from another machine, say)."""
    try:
        import matplotlib
    except ImportError as e:
        raise PlotError(
            "plotting needs matplotlib, which `pip install -e .` does not bring: "
            "pip install -e '.[plot]' (or pip install 'matplotlib>=3.8')"
        ) from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    from matplotlib.lines import Line2D

    if window < 1:
        raise PlotError(f"invalid window={window}: must be >= 1 episode")
    run_dirs = [Path(p) for p in run_dirs]
    data = [curves(p, window) for p in run_dirs]
    fig, axes = plt.subplots(1, 2, figsize=FIGSIZE)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"] * len(data)
    for color, d in zip(colors, data):
        for ax, unit in ((axes[0], "steps"), (axes[1], "minutes")):
            if len(d["eval_mean"]):
                x = d[f"eval_{unit}"]
                ax.plot(x, d["eval_mean"], marker="o", ms=3, color=color)
                ax.fill_between(
                    x, d["eval_mean"] - d["eval_std"], d["eval_mean"] + d["eval_std"], color=color, alpha=0.2, lw=0
                )
            if len(d["eval2_mean"]):
                ax.plot(d[f"eval2_{unit}"], d["eval2_mean"], marker="s", ms=3, ls="-.", color=color)
            if len(d["episode_rolling"]):
                ax.plot(d[f"episode_{unit}"], d["episode_rolling"], color=color, lw=0.8, alpha=0.6, ls="--")
    for _, steps, means in references:
        axes[0].plot(steps, means, marker="x", ms=4, color="black", lw=1)
    for ax, xlabel in ((axes[0], "agent steps"), (axes[1], "training wall-clock (minutes)")):
        for y in hlines:
            ax.axhline(y, ls=":", c="gray", lw=1)
        ax.xaxis.set_major_formatter(matplotlib.ticker.EngFormatter())
        ax.set_xlabel(xlabel)
        ax.set_ylabel("score")
        ax.grid(alpha=0.3)
    # One legend entry per run (its colour) and one per line style, below both panels: with a dozen runs a
    # legend of every line covered the curves it named.
    key = [Line2D([], [], color=c, lw=2, label=label) for c, label in zip(colors, _labels(run_dirs))]
    key += [
        Line2D([], [], color="black", marker="x", ms=4, lw=1, label=f"{label} (agent steps only)")
        for label, _, _ in references
    ]
    key.append(Line2D([], [], color="gray", marker="o", ms=3, label="evaluation mean (band: +- std)"))
    protocols = sorted({d["eval2_protocol"] for d in data if len(d["eval2_mean"])})
    key += [Line2D([], [], color="gray", marker="s", ms=3, ls="-.", label=f"evaluation mean, {p}") for p in protocols]
    key.append(Line2D([], [], color="gray", lw=0.8, ls="--", label=f"training, rolling {window}-episode mean"))
    columns = min(len(key), 4)
    rows = -(-len(key) // columns)
    fig.legend(handles=key, loc="lower center", ncol=columns, fontsize=7, frameon=False)
    fig.suptitle(title if title is not None else ", ".join(_labels(run_dirs)))
    fig.tight_layout(rect=(0, min(0.045 * rows + 0.02, 0.4), 1, 1))  # room for the legend rows
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


@dataclasses.dataclass
class PlotArgs:
    run_dirs: tyro.conf.Positional[list[str]]
    """Run directories (each with a metrics.jsonl), drawn in one figure."""
    out: str = "curve.png"
    """PNG to write."""
    hlines: list[float] = dataclasses.field(default_factory=list)
    """Scores to mark with dotted lines (e.g. 18 20 for Pong)."""
    title: str | None = None
    """Figure title (default: the run names)."""
    window: int = 100
    """Training episodes in the rolling mean."""


def main(argv: list[str] | None = None) -> Path:
    args = tyro.cli(PlotArgs, args=argv, description=__doc__)
    try:
        out = plot_runs(args.run_dirs, args.out, hlines=args.hlines, title=args.title, window=args.window)
    except PlotError as e:
        raise SystemExit(f"error: {e}") from None
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
