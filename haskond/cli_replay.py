"""``haskond replay``: a session log through the localizer, poses as JSON lines (docs/replay.md).

[IO] command line: prints poses and the summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from haskond.cli_args import Subparsers, positive_int, speed

if TYPE_CHECKING:
    from haskond.core import ErrorSummary, PoseRecord
    from haskond.events import MapSwap
    from haskond.radiomap import RadioMap
    from haskond.sessionlog import ReadStats


def add_parser(sub: Subparsers) -> None:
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
        "counted as unresolved and the current map kept (default: none)",
    )
    r.add_argument(
        "--particles",
        type=positive_int,
        default=None,
        metavar="N",
        help="particles of the filter (default: the log's header for a log of `haskond "
        "run`, else 1000)",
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
        "--out",
        default="-",
        metavar="FILE",
        help="pose JSON lines to FILE, '-' = stdout (default: %(default)s)",
    )
    r.add_argument(
        "--speed",
        type=speed,
        default=0.0,
        metavar="X",
        help="pace at X times real time (1 = real time; default 0: as fast as possible)",
    )
    r.add_argument(
        "--summary",
        action="store_true",
        help="print the summary on stdout instead of stderr when --out is a file (with "
        "--out - it stays on stderr; default: off)",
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
    from haskond.view.cli import add_replay_flags

    add_replay_flags(r)  # --view, --listen ..., --bag (docs/view.md)
    r.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import contextlib
    import time

    from haskond.core import Localizer, summarize_errors
    from haskond.errors import RadioMapError, SessionLogError
    from haskond.radiomap import RadioMap
    from haskond.sessionlog import pace, read_session
    from haskond.view.cli import ViewSetupError, replay_outputs

    started = time.monotonic()
    records: list[PoseRecord] = []
    try:
        radio_map = RadioMap.load(args.map)
        maps = {radio_map.content_hash(): radio_map}
        for path in args.swap_map:
            m = RadioMap.load(path)
            maps[m.content_hash()] = m
        with contextlib.ExitStack() as stack:
            # bytes: a line that is not UTF-8 is one corrupt record, not the end of the replay
            log_file = stack.enter_context(open(args.log, "rb"))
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
            viewers = replay_outputs(args, radio_map)
            events = pace(session, args.speed, sleep=time.sleep, clock=time.monotonic)
            for rec in localizer.run(events):
                out.write(rec.to_json() + "\n")
                records.append(rec)
                if viewers is not None:
                    viewers.add(rec, localizer)
            out.flush()
    except (RadioMapError, SessionLogError, ViewSetupError, OSError, UnicodeDecodeError) as err:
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
    return 0 if viewers is None else viewers.finish(args.log)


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
            f"p95={fig.p95_m:.3f} max={fig.max_m:.3f} m{_NOTE.get(label, '')}"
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
        f"{flt['unknown_bssids']} unknown BSSIDs"
    )
    lines.append(_log_line(read_stats))
    return "\n".join(lines)


_NOTE = {
    "all poses": " (includes the global-localisation start: the filter begins without a pose)",
}


def _log_line(st: ReadStats) -> str:
    """The session log's reading counters, naming the corrupt lines skipped."""
    corrupt = f"{st.corrupt} corrupt lines skipped"
    if st.corrupt_lines:
        more = ", ..." if st.corrupt > len(st.corrupt_lines) else ""
        word = "line" if st.corrupt == 1 else "lines"
        corrupt += f" ({word} {', '.join(map(str, st.corrupt_lines))}{more})"
    return (
        f"  log: {st.records} records, {st.unknown_src} unknown sources, {corrupt}, "
        f"{st.truncated} truncated last line, {st.headers} repeated headers (writer restarts)"
    )
