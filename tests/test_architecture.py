"""The layers of docs/architecture.md: the import-linter contracts of pyproject.toml, and at run time the
promise that the torch-free modules (the service's forms, run directories, the job queue) never load torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept() -> None:
    lint = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run(
        [str(lint), "--no-cache"], capture_output=True, text=True, cwd=ROOT, timeout=240, check=False
    )
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


@pytest.mark.parametrize(
    "module",
    [
        "training.config",
        "training.kinds",
        "training.launch",
        "training.rundir",
        "training.policy.config",
        "unit_collect.app.cli",
        "unit_collect.app.jobs",
        "unit_collect.app.jobs.settings",
        "unit_collect.app.service.app",
    ],
)
def test_torch_free_modules_do_not_load_torch(module: str) -> None:
    code = f"import sys, importlib; importlib.import_module({module!r}); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False", f"importing {module} loaded torch"
