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
    from haskond.config import Config

    d = Config()  # the documented defaults, which a flag or the config replaces

    def key(path: str, default: object) -> str:
        return f"(config {path}; default: the config's, else {default!r})"

    r.add_argument(
        "--config",
        metavar="FILE",
        help="TOML config (docs/config.md; default: none, the documented defaults)",
    )
    r.add_argument(
        "--serial",
        metavar="PORT",
        help=f"DSK port, path or pyserial URL {key('serial.port', d.serial.port)}",
    )
    r.add_argument(
        "--iface",
        metavar="IF",
        help=f"WiFi interface to scan, '' = no scans {key('wifi.iface', d.wifi.iface)}",
    )
    r.add_argument(
        "--map",
        metavar="FILE",
        help="radio map JSON file; replaces a configured map.mongo_uri (config map.file; "
        "default: the config's, which must name a map source)",
    )
    r.add_argument(
        "--mqtt",
        metavar="URL",
        help=f"broker, mqtt://[user@]host[:port] or mqtts://... {key('mqtt.url', d.mqtt.url)}",
    )
    r.add_argument("--robot", metavar="ID", help=f"robot id {key('robot.id', d.robot.id)}")
    r.add_argument(
        "--state-dir",
        metavar="DIR",
        help=f"where the last pose is kept {key('state.dir', d.state.dir)}",
    )
    r.add_argument(
        "--record",
        metavar="FILE",
        help="record the consumed events to this session log (config record.file; "
        "default: the config's, else no recording)",
    )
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
        "log.level": _level_name(args),
    }
    if args.map is not None:
        over["map.mongo_uri"] = ""  # --map FILE replaces a configured MongoDB source
    return over


def _level_name(args: argparse.Namespace) -> str | None:
    """``--log-level`` / ``-v`` as the config's ``log.level`` (they override it)."""
    return "debug" if args.verbose else args.log_level


def run(args: argparse.Namespace) -> int:
    import os

    from haskond.errors import ConfigError, HaskondError
    from haskond.service import Notifier, setup_logging

    overrides = _run_overrides(args)
    try:
        cfg = load_config(args.config, overrides)
    except (HaskondError, OSError) as err:
        print(f"haskond run: error: {err}", file=sys.stderr)
        return 2
    setup_logging("haskond", getattr(logging, cfg.log.level.upper()))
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
        # 2: the configuration is wrong (the unit does not restart for it); 1: anything else
        return 2 if isinstance(err, ConfigError) else 1
