"""``konsens aps estimate``: access-point positions from KONSENS' stored readings.

[IO] command line (prints). :func:`add_aps_parser` registers it on the ``konsens`` console
script (``sensdug.cli.konsens_parser``); ``python -m sensdug.apcli aps estimate ...``
(:func:`main`) runs it alone. Output format and the fit: ``docs/ap-positions.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

from haskond.configspec import unix_time
from haskond.mongo import DEFAULT_TIMEOUT_S, reading
from sensdug.apchanges import ChangeOptions, detect_changes
from sensdug.apfit import ApFit, FitOptions, fit_ap
from sensdug.apstore import (
    DEFAULT_COLLECTION,
    DEFAULT_DB,
    DEFAULT_URI,
    ApObservations,
    ApStoreError,
    load_observations,
)

FORMAT = "rfkon-aps"
VERSION = 1


def _unix_s(text: str) -> float:
    """``--since``: haskond's one parser of times (Unix seconds or ISO 8601)."""
    try:
        return unix_time(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _height(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be > 0 m: {text}")
    return value


def add_aps_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``aps estimate`` and ``aps changes`` on a ``konsens`` sub-parser set."""
    aps = subparsers.add_parser(
        "aps",
        help="access-point positions from the stored readings",
        description="Estimate where the access points are (docs/ap-positions.md).",
    )
    asub = aps.add_subparsers(dest="aps_command", required=True, metavar="APSCOMMAND")
    e = asub.add_parser(
        "estimate",
        help="fit a log-distance path-loss model per AP (robust least squares)",
        description="Per AP and (map, floor): position, RSS at 1 m and path-loss exponent "
        "with their covariance, from the mean RSS at each stored position that heard it.",
    )
    e.add_argument("--mongo", default=DEFAULT_URI, metavar="URI", help="default %(default)s")
    e.add_argument("--db", default=DEFAULT_DB, metavar="NAME", help="default %(default)s")
    e.add_argument(
        "--collection", default=DEFAULT_COLLECTION, metavar="NAME", help="default %(default)s"
    )
    e.add_argument(
        "--since",
        type=_unix_s,
        metavar="T",
        help="only readings with t >= T: Unix seconds or ISO 8601 (UTC when no zone is given)",
    )
    e.add_argument("--floor", type=int, metavar="F", help="only this floor")
    e.add_argument("--map", dest="map_id", metavar="ID", help="only this map id")
    e.add_argument(
        "--height",
        type=_height,
        default=FitOptions().height_m,
        metavar="M",
        help="AP height above the receivers, m (default %(default)s)",
    )
    e.add_argument("--out", required=True, metavar="FILE", help="aps.json to write, '-' = stdout")
    e.set_defaults(func=run_aps)
    c = asub.add_parser(
        "changes",
        help="drift alarms: APs that appeared, vanished or shifted at the fixed nodes",
        description="Compare each fixed node's scans window by window (a day by default) "
        "and list the APs that appeared, vanished or changed level by --shift-db or more, "
        "with when (docs/map-maintenance.md). Robots' scans (pos.cov) are not references.",
    )
    c.add_argument("--mongo", default=DEFAULT_URI, metavar="URI", help="default %(default)s")
    c.add_argument("--db", default=DEFAULT_DB, metavar="NAME", help="default %(default)s")
    c.add_argument(
        "--collection", default=DEFAULT_COLLECTION, metavar="NAME", help="default %(default)s"
    )
    c.add_argument(
        "--since",
        type=_unix_s,
        metavar="T",
        help="only changes at t >= T (Unix s or ISO 8601; earlier scans are the reference)",
    )
    c.add_argument(
        "--window",
        type=_height,
        default=ChangeOptions().window_s,
        metavar="S",
        help="window length, seconds (default %(default)s: a day)",
    )
    c.add_argument(
        "--shift-db",
        type=_height,
        default=ChangeOptions().shift_db,
        metavar="DB",
        help="a level change at least this large is listed (default %(default)s dB)",
    )
    c.add_argument("--json", action="store_true", help="one JSON object a line (default: table)")
    c.set_defaults(func=run_changes)


def _number(v: float) -> float | None:
    return v if math.isfinite(v) else None


def ap_entry(obs: ApObservations, fit: ApFit) -> dict[str, Any]:
    """One AP's JSON object in aps.json."""
    entry: dict[str, Any] = {
        "bssid": obs.bssid,
        "map": obs.map_id,
        "floor": int(obs.floor) if float(obs.floor).is_integer() else obs.floor,
        "status": fit.status,
        "positions": fit.n_positions,
        "readings": int(obs.readings.sum()),
    }
    if not fit.ok:
        entry["reason"] = fit.reason
        return entry
    entry.update(
        x_m=fit.x_m,
        y_m=fit.y_m,
        p0_dbm=fit.p0_dbm,
        exponent=fit.exponent,
        sigma_x_m=_number(fit.sigma_x_m),
        sigma_y_m=_number(fit.sigma_y_m),
        sigma_pos_m=_number(fit.sigma_pos_m),
        cov=[[_number(v) for v in row] for row in fit.cov or ()],
        scale_db=fit.scale_db,
        rms_db=fit.rms_db,
        outliers=fit.outliers,
        flags=list(fit.flags),
    )
    return entry


def estimate(observations: list[ApObservations], options: FitOptions) -> dict[str, Any]:
    """The aps.json document for ``observations``."""
    entries = [ap_entry(o, fit_ap(o.xy, o.rss_dbm, options)) for o in observations]
    return {
        "format": FORMAT,
        "version": VERSION,
        "model": {
            "rss_dbm": "p0_dbm - 10 * exponent * log10(sqrt(dx^2 + dy^2 + height_m^2) / 1 m)",
            "height_m": options.height_m,
            "params": ["x_m", "y_m", "p0_dbm", "exponent"],
        },
        "aps": entries,
    }


def run_aps(args: argparse.Namespace) -> int:
    """Run ``aps estimate`` with parsed arguments; returns the exit status."""
    try:
        obs = load_observations(
            args.mongo,
            args.db,
            since=args.since,
            floor=args.floor,
            map_id=args.map_id,
            collection=args.collection,
        )
    except ApStoreError as err:
        print(f"konsens aps estimate: error: {err}", file=sys.stderr)
        return 1
    if not obs:
        print("konsens aps estimate: error: no positioned readings match", file=sys.stderr)
        return 1
    doc = estimate(obs, FitOptions(height_m=args.height))
    text = json.dumps(doc, indent=1) + "\n"
    try:
        if args.out == "-":
            sys.stdout.write(text)
        else:
            Path(args.out).write_text(text, encoding="utf-8")
    except OSError as err:
        print(f"konsens aps estimate: error: {err}", file=sys.stderr)
        return 1
    ok = sum(1 for e in doc["aps"] if e["status"] == "ok")
    print(
        f"konsens aps estimate: {ok} of {len(doc['aps'])} APs located"
        f" ({len(doc['aps']) - ok} unidentifiable) to {args.out}",
        file=sys.stderr,
    )
    return 0


def run_changes(args: argparse.Namespace) -> int:
    """Run ``aps changes`` with parsed arguments; returns the exit status."""
    query: dict[str, Any] = {"pos": {"$exists": True}, "pos.cov": {"$exists": False}}
    fields = {"_id": 0, "node": 1, "t": 1, "pos": 1, "readings": 1}
    try:
        options = ChangeOptions(window_s=args.window, shift_db=args.shift_db)
        with reading(args.mongo, args.db, args.collection, DEFAULT_TIMEOUT_S, ApStoreError) as c:
            docs = list(c.find(query, fields))
    except (ApStoreError, ValueError) as err:
        print(f"konsens aps changes: error: {err}", file=sys.stderr)
        return 1
    changes, skipped = detect_changes(docs, options, since=args.since)
    for ch in changes:
        if args.json:
            print(json.dumps(ch.to_dict()))
            continue
        when = datetime.datetime.fromtimestamp(ch.t_s, datetime.UTC).isoformat(timespec="seconds")
        level = (
            f"{ch.before_dbm:.1f} -> {ch.after_dbm:.1f} dBm"
            if ch.before_dbm is not None and ch.after_dbm is not None
            else f"rate {ch.rate_before:.2f} -> {ch.rate_after:.2f}"
        )
        print(f"{when}  {ch.node:<12} {ch.mac}  {ch.change:<8}  {level}")
    print(
        f"konsens aps changes: {len(changes)} changes from {len(docs) - skipped} fixed-node "
        f"scans ({skipped} skipped)",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m sensdug.apcli aps estimate ...``: the same as ``konsens aps estimate``."""
    p = argparse.ArgumentParser(prog="konsens", description="KONSENS AP position estimate")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_aps_parser(sub)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2), stream=sys.stderr)
    result: int = args.func(args)
    return result


if __name__ == "__main__":
    sys.exit(main())
