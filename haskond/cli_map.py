"""``haskond map build | import | report``: radio maps from KONSENS' MongoDB or a CSV
survey, and their quality (docs/map-building.md, docs/radio-map.md).

[IO] command line: prints reports.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING, BinaryIO

from haskond.cli_args import Subparsers, positive_int, unix_time_arg

if TYPE_CHECKING:
    from haskond.mapreport import ChangeReadStats, DriftChange


def add_parser(sub: Subparsers) -> None:
    m = sub.add_parser(
        "map",
        help="build radio maps (from KONSENS' MongoDB or a CSV survey), update and report on them",
        description="Radio maps: build one from the positioned scans KONSENS stored, import "
        "a CSV survey, or report on a map file (docs/map-building.md, docs/radio-map.md).",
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
    b.add_argument("--db", metavar="NAME", help="database (default: rfkon)")
    b.add_argument("--collection", metavar="NAME", help="collection (default: RFKON_MB_WiFi)")
    b.add_argument(
        "--since",
        type=unix_time_arg,
        metavar="T",
        help="only scans with node time t >= T (Unix seconds or ISO 8601; UTC if no zone; "
        "default: all)",
    )
    b.add_argument(
        "--min-samples",
        type=positive_int,
        default=1,
        metavar="K",
        help="drop landmarks with fewer than K scans (default: %(default)s, keep all)",
    )
    b.add_argument(
        "--floor",
        type=int,
        metavar="F",
        help="only scans on this floor (default: every floor of the map, one map with floors)",
    )
    b.add_argument(
        "--map",
        dest="map_id",
        metavar="ID",
        help="only scans with this map id (default: all maps)",
    )
    b.add_argument("--out", required=True, metavar="FILE", help="radio map JSON to write")
    b.set_defaults(func=_cmd_map_build)
    r = msub.add_parser(
        "report",
        help="quality report of a radio map (optionally a PNG)",
        description="Landmarks, APs, samples and APs heard per landmark, cells without "
        "data, APs heard at only one landmark; --changes adds the fixed nodes' drift alarms "
        "per AP (docs/map-maintenance.md); --png draws the landmarks and one AP's RSS "
        "(needs matplotlib: pip install 'rfkon[plot]').",
    )
    r.add_argument("map", metavar="MAP", help="radio map JSON file")
    r.add_argument(
        "--png", metavar="FILE", help="also draw the map to this PNG file (default: none)"
    )
    r.add_argument("--ap", metavar="BSSID", help="AP whose RSS to draw (default: most heard)")
    r.add_argument(
        "--json",
        action="store_true",
        help="print the report as one JSON object (default: readable text)",
    )
    r.add_argument(
        "--changes",
        metavar="FILE",
        help="add a drift section from the fixed nodes' alarms: the output of "
        "'konsens aps changes --json' ('-' = stdin; default: no drift section)",
    )
    r.set_defaults(func=_cmd_map_report)
    u = msub.add_parser(
        "update",
        help="bring a radio map up to date from positioned scans (no new survey)",
        description="Blend positioned scans into BASE: surveyed and fixed-node scans (exact "
        "positions) and robots' scans (pos.cov: weighed by their covariance against the "
        "landmark spacing). Learns new APs, retires APs no longer heard, follows APs whose "
        "level changed (docs/map-maintenance.md).",
    )
    u.add_argument("base", metavar="BASE", help="the radio map JSON to update")
    u.add_argument("--out", required=True, metavar="NEW", help="updated radio map JSON to write")
    src = u.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--scans",
        action="append",
        metavar="FILE",
        help="KONSENS messages, one JSON object a line (repeatable; '-' = stdin; "
        "default: none, then --mongo is required)",
    )
    src.add_argument(
        "--mongo", metavar="URI", help="read the stored messages from MongoDB (default: --scans)"
    )
    u.add_argument("--db", metavar="NAME", help="database with --mongo (default: rfkon)")
    u.add_argument(
        "--collection", metavar="NAME", help="collection with --mongo (default: RFKON_MB_WiFi)"
    )
    u.add_argument(
        "--since",
        type=unix_time_arg,
        metavar="T",
        help="only scans with node time t >= T (Unix seconds or ISO 8601; default: all)",
    )
    u.add_argument(
        "--floor", type=int, metavar="F", help="only scans on this floor (default: the one floor)"
    )
    u.add_argument(
        "--map", dest="map_id", metavar="ID", help="only scans with this map id (default: any)"
    )
    u.add_argument(
        "--node-offset",
        action="append",
        default=[],
        type=_node_offset,
        metavar="NODE=DB",
        help="a robot's receiver reads DB dB above the map: subtracted from that node's "
        "readings (repeatable; default: none)",
    )
    u.set_defaults(func=_cmd_map_update)
    i = msub.add_parser(
        "import",
        help="turn a CSV survey (x_m,y_m,bssid,rss_dbm[,scan]) into a radio map file",
        description="Read a CSV survey, one row per reading (columns x_m, y_m, bssid, "
        "rss_dbm, optionally scan), and write the radio map JSON: one landmark per distinct "
        "position, per AP the mean, std and detection count (docs/radio-map.md). A bad row "
        "is an error naming its line.",
    )
    i.add_argument("csv", metavar="CSV", help="the survey file (UTF-8, with a header row)")
    i.add_argument("--out", required=True, metavar="FILE", help="radio map JSON to write")
    i.add_argument(
        "--margin",
        type=float,
        default=1.0,
        metavar="M",
        help="the map area is the landmarks' bounding box grown by M metres (default: %(default)s)",
    )
    i.set_defaults(func=_cmd_map_import)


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
        f"{s.messages_malformed_pos} messages with a malformed pos, "
        f"{s.messages_estimated_pos} robot scans (pos.cov: use 'haskond map update')",
        file=sys.stderr,
    )
    return 0


def _node_offset(text: str) -> tuple[str, float]:
    """``NODE=DB`` of ``--node-offset``."""
    import math

    node, sep, value = text.rpartition("=")
    try:
        db = float(value)
    except ValueError:
        db = math.nan
    if not sep or not node or not math.isfinite(db):
        raise argparse.ArgumentTypeError(f"expected NODE=DB (dB, a number), got {text!r}")
    return node, db


def _cmd_map_update(args: argparse.Namespace) -> int:
    from haskond.errors import MapStoreError, RadioMapError
    from haskond.mapupdate import ReadStats, UpdateOptions, read_lines, read_messages, update_map
    from haskond.radiomap import RadioMap

    stats = ReadStats()
    try:
        base = RadioMap.load(args.base)
        scans = []
        if args.mongo is not None:
            from haskond.mapbuild import DEFAULT_COLLECTION, DEFAULT_DB
            from haskond.mapstore import read_scan_documents

            docs = read_scan_documents(
                args.mongo,
                args.db or DEFAULT_DB,
                since=args.since,
                collection=args.collection or DEFAULT_COLLECTION,
            )
            scans = read_messages(docs, stats, where="stored message")
        else:
            for name in args.scans:
                if name == "-":
                    scans += read_lines(sys.stdin.buffer, stats, where="<stdin> line")
                    continue
                with open(name, "rb") as f:
                    scans += read_lines(f, stats, where=f"{name} line")
        if args.since is not None:
            scans = [s for s in scans if s.t_s >= args.since]
        options = UpdateOptions(
            floor=args.floor, map_id=args.map_id, offsets_db=dict(args.node_offset)
        )
        done = update_map(base, scans, options)
        done.radio_map.save(args.out)
    except (MapStoreError, RadioMapError, OSError) as err:
        print(f"haskond map update: error: {err}", file=sys.stderr)
        return 1
    for why in stats.errors:
        print(f"haskond map update: skipped {why}", file=sys.stderr)
    s = done.stats
    print(
        f"haskond map update: {done.radio_map.n_landmarks} landmarks, {done.radio_map.n_aps} "
        f"APs to {args.out}; used {s.scans_exact} exact and {s.scans_robot} robot scans; "
        f"level {s.level_shift_db:+.1f} dB; APs added {s.count('added')}, retired "
        f"{s.count('retired')}, shifted {s.count('shifted')}; {s.cells_changed} values changed; "
        f"skipped {s.scans_weightless} robot scans too uncertain, {s.scans_off_map} off the "
        f"map, {s.scans_other_place} on another floor/map, {stats.without_pos} without pos, "
        f"{stats.malformed} malformed messages, {stats.readings_malformed} malformed readings",
        file=sys.stderr,
    )
    return 0


def _cmd_map_import(args: argparse.Namespace) -> int:
    from haskond.errors import RadioMapError
    from haskond.radiomap import RadioMap

    try:
        radio_map = RadioMap.from_csv(args.csv, margin_m=args.margin)
        radio_map.save(args.out)
    except (RadioMapError, OSError) as err:
        print(f"haskond map import: error: {err}", file=sys.stderr)
        return 1
    scans = "unknown" if radio_map.n_scans is None else int(radio_map.n_scans.sum())
    print(
        f"haskond map import: {radio_map.n_landmarks} landmarks, {radio_map.n_aps} APs, "
        f"{scans} scans from {args.csv} to {args.out}",
        file=sys.stderr,
    )
    return 0


def _bounded_lines(f: BinaryIO, limit: int) -> Iterator[bytes]:
    """The lines of ``f``, a line longer than ``limit`` bytes (newline included) cut to
    ``limit + 1`` bytes and the rest of it dropped unread into memory: one overlong line
    costs at most ``limit + 1`` bytes, and the parser refuses it by its length."""
    while line := f.readline(limit + 1):
        if len(line) > limit and not line.endswith(b"\n"):
            while (rest := f.readline(limit + 1)) and not rest.endswith(b"\n"):
                pass
        yield line


def _read_changes(name: str) -> tuple[list[DriftChange], ChangeReadStats]:
    """The changes in file ``name`` ('-': stdin) and what was skipped. Raises OSError."""
    from haskond.mapreport import MAX_CHANGE_LINE_BYTES, ChangeReadStats, read_changes

    stats = ChangeReadStats()
    if name == "-":
        lines = _bounded_lines(sys.stdin.buffer, MAX_CHANGE_LINE_BYTES)
        return read_changes(lines, stats, where="<stdin> line"), stats
    with open(name, "rb") as f:
        lines = _bounded_lines(f, MAX_CHANGE_LINE_BYTES)
        return read_changes(lines, stats, where=f"{name} line"), stats


def _cmd_map_report(args: argparse.Namespace) -> int:
    import json

    from haskond.errors import RadioMapError
    from haskond.mapreport import report_map
    from haskond.radiomap import RadioMap

    try:
        radio_map = RadioMap.load(args.map)
        changes, stats = (None, None) if args.changes is None else _read_changes(args.changes)
        report = report_map(radio_map, changes, stats)
        ap = report.choose_ap(args.ap)
    except (RadioMapError, OSError) as err:
        print(f"haskond map report: error: {err}", file=sys.stderr)
        return 1
    if stats is not None:
        for why in stats.errors:
            print(f"haskond map report: skipped {why}", file=sys.stderr)
        if stats.skipped > len(stats.errors):
            more = stats.skipped - len(stats.errors)
            print(f"haskond map report: skipped {more} more lines", file=sys.stderr)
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
