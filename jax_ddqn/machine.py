"""The machine a run or benchmark ran on: CPU model, logical cores and the vector/matrix flags XLA can use."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

# The CPU features that change which kernels XLA:CPU emits (and so how fast the same config runs).
FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def _cpuinfo() -> tuple[str, str, set[str]]:
    """(model name, "family/model" numbers, flags) from /proc/cpuinfo's first processor; empty where there is
    none (macOS). VMs of two CPU generations can share one model name ("Intel(R) Xeon(R) Processor @ 2.00GHz"):
    the family/model numbers tell them apart."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "", "", set()
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags = set((fields.get("flags") or fields.get("Features") or "").split())  # x86 / ARM spelling
    numbers = f"{fields['cpu family']}/{fields['model']}" if "cpu family" in fields and "model" in fields else ""
    return fields.get("model name", ""), numbers, flags


def _lscpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return ""
    for line in out.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "Model name":
            return value.strip()
    return ""


def machine_info() -> dict:
    """Read now (not cached), so a run resumed on another machine records that one."""
    model, family_model, flags = _cpuinfo()
    return dict(
        cpu_model=model or _lscpu_model() or platform.processor() or platform.machine(),
        cpu_family_model=family_model,
        arch=platform.machine(),
        logical_cores=os.cpu_count() or 0,
        # What this process may use (taskset, cgroups), which can be fewer than the machine has.
        usable_cores=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 0,
        cpu_flags=[f for f in FLAGS if f in flags],
    )


def describe(machine, cpus: int | None = None) -> str:
    """One line for a results page: a `machine_info()` dict, or the bare string older result files hold."""
    if isinstance(machine, dict):
        flags = " ".join(machine.get("cpu_flags", [])) or "no AVX2/AVX-512/AMX flags"
        return (
            f"{machine['cpu_model']} (family/model {machine.get('cpu_family_model') or '?'}, "
            f"{machine['logical_cores']} logical cores, {flags})"
        )
    return f"{machine} ({cpus} CPUs)" if cpus else str(machine)
