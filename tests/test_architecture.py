"""The dependency rules of docs/architecture.md, checked on the source (static imports) and at run time."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(package: str) -> list[tuple[Path, str]]:
    """Every (file, imported module) pair in a package, including imports inside functions."""
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found += [(path, alias.name) for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.append((path, node.module))
    return found


@pytest.mark.parametrize("package", ["hardware", "training"])
def test_hardware_and_training_never_import_the_service(package: str) -> None:
    bad = [(p.relative_to(ROOT), m) for p, m in _imports(package) if m.startswith("unit_collect.service")]
    assert not bad, f"{package} must not import the web service: {bad}"


# The torch-free contracts of training that the core and the service may read (forms, run directories).
TRAINING_CONTRACTS = {"training", "training.config", "training.rundir", "training.policy.config"}


def test_core_imports_only_trainings_torch_free_contracts() -> None:
    core = [
        (p.relative_to(ROOT), m)
        for p, m in _imports("unit_collect")
        if "cli" not in p.parts and m.split(".")[0] == "training" and m not in TRAINING_CONTRACTS
    ]
    assert not core, f"the core package may import only {sorted(TRAINING_CONTRACTS)} of training: {core}"


def test_service_source_never_imports_torch() -> None:
    bad = [
        (p.relative_to(ROOT), m)
        for p, m in _imports("unit_collect/service")
        if m.split(".")[0] == "torch" or m in {"unit_collect.loader"}
    ]
    assert not bad, f"the service launches training as subprocesses and must not import torch: {bad}"


@pytest.mark.parametrize(
    "module",
    ["training.config", "training.rundir", "training.policy.config", "unit_collect.cli", "unit_collect.jobs"],
)
def test_torch_free_modules_do_not_load_torch(module: str) -> None:
    code = f"import sys, importlib; importlib.import_module({module!r}); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False", f"importing {module} loaded torch"
