"""The docs describe what the code has."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest

from uanet_swarm import EnvConfig

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_every_env_setting_is_documented():
    text = (DOCS / "environment.md").read_text()
    missing = [f.name for f in fields(EnvConfig) if f"| `{f.name}` |" not in text]
    assert not missing, f"docs/environment.md lacks {missing}"


def _python_blocks() -> list:
    """The ```python blocks of the README and docs/ that run in seconds: not the ones that
    train (``learn(``) or need a file the reader makes first (their code is in
    ``examples/``, run by tests/test_integrations.py)."""
    import re

    out = []
    for page in [DOCS.parent / "README.md", *sorted(DOCS.glob("*.md"))]:
        text = page.read_text()
        for match in re.finditer(r"```python\n(.*?)```", text, re.S):
            code = match.group(1)
            if "learn(" in code or "ppo_uanet.zip" in code:
                continue
            line = text[:match.start()].count("\n") + 2
            out.append(pytest.param(f"{page.name}:{line}", code, id=f"{page.name}:{line}"))
    return out


@pytest.mark.parametrize("where,code", _python_blocks())
def test_python_snippets_of_the_docs_run_as_written(where, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # snippets that write files (episode.mp4) write here
    monkeypatch.syspath_prepend(str(DOCS.parent))  # as from the repository root
    if "torchrl" in code:
        pytest.importorskip("torchrl")
    exec(compile(code, where, "exec"), {"__name__": "__doc_snippet__"})
