"""The compiled loop's chunk copies no whole replay buffer: XLA's optimized program for it (benchmarks/buffer_copies.py)
has no `copy` of the frames array, for uniform and prioritized replay. A `lax.cond` around the add, or around the
whole step, made two per env step (17.6 MB each at `fast`'s 10k transitions); timed side by side at 100k on a Zen 5
they cost no measurable time (benchmarks/results/buffer-copies-100000.json):
this keeps the program plain, not fast."""

from __future__ import annotations

import pytest

from benchmarks.buffer_copies import frame_copies
from jax_ddqn.config import preset


@pytest.mark.parametrize("per_alpha", [0.0, 0.6])
def test_the_compiled_chunk_copies_no_replay_frames(per_alpha):
    """Catches: `replay.add` back under `lax.cond(add_prev)`, or the chunk's steps back under `lax.cond(active)`."""
    assert frame_copies(preset("tiny", loop="compiled", per_alpha=per_alpha, progress=False)) == []
