"""The repository's static checks, run by the suite so they hold by machine: ruff (the rules in
pyproject.toml's [tool.ruff.lint]) and the import contracts (pyproject.toml's [tool.importlinter]:
the layers api -> drivers -> cellcal, and a core that does no I/O but datasets).

Both tools are test dependencies (pyproject.toml's ``test`` extra): a missing tool fails here,
never skips. ``-m checks`` runs only these; ``-m "not checks"`` leaves them out.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# s: a bound on a tool run, not a wait; both take a few seconds on a loaded 2-core machine.
TOOL_TIMEOUT_S = 300.0

pytestmark = pytest.mark.checks


def _tool(name: str) -> str:
    """The console script ``name`` of this interpreter's environment; fails if it is not installed."""
    beside = Path(sys.executable).with_name(name)
    path = str(beside) if beside.exists() else shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is not installed: pip install -e '.[test]' installs it")
    return path


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    # --no-cache: workers running the suite in parallel write no cache into the working tree.
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=TOOL_TIMEOUT_S)


def test_ruff_finds_nothing():
    p = _run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", "."])
    assert p.returncode == 0, f"ruff check . (exit {p.returncode}):\n{p.stdout}{p.stderr}"


def test_import_contracts_are_kept():
    p = _run([_tool("lint-imports"), "--no-cache"])
    assert p.returncode == 0, f"lint-imports (exit {p.returncode}):\n{p.stdout}{p.stderr}"
    assert "0 broken" in p.stdout, p.stdout  # the contracts were read and checked, none broken
