"""Helpers shared by subcommands: the ``--env key=value`` option and its parser, the
episode split, and the count of episodes that start solved."""

from __future__ import annotations

import argparse
import shlex
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


def add_env_option(parser: argparse.ArgumentParser) -> None:
    """``--env key=value`` (repeatable): env settings, the fields of ``EnvConfig``."""
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="env setting, repeatable, e.g. --env n_nodes=30 --env "
                             "comm_range=5.5 --env continuous=true --env lookahead=2,4")


def parse_env_overrides(items: list[str]) -> dict[str, Any]:
    """``--env`` items -> env settings (:func:`uanet_swarm.config.parse_key_values`)."""
    from uanet_swarm.config import parse_key_values

    return parse_key_values(items, "--env")


def split_of(split: str | None, env_settings: dict[str, Any]) -> Any:
    """The episode split of ``--split`` (``split``, None if not given) and ``--env
    split=...``, which is removed from ``env_settings``: ``test`` if neither names one;
    ``ValueError`` if they differ (``--split train contradicts --env split=test``). The
    value is checked later, by ``EnvConfig``."""
    if "split" not in env_settings:
        return split or "test"
    given = env_settings.pop("split")
    if split is not None and given != split:
        raise ValueError(f"--split {split} contradicts --env split={given}")
    return given


@contextmanager
def solved_starts() -> Iterator[list[warnings.WarningMessage]]:
    """Collect the :class:`~uanet_swarm.StartsSolvedWarning` s of the block (one per episode
    that starts solved) instead of printing each, so a command can print their count;
    every other warning goes on as it would have, when it is raised."""
    from uanet_swarm.scenario import StartsSolvedWarning

    found: list[warnings.WarningMessage] = []
    with warnings.catch_warnings():  # restores the filters and showwarning at the end
        shown = warnings.showwarning

        def collect(message: Warning | str, category: type[Warning], filename: str,
                    lineno: int, file: Any = None, line: str | None = None) -> None:
            if issubclass(category, StartsSolvedWarning):
                found.append(warnings.WarningMessage(message, category, filename, lineno))
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.simplefilter("always", StartsSolvedWarning)
        warnings.showwarning = collect
        yield found


def solved_note(found: list[warnings.WarningMessage], episodes: int) -> str:
    """``N of M episodes start solved: no draw gave a start below the threshold``, or
    ``""`` when none did."""
    if not found:
        return ""
    return (f"{len(found)} of {episodes} episodes start solved: no draw gave a start "
            "below the threshold")


def command_line(argv: list[str] | None = None) -> str:
    """The ``uanet-swarm ...`` invocation, shell-quoted (recorded in sidecars): ``argv``
    (the arguments ``uanet_swarm.cli.main`` was given, kept as ``args.argv``), else this
    process's."""
    return "uanet-swarm " + " ".join(shlex.quote(a) for a in (
        sys.argv[1:] if argv is None else argv))


def given_options(args: argparse.Namespace) -> set[str]:
    """The ``dest`` of every option typed on ``args``' command line (not left at its
    default): a resume takes the others from its checkpoint. ``args`` parsed elsewhere
    than by ``uanet_swarm.cli.main`` (no command line kept): every option counts as
    typed, so a resume checks them all."""
    from uanet_swarm.cli import build_parser

    argv = list(getattr(args, "argv", []))
    subparsers = next(a for a in build_parser()._actions
                      if isinstance(a, argparse._SubParsersAction))
    command = subparsers.choices[args.command]
    unset = object()
    dests = {a.dest: None if isinstance(a, argparse._AppendAction) else unset
             for a in command._actions if a.dest is not argparse.SUPPRESS}
    if args.command not in argv:
        return set(dests)
    namespace = argparse.Namespace(**dests)
    command.parse_args(argv[argv.index(args.command) + 1:], namespace=namespace)
    return {k for k in dests if getattr(namespace, k) not in (unset, None)}
