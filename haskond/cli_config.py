"""``haskond config check``: validate a config as ``haskond run`` would (docs/config.md).

[IO] command line: reads the file, prints the result.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from haskond.cli_args import Subparsers

if TYPE_CHECKING:
    from haskond.config import Config


def add_parser(sub: Subparsers) -> None:
    r = sub.add_parser(
        "config",
        help="configuration tools",
        description="Configuration tools for haskond run (docs/config.md).",
    )
    csub = r.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    c = csub.add_parser(
        "check",
        help="validate a config file (as haskond run would) without starting",
        description="Parse and validate FILE with the HASKOND_* environment, then check "
        "what haskond run would fail on at start-up: the map file exists and is a valid "
        "map, the MQTT password/TLS files are readable, the record and state directories "
        "are writable. Exit 0 when all is well, 2 otherwise with one line naming the key "
        "(or the environment variable that set it) and what is allowed (docs/config.md).",
    )
    c.add_argument("file", metavar="FILE", help="the TOML config file")
    c.add_argument(
        "--show",
        action="store_true",
        help="print the effective config as JSON instead of 'FILE: ok' (default: off)",
    )
    c.add_argument(
        "--syntax-only",
        action="store_true",
        help="check keys, types and ranges only, not the files and directories it names "
        "(for a config meant for another machine; default: off)",
    )
    c.set_defaults(func=run_check)


def run_check(args: argparse.Namespace) -> int:
    import json

    from haskond.config import to_dict
    from haskond.errors import HaskondError
    from haskond.preflight import check_resources

    try:
        cfg = load_config(args.file)
    except (HaskondError, OSError) as err:
        print(f"haskond config check: error: {err}", file=sys.stderr)
        return 2
    try:
        if not args.syntax_only:
            check_resources(cfg)
    except HaskondError as err:
        print(f"haskond config check: error: {args.file}: {err}", file=sys.stderr)
        return 2
    if args.show:
        print(json.dumps(to_dict(cfg), indent=2, sort_keys=True))
    else:
        print(f"{args.file}: ok")
    return 0


def load_config(path: str | None, overrides: dict[str, Any] | None = None) -> Config:
    """The Config of the file at ``path`` (none: flags and defaults only), the HASKOND_*
    environment and ``overrides``; ConfigError or OSError."""
    import os

    from haskond.config import parse_config
    from haskond.errors import ConfigError

    try:
        text = Path(path).read_text(encoding="utf-8") if path else ""
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start})") from None
    return parse_config(text, os.environ, overrides, name=path or "<flags>")
