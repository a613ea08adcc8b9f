"""The house and the lab stay apart: the package's tests import neither the studies nor the benchmarks (the lab's
own tests live in studies/tests/), and the package imports neither."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_roots(path: Path) -> set[str]:
    """The top-level names a Python file imports, and the files it loads by path ("benchmarks/...")."""
    tree = ast.parse(path.read_text())
    roots = {
        alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names
    }
    roots |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    loaded = {
        node.value.split("/")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.endswith(".py")
    }
    return roots | loaded


@pytest.mark.parametrize("folder", ["tests", "jax_ddqn"])
def test_the_package_and_its_tests_import_no_lab_code(folder):
    offenders = {
        str(p.relative_to(ROOT)): sorted(imported_roots(p) & {"studies", "benchmarks"})
        for p in sorted((ROOT / folder).glob("*.py"))
    }
    assert not {p: names for p, names in offenders.items() if names}


def test_the_check_sees_an_import_of_the_lab(tmp_path):
    planted = tmp_path / "t.py"
    planted.write_text("from studies import rundata\nspec = 'benchmarks/study.py'\n")
    assert imported_roots(planted) == {"studies", "benchmarks"}
