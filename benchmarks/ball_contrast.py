"""How much of Breakout's ball survives the resize to the agent's screen, at each screen size.

    python benchmarks/ball_contrast.py [--sizes 42 84] [--frames 60]

breakout-s0 (docs/results/breakout.md) stopped climbing at 42x42 over the full frame, where one input pixel covers
about 4x5 native pixels and the ball is 2x4. This measures the ball's contrast as the agent sees it: ALE's own
grayscale resize (the one training uses, uncropped as Breakout's per-game default is), the paddle held still (NOOP,
FIRE every 10th agent step to serve), and in the band between the bricks and the paddle (native rows 100-185),
where only the ball moves, each frame's largest absolute difference from that band's per-pixel median over the
frames. The native 210x160 frame is the reference. It says how faint the ball is, not whether that limits learning.
"""

from __future__ import annotations

import argparse

import numpy as np
from ale_py.vector_env import AtariVectorEnv

from jax_ddqn.config import NATIVE_HEIGHT, NATIVE_WIDTH

BAND_ROWS = (100, 185)  # native rows below the bricks and above the paddle
NOOP, FIRE = 0, 1


def ball_contrast(height: int, width: int, frames: int) -> float:
    """The median over frames that show the ball of its peak contrast (0-255) over the still background."""
    env = AtariVectorEnv(
        "breakout",
        1,
        img_height=height,
        img_width=width,
        grayscale=True,
        stack_num=1,
        noop_max=0,
        repeat_action_probability=0.0,
        frameskip=4,
    )
    env.reset(seed=0)
    screens = []
    for t in range(frames):
        obs, *_ = env.step(np.array([FIRE if t % 10 == 0 else NOOP]))
        screens.append(obs[0, -1].astype(np.int32))
    env.close()
    lo, hi = (round(row * height / NATIVE_HEIGHT) for row in BAND_ROWS)
    band = np.array(screens)[:, lo:hi]
    peak = np.abs(band - np.median(band, axis=0)).max(axis=(1, 2))
    return float(np.median(peak[peak > 0])) if (peak > 0).any() else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[42, 84], help="square screen sizes to measure")
    parser.add_argument("--frames", type=int, default=60, help="agent steps played per size")
    args = parser.parse_args()
    native = ball_contrast(NATIVE_HEIGHT, NATIVE_WIDTH, args.frames)
    print(f"native {NATIVE_HEIGHT}x{NATIVE_WIDTH}: the ball's median peak contrast {native:.0f} of 255")
    for size in args.sizes:
        contrast = ball_contrast(size, size, args.frames)
        print(f"{size}x{size}: {contrast:.0f} of 255, {contrast / native:.0%} of the native frame's")


if __name__ == "__main__":
    main()
