"""Argument types shared by the ``haskond`` command families (``haskond.cli``).

[IO] part of the command line: argparse value parsers, raising ``ArgumentTypeError`` with a
one-line message that argparse prints (exit 2).
"""

from __future__ import annotations

import argparse
import logging
from typing import TypeAlias

Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"
"""What ``add_parser(sub)`` of a command family receives."""


LOG_LEVELS = ("debug", "info", "warning", "error")
"""The ``--log-level`` choices of every RFKON command (haskond, sensdug, konsens)."""


def add_common_flags(parser: argparse.ArgumentParser, prog: str) -> None:
    """``--version``, ``--log-level LEVEL`` and ``-v/--verbose`` (= ``--log-level debug``):
    the top-level flags every RFKON command takes, spelled the same everywhere."""
    from haskond import __version__

    parser.add_argument(
        "--version",
        action="version",
        version=f"{prog} {__version__}",
        help="print the version and exit",
    )
    parser.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default=None,
        help="log messages of this level and above to stderr (default: warning; for "
        "'run' the config's log.level)",
    )
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="log everything (= --log-level debug; default: off)",
    )


def log_level(args: argparse.Namespace) -> int | None:
    """The level the common flags ask for (``-v`` wins over ``--log-level``), or None when
    neither was given."""
    if getattr(args, "verbose", 0):
        return logging.DEBUG
    name = getattr(args, "log_level", None)
    return None if name is None else int(getattr(logging, name.upper()))


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1: {value}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (seconds, metres, ...)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be > 0 and finite: {text}")
    return value


def speed(text: str) -> float:
    """A replay speed: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be >= 0 and finite: {text}")
    return value


def unix_time_arg(text: str) -> float:
    """Unix seconds, or an ISO 8601 date/time (UTC when it names no zone)."""
    from haskond.configspec import unix_time

    try:
        return unix_time(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
