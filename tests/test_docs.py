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


def test_the_record_episode_example_shows_what_it_returns(tmp_path, monkeypatch):
    """docs/rendering.md's commented summary of record_episode is what the call returns
    (FNC rounded as shown; decision times are the machine's, so only their keys)."""
    import ast
    import re

    from uanet_swarm.video import record_episode

    text = (DOCS / "rendering.md").read_text()
    found = re.search(r'summary = record_episode\(\{"split": "test"\}, "fnc-bfs", '
                      r'"episode.mp4", seed=0, fps=4\)\n((?:# .*\n)+)', text)
    assert found, "docs/rendering.md lost its record_episode example"
    shown = ast.literal_eval("".join(line[2:] for line in found.group(1).splitlines())
                             .replace("[...]", "None"))
    monkeypatch.chdir(tmp_path)
    summary = record_episode({"split": "test"}, "fnc-bfs", "episode.mp4", seed=0, fps=4)
    assert set(summary) == set(shown)
    for key in ("policy", "seed", "split", "outcome", "steps", "steps_above", "frames", "path"):
        assert summary[key] == shown[key], key
    for key in ("initial_fnc", "fnc"):
        assert round(summary[key], 2) == shown[key], key
    assert len(summary["fnc_per_step"]) == summary["steps"] + 1
