"""The docs describe what the code has."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from uanet_swarm import EnvConfig

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_every_env_setting_is_documented():
    text = (DOCS / "environment.md").read_text()
    missing = [f.name for f in fields(EnvConfig) if f"| `{f.name}` |" not in text]
    assert not missing, f"docs/environment.md lacks {missing}"
