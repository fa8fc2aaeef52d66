"""The ``haskond`` command line: ``haskond.cli:main`` and ``python -m haskond``.

[IO] command line. Subcommands (DESIGN.md, stable): ``replay``, ``record``, ``run``,
``listen``, and the tools ``reload``, ``config``, ``map`` and ``view``. Each family lives in
its own module (``haskond/cli_<family>.py``, ``reloadctl``, ``view.cli``) with
``add_parser(sub)``, which registers its parser(s) and sets ``func`` (``run(args) -> exit
status``) on each; to add a family, write such a module and list it in :data:`FAMILIES`.
Only these modules of haskond print (ruff T20).
"""

from __future__ import annotations

import argparse
import logging
import sys

from haskond import cli_config, cli_listen, cli_map, cli_record, cli_replay, cli_run, reloadctl
from haskond.cli_args import add_common_flags, log_level
from haskond.view import cli as cli_view

FAMILIES = (cli_replay, cli_record, cli_run, reloadctl, cli_listen, cli_config, cli_map, cli_view)
"""The command families, in the order ``haskond --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    p = argparse.ArgumentParser(
        prog="haskond", description="RFKON robot positioning: the haskond command line."
    )
    add_common_flags(p, "haskond")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for family in FAMILIES:
        family.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``haskond`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=log_level(args) or logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        result: int = args.func(args)
    except KeyboardInterrupt:  # Ctrl-C in a long replay or map build: no traceback
        print(f"haskond {args.command}: interrupted", file=sys.stderr)
        return 130
    return result
