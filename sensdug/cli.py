"""Console scripts ``sensdug`` (run, survey) and ``konsens`` (serve).

The only printer of the package. Flags override the config file's keys of the same
meaning; without ``--config`` the documented defaults apply (sensdug/config.py). The
``konsens`` parser is built by :func:`konsens_parser` with one sub-command per
function, so further sub-commands (``konsens aps ...``) are added beside ``serve``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import socket
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from haskond.errors import ConfigError

__all__ = ["konsens_main", "konsens_parser", "sensdug_main", "sensdug_parser"]

log = logging.getLogger("sensdug.cli")


def _setup_logging(level: str, identifier: str) -> None:
    """stderr, or journald under systemd: the same :func:`haskond.service.setup_logging`
    as haskond."""
    from haskond.service import setup_logging

    value = getattr(logging, level.upper(), logging.INFO)
    logging.basicConfig(
        level=value,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    setup_logging(identifier, value)


def _read_config(path: str | None) -> str:
    if path is None:
        return ""
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot read config {path}: {err}") from err


# --------------------------------------------------------------------------- konsens


def _konsens_serve(args: argparse.Namespace) -> int:
    from haskond.service import Notifier
    from sensdug.config import parse_konsens_config
    from sensdug.konsens import Konsens, KonsensStartError

    cfg = parse_konsens_config(
        _read_config(args.config),
        {"listen": args.listen, "mongo": args.mongo, "db": args.db},
        source=args.config or "<flags>",
    )

    async def serve() -> None:
        server = Konsens(cfg)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        notifier = Notifier()
        await server.start()
        if not await server.wait_db(cfg.db_timeout_s):
            log.warning("serving without MongoDB for now: answering db_unavailable")
        print(f"konsens: listening on {cfg.listen.rpartition(':')[0]}:{server.port}", flush=True)
        notifier.ready(f"listening on port {server.port}")
        ping_s = notifier.watchdog_period_s()  # half of WatchdogSec, or None
        try:
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), ping_s or 30.0)
                if ping_s:
                    notifier.watchdog()  # the event loop is alive: it ran this
                st = server.stats
                notifier.status(f"conns {st.active}, stored {st.stored}, dups {st.duplicates}")
        finally:
            notifier.stopping()
            await server.close()

    try:
        asyncio.run(serve())
    except KonsensStartError as err:  # the port is taken, a TLS file is missing, ...
        print(f"konsens: {err}", file=sys.stderr)
        return 1
    return 0


def konsens_parser() -> tuple[argparse.ArgumentParser, Any]:
    """The ``konsens`` parser and its sub-parsers object (to add sub-commands to); each
    sub-command sets ``func`` (Namespace -> exit status)."""
    p = argparse.ArgumentParser(prog="konsens", description="the RFKON reading collector")
    p.add_argument("--log-level", default="info", help="debug, info, warning, error")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("serve", help="accept node messages over TCP and store them in MongoDB")
    s.add_argument("--config", help="TOML file (systemd/konsens.toml documents every key)")
    s.add_argument("--listen", help="HOST:PORT to bind (default 127.0.0.1:7447; port 0: any)")
    s.add_argument("--mongo", help="MongoDB URI (default mongodb://127.0.0.1:27017)")
    s.add_argument("--db", help="database name (default rfkon)")
    s.set_defaults(func=_konsens_serve)
    from sensdug.apcli import add_aps_parser

    add_aps_parser(sub)
    return p, sub


def konsens_main(argv: list[str] | None = None) -> int:
    """``konsens serve [--config FILE] [--listen HOST:PORT] [--mongo URI] [--db NAME]`` and
    ``konsens aps estimate ...`` (``docs/ap-positions.md``)."""
    parser, _ = konsens_parser()
    return _dispatch(parser, argv, "konsens")


# --------------------------------------------------------------------------- sensdug


def _sensdug_config(args: argparse.Namespace, **extra: Any) -> Any:
    from sensdug.config import parse_sensdug_config

    cfg = parse_sensdug_config(
        _read_config(args.config),
        {
            "konsens": args.konsens,
            "node": args.node,
            "iface": args.iface,
            "interval_s": args.interval,
            "state_dir": args.state_dir,
            **extra,
        },
        source=args.config or "<flags>",
    )
    if cfg.node is None:
        from dataclasses import replace

        cfg = replace(cfg, node=socket.gethostname().split(".")[0] or "sensdug")
    return cfg


def _sensdug_run(args: argparse.Namespace) -> int:
    from sensdug.agent import Agent

    agent = Agent(_sensdug_config(args))
    _stop_on_signals(agent.stop_event.set)
    agent.run()
    return 0


def _sensdug_survey(args: argparse.Namespace) -> int:
    from sensdug.agent import Agent
    from sensdug.protocol import Position

    cfg = _sensdug_config(args)
    agent = Agent(cfg)
    _stop_on_signals(agent.stop_event.set)
    pos = Position(float(args.x), float(args.y), int(args.floor), args.map)
    ok = agent.survey(args.scans, pos, drain_timeout_s=args.timeout)
    st = agent.stats
    print(
        f"sensdug survey: {st.scans} scans queued at ({pos.x:g}, {pos.y:g}) floor {pos.floor} "
        f"map {pos.map}; acked {st.acked}, still queued {len(agent.outbox)}"
    )
    return 0 if ok else 1


def _stop_on_signals(stop: Callable[[], None]) -> None:
    def handler(signum: int, frame: object) -> None:
        stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _common_agent_flags(s: argparse.ArgumentParser) -> None:
    s.add_argument("--config", help="TOML file (systemd/sensdug.toml documents every key)")
    s.add_argument("--konsens", help="KONSENS HOST:PORT (default 127.0.0.1:7447)")
    s.add_argument("--node", help="node id (default: the host name)")
    s.add_argument("--iface", help="WiFi interface (default wlan0)")
    s.add_argument("--interval", type=float, help="seconds between scans (default 10)")
    s.add_argument("--state-dir", help="outbox directory (default /var/lib/sensdug)")


def sensdug_parser() -> argparse.ArgumentParser:
    """The ``sensdug`` parser (sub-commands run and survey)."""
    p = argparse.ArgumentParser(prog="sensdug", description="the RFKON sensor-node agent")
    p.add_argument("--log-level", default="info", help="debug, info, warning, error")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="scan periodically and forward every scan to KONSENS")
    _common_agent_flags(r)
    r.set_defaults(func=_sensdug_run)
    s = sub.add_parser("survey", help="send K scans tagged with a known position, then exit")
    _common_agent_flags(s)
    s.add_argument("--x", type=float, required=True, help="position x (m)")
    s.add_argument("--y", type=float, required=True, help="position y (m)")
    s.add_argument("--floor", type=int, default=0)
    s.add_argument("--map", default="default", help="map id (default 'default')")
    s.add_argument("--scans", type=int, required=True, help="number of scans K")
    s.add_argument(
        "--timeout",
        type=float,
        default=300.0,
        help="seconds to wait for the acks after the last scan (default 300)",
    )
    s.set_defaults(func=_sensdug_survey)
    return p


def sensdug_main(argv: list[str] | None = None) -> int:
    """``sensdug run ...`` / ``sensdug survey ...`` (see ``--help``)."""
    return _dispatch(sensdug_parser(), argv, "sensdug")


def _dispatch(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str) -> int:
    args = parser.parse_args(argv)
    _setup_logging(args.log_level, prog)
    try:
        return int(args.func(args))
    except ConfigError as err:
        print(f"{prog}: config error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
