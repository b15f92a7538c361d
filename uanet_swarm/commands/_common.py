"""Helpers shared by subcommands: the ``--env key=value`` option and its parser."""

from __future__ import annotations

import argparse
import shlex
import sys
from typing import Any


def add_env_option(parser: argparse.ArgumentParser) -> None:
    """``--env key=value`` (repeatable): env settings, the fields of ``EnvConfig``."""
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="env setting, repeatable, e.g. --env n_nodes=30 --env "
                             "comm_range=5.5 --env continuous=true")


def parse_env_overrides(items: list[str]) -> dict[str, Any]:
    """``["n_nodes=30", "continuous=true"]`` -> ``{"n_nodes": 30, "continuous": True}``.

    Values become an int, then a float, then a bool (``true``/``false``), then None
    (``none``), else stay a string. Raises ``ValueError`` naming the first bad item.
    """
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ValueError(f"bad --env item {item!r}: expected key=value")
        if key in overrides:
            raise ValueError(f"bad --env item {item!r}: {key!r} given twice")
        overrides[key] = _convert(raw.strip())
    return overrides


def _convert(raw: str) -> Any:
    for kind in (int, float):
        try:
            return kind(raw)
        except ValueError:
            pass
    lowered = raw.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    return raw


def command_line() -> str:
    """This process's ``uanet-swarm ...`` invocation, shell-quoted (recorded in sidecars)."""
    return "uanet-swarm " + " ".join(shlex.quote(a) for a in sys.argv[1:])
