"""``haskond run``: the live daemon (docs/daemon.md).

[IO] command line: prints start-up errors.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from haskond.cli_args import Subparsers
from haskond.cli_config import load_config


def add_parser(sub: Subparsers) -> None:
    r = sub.add_parser(
        "run",
        help="the live daemon: serial + iw -> particle filter -> MQTT poses",
        description="Run the live daemon (docs/daemon.md). Flags override the config's keys "
        "of the same meaning; without --config the documented defaults apply "
        "(docs/config.md) and only the map is required.",
    )
    r.add_argument("--config", metavar="FILE", help="TOML config (docs/config.md)")
    r.add_argument("--serial", metavar="PORT", help="DSK port (serial.port)")
    r.add_argument("--iface", metavar="IF", help="WiFi interface (wifi.iface; '' = no scans)")
    r.add_argument("--map", metavar="FILE", help="radio map JSON file (map.file)")
    r.add_argument("--mqtt", metavar="URL", help="mqtt://[user@]host[:port] or mqtts://...")
    r.add_argument("--robot", metavar="ID", help="robot id (robot.id)")
    r.add_argument("--state-dir", metavar="DIR", help="state directory (state.dir)")
    r.add_argument("--record", metavar="FILE", help="record the consumed events (record.file)")
    r.set_defaults(func=run)


def _run_overrides(args: argparse.Namespace) -> dict[str, Any]:
    over: dict[str, Any] = {
        "serial.port": args.serial,
        "wifi.iface": args.iface,
        "map.file": args.map,
        "mqtt.url": args.mqtt,
        "robot.id": args.robot,
        "state.dir": args.state_dir,
        "record.file": args.record,
    }
    if args.map is not None:
        over["map.mongo_uri"] = ""  # --map FILE replaces a configured MongoDB source
    return over


def run(args: argparse.Namespace) -> int:
    import os

    from haskond.errors import HaskondError
    from haskond.service import Notifier, setup_logging

    overrides = _run_overrides(args)
    try:
        cfg = load_config(args.config, overrides)
    except (HaskondError, OSError) as err:
        print(f"haskond run: error: {err}", file=sys.stderr)
        return 2
    level = getattr(logging, cfg.log.level.upper())
    if args.verbose:
        level = min(level, logging.WARNING - 10 * min(args.verbose, 2))
    setup_logging("haskond", level)
    from haskond.daemon import Daemon

    daemon = Daemon(
        cfg,
        config_path=args.config,
        env=os.environ,
        overrides=overrides,
        notifier=Notifier(),
    )
    try:
        return daemon.run()
    except (HaskondError, OSError) as err:
        logging.getLogger("haskond").error("start-up failed: %s", err)
        print(f"haskond run: error: {err}", file=sys.stderr)
        return 1
