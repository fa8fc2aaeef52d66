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
import math
import signal
import socket
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from haskond.errors import ConfigError
from sensdug.protocol import MAX_ABS_COORD_M

MAX_FLOOR = 1000  # the protocol's bound on pos.floor (sensdug.protocol checks it too)

__all__ = ["konsens_main", "konsens_parser", "sensdug_main", "sensdug_parser"]

log = logging.getLogger("sensdug.cli")


LOG_LEVELS = ("debug", "info", "warning", "error")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error: ``PROG: error: WHAT (see PROG --help)``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _add_common_flags(p: argparse.ArgumentParser, prog: str) -> None:
    """``--version``, ``--log-level``, ``-v/--verbose``: the same on haskond, sensdug and
    konsens (before the sub-command)."""
    from haskond import __version__

    p.add_argument("--version", action="version", version=f"{prog} {__version__}")
    p.add_argument(
        "--log-level",
        type=str.lower,  # INFO was accepted before the choices
        choices=LOG_LEVELS,
        default="info",
        help="log messages of this level and above (default: info)",
    )
    p.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="the same as --log-level debug (default: off)",
    )


def _setup_logging(args: argparse.Namespace, identifier: str) -> None:
    """stderr, or journald under systemd: the same :func:`haskond.service.setup_logging`
    as haskond. ``-v`` means debug."""
    from haskond.service import setup_logging

    level = "debug" if args.verbose else args.log_level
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
    p = _Parser(prog="konsens", description="the RFKON reading collector")
    _add_common_flags(p, "konsens")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("serve", help="accept node messages over TCP and store them in MongoDB")
    s.add_argument(
        "--config",
        metavar="FILE",
        help="TOML file; systemd/konsens.toml documents every key (default: none, "
        "flags and built-in defaults only)",
    )
    s.add_argument(
        "--listen",
        metavar="HOST:PORT",
        help="address to bind; port 0 = any free port (default: 127.0.0.1:7447)",
    )
    s.add_argument(
        "--mongo", metavar="URI", help="MongoDB URI (default: mongodb://127.0.0.1:27017)"
    )
    s.add_argument("--db", metavar="NAME", help="database name (default: rfkon)")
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
            "state_dir": args.state_dir,
            **extra,
        },
        source=args.config or "<flags>",
    )
    if cfg.node is None:
        from dataclasses import replace

        cfg = replace(cfg, node=socket.gethostname().split(".")[0] or "sensdug")
    return cfg


def _open_agent(cfg: Any, prog: str) -> Any:
    """The agent on ``cfg``, or None after a one-line error (the state directory or its
    outbox cannot be used: permissions, not a directory, a corrupt file)."""
    from sensdug.agent import Agent
    from sensdug.outbox import OutboxError

    try:
        return Agent(cfg)
    except OutboxError as err:
        print(
            f"{prog}: error: {err} (give a writable --state-dir, or run as the user that "
            f"owns {cfg.state_dir})",
            file=sys.stderr,
        )
        return None


def _sensdug_run(args: argparse.Namespace) -> int:
    agent = _open_agent(_sensdug_config(args, interval_s=args.interval), "sensdug run")
    if agent is None:
        return 1
    _stop_on_signals(agent.stop_event.set)
    try:
        agent.run()
    finally:
        print(f"sensdug run: stopped; {agent.status()}", flush=True)
    return 0


def _sensdug_survey(args: argparse.Namespace) -> int:
    import time

    from sensdug.protocol import NodeMessage, Position, ProtocolError, encode_line

    cfg = _sensdug_config(args)
    pos = Position(args.x, args.y, args.floor, args.map)
    try:  # the protocol's own rules, before the first scan rather than after the last
        encode_line(NodeMessage("survey-check", cfg.node, "wifi", time.time(), (), pos))
    except ProtocolError as err:
        print(f"sensdug survey: error: bad position: {err.detail}", file=sys.stderr)
        return 2
    agent = _open_agent(cfg, "sensdug survey")
    if agent is None:
        return 1
    _stop_on_signals(agent.stop_event.set)
    ok = agent.survey(args.scans, pos, drain_timeout_s=args.timeout, interval_s=args.interval)
    st = agent.stats
    print(
        f"sensdug survey: {st.scans} scans queued at ({pos.x:g}, {pos.y:g}) floor {pos.floor} "
        f"map {pos.map}; acked {st.acked}, still queued {len(agent.outbox)}"
        + (", DISK FULL" if agent.outbox.disk_full else "")
    )
    return 0 if ok else 1


def _stop_on_signals(stop: Callable[[], None]) -> None:
    def handler(signum: int, frame: object) -> None:
        stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _number(low: float, high: float, what: str, kind: type = float) -> Callable[[str], Any]:
    """An argparse type: a finite ``kind`` within [low, high] (nan, inf and huge values
    are refused at the start, not after the scans)."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(
                f"expected {what} in [{low:g}, {high:g}], got {text!r}"
            )
        return value

    return parse


def _common_agent_flags(s: argparse.ArgumentParser) -> None:
    s.add_argument(
        "--config",
        metavar="FILE",
        help="TOML file; systemd/sensdug.toml documents every key (default: none, flags "
        "and built-in defaults only)",
    )
    s.add_argument("--konsens", metavar="HOST:PORT", help="KONSENS (default: 127.0.0.1:7447)")
    s.add_argument("--node", metavar="ID", help="node id (default: the host name)")
    s.add_argument("--iface", metavar="IF", help="WiFi interface (default: wlan0)")
    s.add_argument(
        "--state-dir",
        metavar="DIR",
        help="directory of the outbox, writable by this user (default: /var/lib/sensdug)",
    )


def sensdug_parser() -> argparse.ArgumentParser:
    """The ``sensdug`` parser (sub-commands run and survey)."""
    p = _Parser(prog="sensdug", description="the RFKON sensor-node agent")
    _add_common_flags(p, "sensdug")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("run", help="scan periodically and forward every scan to KONSENS")
    _common_agent_flags(r)
    r.add_argument(
        "--interval",
        type=float,
        metavar="S",
        help="seconds between scans (default: 10, or the config's interval_s)",
    )
    r.set_defaults(func=_sensdug_run)
    s = sub.add_parser("survey", help="send K scans tagged with a known position, then exit")
    _common_agent_flags(s)
    coord = _number(-MAX_ABS_COORD_M, MAX_ABS_COORD_M, "a finite number of metres")
    s.add_argument("--x", type=coord, required=True, metavar="M", help="position x (m)")
    s.add_argument("--y", type=coord, required=True, metavar="M", help="position y (m)")
    s.add_argument(
        "--floor",
        type=_number(-MAX_FLOOR, MAX_FLOOR, "a floor number", int),
        default=0,
        metavar="F",
        help="floor number (default: 0)",
    )
    s.add_argument("--map", default="default", metavar="ID", help="map id (default: default)")
    s.add_argument(
        "--scans",
        type=_number(1, 1_000_000, "a number of scans", int),
        required=True,
        metavar="K",
        help="number of scans K",
    )
    s.add_argument(
        "--interval",
        type=_number(0, 86_400, "seconds"),
        default=0.0,
        metavar="S",
        help="seconds between survey scans (default: 0, back to back; the config's "
        "interval_s is for run)",
    )
    s.add_argument(
        "--timeout",
        type=_number(0, 1e9, "seconds"),
        default=300.0,
        metavar="S",
        help="seconds to wait for the acks after the last scan (default: 300)",
    )
    s.set_defaults(func=_sensdug_survey)
    return p


def sensdug_main(argv: list[str] | None = None) -> int:
    """``sensdug run ...`` / ``sensdug survey ...`` (see ``--help``)."""
    return _dispatch(sensdug_parser(), argv, "sensdug")


def _dispatch(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str) -> int:
    args = parser.parse_args(argv)
    _setup_logging(args, prog)
    try:
        return int(args.func(args))
    except ConfigError as err:
        print(f"{prog}: config error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
