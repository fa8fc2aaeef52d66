"""``haskond record``: raw DSK bytes (and iw scans) to a session log (docs/session-log.md).

[IO] command line: prints its report.
"""

from __future__ import annotations

import argparse
import sys

from haskond.cli_args import Subparsers, positive_float, positive_int


def add_parser(sub: Subparsers) -> None:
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
    r.add_argument(
        "--baud", type=positive_int, default=115200, help="baud rate, 8N1 (default: %(default)s)"
    )
    r.add_argument("--iface", help="WiFi interface to scan with iw (default: none, no scans)")
    r.add_argument(
        "--scan-interval",
        type=positive_float,
        default=5.0,
        metavar="S",
        help="seconds between iw scans (default: %(default)s)",
    )
    r.add_argument(
        "--duration",
        type=positive_float,
        metavar="S",
        help="stop after S seconds (default: until SIGINT/SIGTERM)",
    )
    r.add_argument("--note", default="", help="free-form note stored in the header (default: none)")
    g = r.add_argument_group("robot geometry (stored in the header)")
    g.add_argument(
        "--ticks-per-rev",
        type=positive_int,
        default=geo.ticks_per_rev,
        metavar="N",
        help="encoder ticks per wheel revolution (default: %(default)s)",
    )
    g.add_argument(
        "--wheel-radius",
        type=positive_float,
        default=geo.wheel_radius_m,
        metavar="M",
        help="wheel radius, metres (default: %(default)s)",
    )
    g.add_argument(
        "--wheel-base",
        type=positive_float,
        default=geo.wheel_base_m,
        metavar="M",
        help="distance between the wheels, metres (default: %(default)s)",
    )
    g.add_argument(
        "--max-wheel-speed",
        type=positive_float,
        default=geo.max_wheel_speed_mps,
        metavar="M/S",
        help="fastest plausible wheel speed, m/s (default: %(default)s)",
    )
    r.add_argument("-o", "--output", required=True, metavar="FILE", help="session log to write")
    r.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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
