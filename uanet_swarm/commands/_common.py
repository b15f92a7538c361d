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
    """``--env`` items -> env settings (:func:`uanet_swarm.config.parse_key_values`)."""
    from uanet_swarm.config import parse_key_values

    return parse_key_values(items, "--env")


def command_line() -> str:
    """This process's ``uanet-swarm ...`` invocation, shell-quoted (recorded in sidecars)."""
    return "uanet-swarm " + " ".join(shlex.quote(a) for a in sys.argv[1:])
