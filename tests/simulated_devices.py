"""Run a test module's multi-device program in a subprocess on simulated CPU devices.

JAX fixes its device count when its backend starts, and the rest of the suite runs in this process on one device,
so a test that needs D devices runs its program as `python -m MODULE OUT` with XLA asked for D host devices; the
program saves what it computed under OUT and the tests compare that in numpy.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_on_simulated_devices(module: str, out: Path, devices: int, timeout_s: float = 600) -> None:
    """`python -m module out` on `devices` simulated CPU devices; fails with the tail of its stderr."""
    env = {
        **os.environ,
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
        "JAX_PLATFORMS": "cpu",
        # rbg rather than threefry keys: XLA:CPU took ~10 s of CPU to compile threefry's network init and ~3 s for
        # rbg's, and nothing these programs check depends on which generator draws the numbers (every key is derived
        # the same way on the devices and in the reference).
        "JAX_DEFAULT_PRNG_IMPL": "rbg",
    }
    proc = subprocess.run(
        [sys.executable, "-m", module, str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-6000:]
