"""The ``haskond`` command line: the only module of haskond that prints.

Subcommands (DESIGN.md, stable): ``replay``, ``run``, ``record``, ``listen``. Each is a small
function that parses its arguments, does its I/O through the package's shells, and returns
an exit status.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from haskond import __version__

if TYPE_CHECKING:
    from haskond.core import ErrorSummary, PoseRecord
    from haskond.events import MapSwap
    from haskond.radiomap import RadioMap
    from haskond.sessionlog import ReadStats


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    p = argparse.ArgumentParser(prog="haskond", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"haskond {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _ = sub  # subcommands register here
    _add_replay(sub)
    _add_record(sub)
    _add_run(sub)
    _add_listen(sub)
    _add_config(sub)
    _add_map_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``haskond`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(
        level=level,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    result: int = args.func(args)
    return result


def _add_record(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from haskond.odometry import DEFAULT_GEOMETRY

    geo = DEFAULT_GEOMETRY

    r = sub.add_parser(
        "record",
        help="record a session log from the DSK serial port (and iw scans)",
        description="Record raw DSK bytes (and iw scans with --iface) to a session log "
        "until SIGINT/SIGTERM or --duration. Format: docs/session-log.md.",
    )
    r.add_argument(
        "--serial", required=True, metavar="PORT", help="DSK port (path or pyserial URL)"
    )
    r.add_argument("--baud", type=int, default=115200, help="baud rate, 8N1 (default 115200)")
    r.add_argument("--iface", help="WiFi interface to scan with iw (no scans without it)")
    r.add_argument("--scan-interval", type=float, default=5.0, metavar="S", help="seconds")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    r.add_argument("--note", default="", help="free-form note stored in the header")
    g = r.add_argument_group("robot geometry (stored in the header)")
    g.add_argument("--ticks-per-rev", type=int, default=geo.ticks_per_rev, metavar="N")
    g.add_argument("--wheel-radius", type=float, default=geo.wheel_radius_m, metavar="M")
    g.add_argument("--wheel-base", type=float, default=geo.wheel_base_m, metavar="M")
    g.add_argument("--max-wheel-speed", type=float, default=geo.max_wheel_speed_mps, metavar="M/S")
    r.add_argument("-o", "--output", required=True, metavar="FILE", help="session log to write")
    r.set_defaults(func=_cmd_record)


def _cmd_record(args: argparse.Namespace) -> int:
    from haskond.errors import HaskondError
    from haskond.odometry import RobotGeometry
    from haskond.recorder import record

    try:
        geometry = RobotGeometry(
            args.ticks_per_rev, args.wheel_radius, args.wheel_base, args.max_wheel_speed
        )
        stats = record(
            args.serial,
            args.output,
            baudrate=args.baud,
            iface=args.iface,
            scan_interval_s=args.scan_interval,
            duration_s=args.duration,
            note=args.note,
            geometry=geometry,
        )
    except (HaskondError, OSError) as err:
        print(f"haskond record: error: {err}", file=sys.stderr)
        return 1
    link = stats.link
    print(
        f"haskond record: {stats.records} records, {stats.dsk_bytes} DSK bytes, "
        f"{stats.scans} scans in {stats.duration_s:.1f} s to {args.output} "
        f"(reconnects {link.reconnects}, dropped chunks {link.dropped_chunks})",
        file=sys.stderr,
    )
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1: {value}")
    return value


def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be >= 0 and finite: {text}")
    return value


def _add_replay(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    r = sub.add_parser(
        "replay",
        help="replay a session log through the localizer, writing poses as JSON lines",
        description="Run every event of a session log through the same core as live mode "
        "and write one pose JSON object per line (docs/replay.md). An error summary goes to "
        "stderr at the end when the log has truth.",
    )
    r.add_argument("log", metavar="LOG", help="session log (docs/session-log.md)")
    r.add_argument("--map", required=True, metavar="MAP", help="radio map JSON file")
    r.add_argument(
        "--swap-map",
        action="append",
        default=[],
        metavar="MAP",
        help="a radio map the log's map swaps may name (by content hash; repeatable). A "
        "swap whose map is neither one of these, --map, nor the file it was loaded from is "
        "counted as unresolved and the current map kept",
    )
    r.add_argument(
        "--particles",
        type=_positive_int,
        default=None,
        metavar="N",
        help="default: the log's header for a log of `haskond run`, else 1000",
    )
    r.add_argument(
        "--seed",
        type=int,
        default=None,
        metavar="S",
        help="filter seed (default: the log's header for a log of `haskond run`, else 0)",
    )
    r.add_argument(
        "--header-options",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="for a log `haskond run` recorded, take particles, seed, filter options, "
        "publish, max_scan_age_ms, lag compensation and stale skipping from its header "
        "where no flag sets them, so the replay is the live run (default on)",
    )
    r.add_argument(
        "--out", default="-", metavar="FILE", help="pose JSON lines to FILE, '-' = stdout"
    )
    r.add_argument(
        "--speed",
        type=_speed,
        default=0.0,
        metavar="X",
        help="pace at X times real time (1 = real time; default 0: as fast as possible)",
    )
    r.add_argument(
        "--summary",
        action="store_true",
        help="print the summary on stdout (when --out is a file) instead of stderr",
    )
    r.add_argument(
        "--lag-compensation",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="apply a scan at the time its readings were taken (filter.lag_compensation; "
        "default: the header's, else on)",
    )
    r.add_argument(
        "--skip-stale",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="skip readings and scans already used (filter.skip_stale; default: the "
        "header's, else on)",
    )
    r.set_defaults(func=_cmd_replay)


def _cmd_replay(args: argparse.Namespace) -> int:
    import contextlib
    import time

    from haskond.core import Localizer, summarize_errors
    from haskond.errors import RadioMapError, SessionLogError
    from haskond.radiomap import RadioMap
    from haskond.sessionlog import pace, read_session

    started = time.monotonic()
    records: list[PoseRecord] = []
    try:
        radio_map = RadioMap.load(args.map)
        maps = {radio_map.content_hash(): radio_map}
        for path in args.swap_map:
            m = RadioMap.load(path)
            maps[m.content_hash()] = m
        with contextlib.ExitStack() as stack:
            log_file = stack.enter_context(open(args.log, encoding="utf-8"))
            session = read_session(log_file)
            if args.out == "-":
                out = sys.stdout
            else:
                out = stack.enter_context(open(args.out, "w", encoding="utf-8"))
            settings = _replay_settings(args, session.header.meta)
            try:
                localizer = Localizer(
                    radio_map,
                    session.header.robot,
                    **settings,
                    map_resolver=lambda swap: _swap_map(swap, maps),
                )
            except (TypeError, ValueError) as err:
                raise SessionLogError(f"{args.log}: header meta: {err}") from err
            events = pace(session, args.speed, sleep=time.sleep, clock=time.monotonic)
            for rec in localizer.run(events):
                out.write(rec.to_json() + "\n")
                records.append(rec)
            out.flush()
    except (RadioMapError, SessionLogError, OSError, UnicodeDecodeError) as err:
        # one line: the message names the file (and line) and what is wrong
        print(f"haskond replay: error: {err}", file=sys.stderr)
        return 1
    elapsed_s = time.monotonic() - started
    dest = sys.stdout if args.summary and args.out != "-" else sys.stderr
    summary = summarize_errors(records)
    text = _replay_summary(summary, localizer.stats, session.stats, elapsed_s)
    options = "the header's filter options" if settings["filter_options"] else "default options"
    text += f"\n  settings: {settings['n_particles']} particles, seed {settings['seed']}, {options}"
    print(text, file=dest)
    return 0


def _replay_settings(args: argparse.Namespace, meta: dict[str, Any]) -> dict[str, Any]:
    """The Localizer's settings: a flag when given, else the header of a log `haskond run`
    recorded (its ``meta``: particles, seed, filter options, ...), else the defaults."""
    from haskond.sessionlog import RUN_WRITER

    writer = meta.get("writer")
    live = args.header_options and isinstance(writer, str) and writer.startswith(RUN_WRITER)
    header = meta if live else {}

    def pick(flag: Any, key: str, default: Any) -> Any:
        return flag if flag is not None else header.get(key, default)

    return {
        "n_particles": pick(args.particles, "particles", 1000),
        "seed": pick(args.seed, "seed", 0),
        "filter_options": header.get("filter_options"),
        "max_scan_age_ms": header.get("max_scan_age_ms"),
        "publish": header.get("publish", "scan"),
        "lag_compensation": pick(args.lag_compensation, "lag_compensation", True),
        "skip_stale": pick(args.skip_stale, "skip_stale", True),
    }


def _swap_map(swap: MapSwap, maps: dict[str, RadioMap]) -> RadioMap | None:
    """The map a recorded swap names: one given (by content hash), else the file it was
    loaded from if it still has that content; None when neither."""
    from haskond.errors import RadioMapError
    from haskond.radiomap import RadioMap

    if swap.map_hash in maps:
        return maps[swap.map_hash]
    path = Path(swap.source)
    if swap.source and path.suffix == ".json" and path.is_file():
        try:
            m = RadioMap.load(path)
        except (RadioMapError, OSError, UnicodeDecodeError):
            return None
        if m.content_hash() == swap.map_hash:
            maps[swap.map_hash] = m
            return m
    return None


def _replay_summary(
    summary: ErrorSummary,
    stats: dict[str, dict[str, Any]],
    read_stats: ReadStats,
    elapsed_s: float,
) -> str:
    """The human-readable end-of-replay report (several lines)."""
    lines = [f"haskond replay: {summary.n_records} poses in {elapsed_s:.2f} s"]
    if summary.n_truth == 0:
        lines.append("  no truth in the log: no error figures")
    figures = (
        ("all poses", summary.all),
        ("after convergence", summary.converged),
        ("flagged converged", summary.flagged),
    )
    for label, fig in figures if summary.n_truth else ():
        if fig is None:
            lines.append(f"  error, {label:<17}: none (the filter never reported convergence)")
            continue
        lines.append(
            f"  error, {label:<17}: n={fig.n} mean={fig.mean_m:.3f} median={fig.median_m:.3f} "
            f"p95={fig.p95_m:.3f} max={fig.max_m:.3f} m"
        )
    if summary.t_converged_s is not None:
        lines.append(f"  first converged at t={summary.t_converged_s:.3f} s")
    dsk, odo, flt, core = stats["dsk"], stats["odometry"], stats["filter"], stats["core"]
    lines.append(
        f"  dsk: {dsk['frames']} frames, {dsk['bytes_dropped']} bytes dropped, "
        f"{dsk['noise_lines']} noise lines, {dsk['bad_checksum']} bad checksums, "
        f"{dsk['malformed']} malformed, {dsk['seq_gap']} seq gaps "
        f"({dsk['frames_missed']} frames missed)"
    )
    lines.append(
        f"  odometry: {odo['deltas']} increments, {odo['restarts']} restarts, "
        f"{odo['implausible']} implausible, {odo['duplicates']} duplicates; "
        f"{core['predicts']} predictions ({core['flushes']} early)"
    )
    errors = ", ".join(f"{k} {v}" for k, v in core["scan_errors"].items()) or "none"
    lines.append(
        f"  scans: {core['iw_events']} iw runs, {core['scans']} scans, "
        f"{core['scans_empty']} empty, {core['scans_unmatched']} without a map AP, "
        f"{flt['updates']} updates; failures: {errors}"
    )
    lines.append(
        f"  scan timing: {core['stale_scans']} stale scans, {core['stale_bss']} stale "
        f"readings skipped, {core['late_scans']} late; largest lag "
        f"{core['scan_lag_ms_max']} ms"
    )
    if core["pose_resets"] or core["map_swaps"] or core["map_swaps_unresolved"]:
        lines.append(
            f"  resets: {core['pose_resets']} poses set, {core['map_swaps']} map swaps, "
            f"{core['map_swaps_unresolved']} map swaps unresolved (map not given: --swap-map)"
        )
    lines.append(
        f"  filter: {flt['resamples']} resamples, {flt['injected']} particles injected, "
        f"{flt['unknown_bssids']} unknown BSSIDs; log: {read_stats.records} records, "
        f"{read_stats.unknown_src} unknown sources, {read_stats.truncated} truncated"
    )
    return "\n".join(lines)


# -- haskond map build | report (docs/map-building.md) ------------------------------------


def _unix_time(text: str) -> float:
    """Unix seconds, or an ISO 8601 date/time (UTC when it names no zone)."""
    from haskond.configspec import unix_time

    try:
        return unix_time(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _add_map_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    m = sub.add_parser(
        "map",
        help="build radio maps from KONSENS' MongoDB and report on their quality",
        description="Radio maps: build one from the positioned scans KONSENS stored, or "
        "report on a map file (docs/map-building.md).",
    )
    msub = m.add_subparsers(dest="map_command", required=True, metavar="MAPCOMMAND")
    b = msub.add_parser(
        "build",
        help="aggregate stored positioned scans into a radio map file",
        description="One landmark per distinct stored position; per AP the mean, std "
        "(ddof 0; 0 for a single sample) and detection count, and the scans per landmark, "
        "computed in MongoDB's aggregation pipeline.",
    )
    b.add_argument("--mongo", required=True, metavar="URI", help="MongoDB URI")
    # defaults resolved when the command runs: no numpy/pymongo import for other commands
    b.add_argument("--db", metavar="NAME", help="database (default rfkon)")
    b.add_argument("--collection", metavar="NAME", help="collection (default RFKON_MB_WiFi)")
    b.add_argument(
        "--since",
        type=_unix_time,
        metavar="T",
        help="only scans with node time t >= T (Unix seconds or ISO 8601; UTC if no zone)",
    )
    b.add_argument(
        "--min-samples",
        type=_positive_int,
        default=1,
        metavar="K",
        help="drop landmarks with fewer than K scans (default 1: keep all)",
    )
    b.add_argument(
        "--floor",
        type=int,
        metavar="F",
        help="only scans on this floor (default: every floor of the map, one map with floors)",
    )
    b.add_argument("--map", dest="map_id", metavar="ID", help="only scans with this map id")
    b.add_argument("--out", required=True, metavar="FILE", help="radio map JSON to write")
    b.set_defaults(func=_cmd_map_build)
    r = msub.add_parser(
        "report",
        help="quality report of a radio map (optionally a PNG)",
        description="Landmarks, APs, samples and APs heard per landmark, cells without "
        "data, APs heard at only one landmark; --png draws the landmarks and one AP's RSS "
        "(needs matplotlib: pip install 'rfkon[plot]').",
    )
    r.add_argument("map", metavar="MAP", help="radio map JSON file")
    r.add_argument("--png", metavar="FILE", help="also draw the map to this PNG file")
    r.add_argument("--ap", metavar="BSSID", help="AP whose RSS to draw (default: most heard)")
    r.add_argument("--json", action="store_true", help="print the report as one JSON object")
    r.set_defaults(func=_cmd_map_report)


def _cmd_map_build(args: argparse.Namespace) -> int:
    from haskond.errors import MapStoreError, RadioMapError
    from haskond.mapbuild import DEFAULT_COLLECTION, DEFAULT_DB
    from haskond.mapstore import build_radio_map

    try:
        built = build_radio_map(
            args.mongo,
            args.db or DEFAULT_DB,
            floor=args.floor,
            map_id=args.map_id,
            since=args.since,
            min_samples=args.min_samples,
            collection=args.collection or DEFAULT_COLLECTION,
        )
        built.radio_map.save(args.out)
    except (MapStoreError, RadioMapError, OSError) as err:
        print(f"haskond map build: error: {err}", file=sys.stderr)
        return 1
    s = built.stats
    print(
        f"haskond map build: {s.landmarks} landmarks, {s.aps} APs, {s.scans} scans, "
        f"{s.readings} readings to {args.out}; dropped {s.landmarks_dropped} landmarks "
        f"({s.scans_dropped} scans) under --min-samples {args.min_samples}; skipped "
        f"{s.readings_malformed} malformed readings, {s.readings_repeated} repeated readings, "
        f"{s.messages_malformed_pos} messages with a malformed pos",
        file=sys.stderr,
    )
    return 0


def _cmd_map_report(args: argparse.Namespace) -> int:
    import json

    from haskond.errors import RadioMapError
    from haskond.mapreport import report_map
    from haskond.radiomap import RadioMap

    try:
        radio_map = RadioMap.load(args.map)
        report = report_map(radio_map)
        ap = report.choose_ap(args.ap)
    except RadioMapError as err:
        print(f"haskond map report: error: {err}", file=sys.stderr)
        return 1
    print(json.dumps(report.to_dict()) if args.json else report.text())
    if args.png is None:
        return 0
    from haskond.mapplot import PlotUnavailableError, render_png

    try:
        render_png(radio_map, report, args.png, ap=ap)
    except PlotUnavailableError as err:
        print(f"haskond map report: cannot draw {args.png}: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"haskond map report: error: {err}", file=sys.stderr)
        return 1
    print(f"haskond map report: drew {args.png} (AP {ap})", file=sys.stderr)
    return 0


# --------------------------------------------------------------------------- run


def _add_run(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
    r.set_defaults(func=_cmd_run)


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


def _load_config(path: str | None, overrides: dict[str, Any] | None = None) -> Any:
    import os
    from pathlib import Path

    from haskond.config import parse_config

    text = Path(path).read_text(encoding="utf-8") if path else ""
    return parse_config(text, os.environ, overrides, name=path or "<flags>")


def _cmd_run(args: argparse.Namespace) -> int:
    import os

    from haskond.errors import HaskondError
    from haskond.service import Notifier, setup_logging

    overrides = _run_overrides(args)
    try:
        cfg = _load_config(args.config, overrides)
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


# --------------------------------------------------------------------------- listen


def _add_listen(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    r = sub.add_parser(
        "listen",
        help="print poses arriving over MQTT (and robot availability)",
        description="Subscribe to rfkon/<robot>/pose and /status and print one line per "
        "message (docs/mqtt.md).",
    )
    r.add_argument("--mqtt", required=True, metavar="URL", help="mqtt://[user@]host[:port]")
    r.add_argument("--robot", default="+", metavar="ID", help="robot id (default: all)")
    r.add_argument("--json", action="store_true", help="print the messages as JSON lines")
    r.add_argument("--count", type=_positive_int, metavar="N", help="exit after N poses")
    r.add_argument("--password-file", metavar="FILE", help="broker password (first line)")
    r.add_argument("--ca-file", metavar="FILE", help="CA bundle for mqtts://")
    r.set_defaults(func=_cmd_listen)


def _format_pose(msg: dict[str, Any]) -> str:
    import math
    import time as _time

    cov = msg.get("cov") or [0.0] * 9
    sigma = math.sqrt(max(0.0, float(cov[0]) + float(cov[4])))
    stamp = float(msg.get("stamp", 0.0))
    when = _time.strftime("%H:%M:%S", _time.localtime(stamp)) + f".{int(stamp * 1000) % 1000:03d}"
    state = msg.get("localization") or ("converged" if msg.get("converged") else "-")
    return (
        f"{msg.get('robot')} {when} x={msg.get('x', 0.0):.2f} y={msg.get('y', 0.0):.2f} m "
        f"theta={msg.get('theta', 0.0):.2f} rad sigma={sigma:.2f} m {state} "
        f"ess={msg.get('ess', 0.0):.0f} scan_age={msg.get('scan_age_s')} s"
        + (f" floor={msg['floor']}" if msg.get("floor") is not None else "")
    )


def _cmd_listen(args: argparse.Namespace) -> int:
    import contextlib
    import json
    import queue
    import signal

    from haskond.config import parse_mqtt_url
    from haskond.errors import HaskondError
    from haskond.mqtt import MqttLink, Topics, read_secret

    try:
        endpoint = parse_mqtt_url(args.mqtt, key="--mqtt")
        password = read_secret(args.password_file) if args.password_file else None
        topics = Topics.of(args.robot)
        inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=10000)

        def on_message(topic: str, payload: bytes) -> None:
            with contextlib.suppress(queue.Full):
                inbox.put_nowait((topic, payload))

        import os

        link = MqttLink(
            endpoint,
            client_id=f"haskond-listen-{os.getpid()}",
            password=password,
            ca_file=args.ca_file or "",
            subscriptions=((topics.pose, 0), (topics.status, 1)),
            on_message=on_message,
        ).start()
    except HaskondError as err:
        print(f"haskond listen: error: {err}", file=sys.stderr)
        return 2
    stop = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    poses = 0
    availability: dict[str, str] = {}
    try:
        while not stop:
            link.service()
            try:
                topic, payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                msg = json.loads(payload)
            except ValueError:
                print(f"haskond listen: {topic}: not JSON", file=sys.stderr)
                continue
            if not isinstance(msg, dict):
                continue
            if topic.endswith("/status"):
                robot = topic.split("/")[1]
                state = str(msg.get("state"))
                if availability.get(robot) == state:
                    continue
                availability[robot] = state
                if args.json:
                    print(json.dumps({"topic": topic, **msg}, separators=(",", ":")), flush=True)
                else:
                    print(f"{robot} is {state}", flush=True)
                continue
            poses += 1
            if args.json:
                print(json.dumps(msg, separators=(",", ":")), flush=True)
            else:
                print(_format_pose(msg), flush=True)
            if args.count is not None and poses >= args.count:
                break
    finally:
        link.stop()
    return 0


# --------------------------------------------------------------------------- config


def _add_config(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    r = sub.add_parser("config", help="configuration tools")
    csub = r.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    c = csub.add_parser(
        "check",
        help="validate a config file (as haskond run would) without starting",
        description="Parse and validate FILE with the HASKOND_* environment; exit 0 when "
        "it is valid, 2 otherwise (the message names the key and the allowed values).",
    )
    c.add_argument("file", metavar="FILE")
    c.add_argument("--show", action="store_true", help="print the effective config as JSON")
    c.set_defaults(func=_cmd_config_check)


def _cmd_config_check(args: argparse.Namespace) -> int:
    import json

    from haskond.config import to_dict
    from haskond.errors import HaskondError

    try:
        cfg = _load_config(args.file)
    except (HaskondError, OSError) as err:
        print(f"haskond config check: error: {err}", file=sys.stderr)
        return 2
    if args.show:
        print(json.dumps(to_dict(cfg), indent=2, sort_keys=True))
    else:
        print(f"{args.file}: ok")
    return 0
