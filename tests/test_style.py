"""The code follows its own rules: ruff's lint set and mypy's types (pyproject.toml)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    pytest.importorskip("ruff")
    run = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=ROOT,
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr


def test_mypy_finds_nothing(monkeypatch):
    """Library, benchmarks and examples type-check (about 1 min without mypy's cache)."""
    api = pytest.importorskip("mypy.api")
    monkeypatch.chdir(ROOT)  # the config's `files` are relative to the working directory
    out, err, status = api.run(["--config-file", "pyproject.toml"])
    assert status == 0, out + err
