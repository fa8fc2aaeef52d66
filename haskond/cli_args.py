"""Argument types shared by the ``haskond`` command families (``haskond.cli``).

[IO] part of the command line: argparse value parsers, raising ``ArgumentTypeError`` with a
one-line message that argparse prints (exit 2).
"""

from __future__ import annotations

import argparse
from typing import TypeAlias

Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"
"""What ``add_parser(sub)`` of a command family receives."""


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1: {value}")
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
