"""The notebooks run top to bottom at small sizes (NOTEBOOK_SMALL=1), and each one draws at least one figure.

Each notebook runs in a fresh `python3` kernel, with the repository root as working directory. The kernelspec's
`python` resolves to this interpreter, so the kernel sees the same installed `jax_ddqn`. The executed copy stays
in memory: the committed notebooks keep no outputs.

The kernel runs with JAX_DISABLE_MOST_OPTIMIZATIONS=1 (XLA's backend optimisation level 0): the notebooks' time at
small sizes is mostly XLA compiling small programs once each (02 builds four learners and differentiates one loss
eagerly), and this test checks that every cell runs and the figures come out, not how fast the compiled code is.
Measured back to back on 2 busy cores: notebook 02 96 -> 64 s, 03 38 -> 27 s. The flag is part of the
compilation-cache key, so the kernel's entries never mix with the other tests' optimised ones.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ["01_environment.ipynb", "02_update_step.ipynb", "03_training_analysis.ipynb"]
IMAGE_TYPES = {"image/png", "image/gif"}


@pytest.mark.parametrize("name", NOTEBOOKS, ids=[n.removesuffix(".ipynb") for n in NOTEBOOKS])
def test_notebook_executes_and_draws(name, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(ROOT / "notebooks" / name, as_version=4)
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    assert not any(cell.outputs or cell.execution_count for cell in code), (
        f"{name} is committed with outputs; clear them"
    )
    assert 'os.environ.get("NOTEBOOK_SMALL"' in code[0].source, "the first code cell must hold the SMALL switch"

    monkeypatch.setenv("NOTEBOOK_SMALL", "1")  # the kernel inherits this process's environment
    monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")  # compile fast: see the module docstring
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}
    )
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError, naming the failing cell, on any error
    print(f"{name}: executed in {time.perf_counter() - start:.1f} s")

    images = [out for cell in code for out in cell.outputs if IMAGE_TYPES & set(out.get("data", {}))]
    assert images, f"{name} produced no image/png or image/gif output"
