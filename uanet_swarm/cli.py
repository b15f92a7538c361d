"""The ``uanet-swarm`` command line.

Each subcommand lives in its own module under ``uanet_swarm/commands/`` and exposes
``register(subparsers)``; modules named ``plot_*`` register under ``uanet-swarm plot``;
modules named ``_*`` are shared helpers.
A subcommand's ``register`` sets ``func`` on its parser; ``func(args)`` returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from typing import Any

from uanet_swarm import commands


class _Parser(argparse.ArgumentParser):
    """Every option's help ends with its default, unless the help names it already."""

    def add_argument(self, *args: Any, **kwargs: Any) -> argparse.Action:
        action = super().add_argument(*args, **kwargs)
        shown = action.help or ""
        unset = (any(action.default is v for v in (None, False, argparse.SUPPRESS))
                 or action.default == [])  # repeatable / list options start empty
        if (action.option_strings and not unset and action.help is not argparse.SUPPRESS
                and "default" not in shown):
            action.help = (shown + " " if shown else "") + "(default: %(default)s)"
        return action


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="uanet-swarm",
        description="UAV ad-hoc network swarm simulator and planners (DVIN, NSGA-II, exhaustive).",
    )
    from uanet_swarm import __version__

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    plot = sub.add_parser("plot", help="write the paper's figures and other pictures as PNG")
    plot_sub = plot.add_subparsers(dest="plot", required=True, metavar="FIGURE")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue  # shared helpers, not commands
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(plot_sub if info.name.startswith("plot_") else sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run a command: exit status 0, 2 for bad input or a file that cannot be read or
    written, 1 when a planner failed while it played (its error printed, as ``compare``
    reports it), 130 on Ctrl-C, 141 when the reader of its output goes away (``| head``).
    Each is one line on stderr, no traceback; a refused or interrupted command removes
    the output folders it made that are still empty."""
    from policies.base import PolicyError
    from uanet_swarm.paths import folders_removed_on_error

    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what was typed (given_options)
    name = f"plot {args.plot}" if args.command == "plot" else args.command  # as typed
    try:
        with folders_removed_on_error():
            status = int(args.func(args) or 0)
            sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
            return status
    except BrokenPipeError:  # the reader went away (``| head``): stop quietly, as on SIGPIPE
        try:  # the interpreter's last flush then writes nowhere
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass  # stdout is no file (captured)
        return 141
    except (ValueError, OSError) as err:
        print(f"uanet-swarm {name}: error: {_message(err)}", file=sys.stderr)
        return 2
    except PolicyError as err:
        print(f"uanet-swarm {name}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C: one line, not a traceback
        print(f"uanet-swarm {name}: interrupted", file=sys.stderr)
        return 130


def _message(err: Exception) -> str:
    """The error's text; an OS error as the system words it (``[Errno 2] No such file or
    directory: 'x'``) reads ``'x': No such file or directory``."""
    if isinstance(err, OSError) and err.strerror and err.filename is not None:
        return f"{str(err.filename)!r}: {err.strerror}"
    return str(err)


if __name__ == "__main__":
    sys.exit(main())
