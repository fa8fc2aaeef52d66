"""Map aging: does ``haskond map update`` keep a month-01 survey true for 15 months?

Data: UJI library long-term WiFi dataset, months 01-15 (Mendoza-Silva et al., Data 2018,
3(1):3; doi:10.5281/zenodo.1066041; CC-BY-4.0) in ``../shared/data/uji_longterm/`` (see
its README.md); ``--data-dir`` points elsewhere.

Per floor (3 and 5) and seed, each month m of ``--months`` (default 02-15) in order, the
robot walks ``tst04`` of month m in time order (as ``bench/real_uji.py``: odometry from
consecutive truth with 5 % noise, global start, ``--particles`` particles). Its error counts
from the 13th scan of each walk (``SCORE_FROM_SCAN``). Policies, i.e. the map it walks on:

* ``stale``: month 01's ``trn01`` survey, never renewed;
* ``fresh``: month m's own ``trn01`` (a new survey every month: the oracle);
* ``self``: month 01's survey, then updated after every month's walk by :func:`haskond.
  mapupdate.update_map` from the walk's scans placed at the filter's *estimates* with the
  pose covariance (never the truth), together with the month's fixed nodes (``tst01`` scans
  at ``NODE_POINTS``, two of the survey positions per floor, exact positions). Every
  scan goes through the KONSENS wire format (one JSON line a message) and
  :func:`haskond.mapupdate.read_lines`, as ``haskond map update --scans`` reads it. If the
  filter has an attribute ``rss_offset_db`` (issue 14 §3), it is passed as the robot's
  offset (``UpdateOptions.offsets_db``);
* ``self_no_nodes``: ``self`` without the fixed nodes.

``control`` (no runaway): month 02's survey over months 03-10 (``CONTROL_MONTHS``, before
the APs were replaced) never renewed (``stale02``) and updated from the robot's walks only
(``self02``).

``offset8db``: months ``--months``, each month's fresh map, the walk with +8 dB added to
every detected value (clipped at 0 dBm): ``no_offset`` (the walk as recorded),
``without_estimate`` (``--filter-opt`` options) and ``with_estimate`` (plus every
``--offset-opt KEY=VALUE``, by default ``rss_offset=estimate``: the filter's receiver-offset
estimate; ``null`` with a reason for ``--offset-opt none``). With an offset option, the
``stale`` policy is also run with it: ``stale_calibrated`` (month 01's map, device
calibration on; issue 14's target: <= 1.5 x ``fresh``).

Seeds of filters and odometry noise derive from ``(seed, floor, month, stream)`` with
``numpy.random.SeedSequence``, so every policy sees the same odometry noise.

    python bench/map_aging.py [--seeds 0 1 2] [--months 2 .. 15] [--floors 3 5] [--json]
        [--parts policies control offset]
"""

from __future__ import annotations

import datetime as dt
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as `python bench/map_aging.py` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import uji
from bench.common import ROOT, emit, machine, parser
from bench.real_uji import parse_filter_opts, walk_odometry

DATA_DIR = ROOT.parent / "shared" / "data" / "uji_longterm"
SUFFIX = ".csv.gz"
MONTHS = tuple(range(2, 16))
CONTROL_MONTHS = tuple(range(3, 11))  # before month 11's AP replacement
SCORE_FROM_SCAN = 12  # 0-based: errors count from the 13th scan of each walk
OFFSET_DB = 8.0  # issue 14: a robot adapter that reads 8 dB hotter than the survey phone
NODE_POINTS = ((4.13, 16.70), (12.91, 29.22))  # the fixed nodes: two survey corners
POSITION_TOL_M = 0.01
TARGET_SELF_RATIO = 1.15  # issue 14 §5: self <= 1.15 x fresh
RECOVERY_MONTH = 13  # ... and back within it by month 13 after the month-11 change
POLICIES = ("stale", "fresh", "self", "self_no_nodes")
PARTS = ("policies", "control", "offset")
DEFAULT_OFFSET_OPT = "rss_offset=estimate"  # the filter's receiver-offset estimate (issue 14 §3)
ROBOT = "robot-1"
MAP_ID = "uji-lib"
_STREAM_FILTER, _STREAM_ODOM = 1, 2


def _seed(*key: int) -> int:
    return int(np.random.SeedSequence(list(key)).generate_state(1)[0])


def _unix_s(tms: int) -> float:
    """``yyyymmddHHMMSSmmm`` (no zone upstream; read as UTC) -> Unix seconds."""
    text = f"{int(tms):017d}"
    # a few upstream stamps say second 60: count seconds past the minute, do not parse them
    t = dt.datetime.strptime(text[:12], "%Y%m%d%H%M").replace(tzinfo=dt.UTC)
    return t.timestamp() + int(text[12:14]) + int(text[14:]) / 1000.0


class Month:
    """The sets of one month: ``trn01`` (survey), ``tst01`` (fixed nodes), ``tst04`` (walk)."""

    def __init__(self, month: int, data_dir: Path) -> None:
        d = data_dir / f"{month:02d}"
        self.month = month
        self.trn = uji.load_set("trn01", d, SUFFIX)
        self.tst01 = uji.load_set("tst01", d, SUFFIX)
        self.tst04 = uji.load_set("tst04", d, SUFFIX)


def _map(samples: uji.Samples) -> Any:
    from haskond.radiomap import RadioMap

    return RadioMap.from_samples(samples.xy_m, list(samples.bssids), samples.rss_dbm)


def _message(
    node: str,
    msg_id: str,
    t_s: float,
    x: float,
    y: float,
    floor: int,
    scan: Mapping[str, float],
    cov: Sequence[float] | None = None,
) -> str:
    pos: dict[str, Any] = {"x": x, "y": y, "floor": floor, "map": MAP_ID}
    if cov is not None:
        pos["cov"] = [float(c) for c in cov]
    readings = [{"mac": b, "rss": v, "freq": 2412, "ssid": "uji"} for b, v in scan.items()]
    doc = {
        "v": 1,
        "msg_id": msg_id,
        "node": node,
        "tech": "wifi",
        "t": t_s,
        "pos": pos,
        "readings": readings,
    }
    return json.dumps(doc)


def node_lines(month: Month, floor: int) -> list[str]:
    """The fixed nodes' scans of ``month`` on ``floor`` as KONSENS lines (exact positions)."""
    s = month.tst01.on_floor(floor)
    lines = []
    for k, (x, y) in enumerate(NODE_POINTS):
        rows = np.flatnonzero(np.hypot(s.xy_m[:, 0] - x, s.xy_m[:, 1] - y) < POSITION_TOL_M)
        for r in rows:
            lines.append(
                _message(
                    f"node-{floor}-{k}",
                    f"m{month.month}-n{k}-{r}",
                    _unix_s(s.tms[r]),
                    float(s.xy_m[r, 0]),
                    float(s.xy_m[r, 1]),
                    floor,
                    s.scan(int(r)),
                )
            )
    return lines


def run_walk(
    radio_map: Any,
    walk: uji.Samples,
    n_particles: int,
    key: tuple[int, ...],
    filter_opts: Mapping[str, Any],
    offset_db: float = 0.0,
    floor: int = 0,
    record: bool = False,
) -> tuple[np.ndarray, list[str], float | None]:
    """Errors (m) at every step, the robot's scans as KONSENS lines at its estimates (when
    ``record``), and the filter's final ``rss_offset_db`` (None when it has none)."""
    from haskond.filter import ParticleFilter

    _, odom = walk_odometry(walk.xy_m, np.random.default_rng(_seed(*key, _STREAM_ODOM)))
    pf = ParticleFilter(radio_map, n_particles, seed=_seed(*key, _STREAM_FILTER), **filter_opts)
    pf.reset_uniform()
    errors = np.empty(len(walk))
    lines: list[str] = []
    for k in range(len(walk)):
        if k > 0:
            pf.predict(*(float(v) for v in odom[k - 1]))
        scan = walk.scan(k)
        if offset_db:
            scan = {b: min(v + offset_db, 0.0) for b, v in scan.items()}
        pf.update(scan)
        pose = pf.estimate()
        errors[k] = math.hypot(pose.x - walk.xy_m[k, 0], pose.y - walk.xy_m[k, 1])
        if record:
            c = np.asarray(pose.cov, dtype=np.float64)
            lines.append(
                _message(
                    ROBOT,
                    f"{key}-{k}",
                    _unix_s(walk.tms[k]),
                    float(pose.x),
                    float(pose.y),
                    floor,
                    scan,
                    (c[0, 0], c[0, 1], c[1, 1]),
                )
            )
    offset = getattr(pf, "rss_offset_db", None)
    return errors, lines, None if offset is None else float(offset)


UPDATE_OPTS: dict[str, Any] = {}  # --update-opt: UpdateOptions fields for every update


def update(radio_map: Any, lines: Sequence[str], floor: int, offsets: Mapping[str, float]) -> Any:
    """``radio_map`` updated from KONSENS lines, as ``haskond map update`` does."""
    from haskond.mapupdate import ReadStats, UpdateOptions, read_lines, update_map

    stats = ReadStats()
    scans = read_lines(lines, stats)
    if stats.malformed:
        raise RuntimeError(f"bench wrote malformed messages: {stats.errors}")
    opts = UpdateOptions(floor=floor, map_id=MAP_ID, offsets_db=dict(offsets), **UPDATE_OPTS)
    return update_map(radio_map, scans, opts)


def _stats(errors: Sequence[np.ndarray]) -> dict[str, float | None]:
    e = np.concatenate([x[SCORE_FROM_SCAN:] for x in errors]) if errors else np.empty(0)
    if not e.size:
        return {"mean_m": None, "p95_m": None}
    return {"mean_m": float(e.mean()), "p95_m": float(np.percentile(e, 95))}


def run(
    months: Sequence[int] = MONTHS,
    seeds: Sequence[int] = (0,),
    floors: Sequence[int] = uji.FLOORS,
    n_particles: int = 1000,
    filter_opts: Mapping[str, Any] | None = None,
    offset_opts: Mapping[str, Any] | None = None,
    policies: Sequence[str] = POLICIES,
    with_control: bool = True,
    with_offset: bool = True,
    max_steps: int | None = None,
    data_dir: Path = DATA_DIR,
) -> dict[str, Any]:
    """The whole benchmark; returns the ``--json`` object (errors in metres)."""
    opts = dict(filter_opts or {})
    loaded = {m: Month(m, data_dir) for m in sorted({1, *months, *CONTROL_MONTHS})}
    # errors[policy][floor][month] -> list over seeds of per-step arrays
    errs: dict[str, dict[int, dict[int, list[np.ndarray]]]] = {}
    updates: dict[str, list[dict[str, Any]]] = {}

    def add(policy: str, floor: int, month: int, e: np.ndarray) -> None:
        errs.setdefault(policy, {}).setdefault(floor, {}).setdefault(month, []).append(e)

    t0 = time.perf_counter()
    for floor in floors:
        stale = _map(loaded[1].trn.on_floor(floor))
        walks = {}
        for m, month in loaded.items():
            w = month.tst04.on_floor(floor).in_time_order()
            walks[m] = w if max_steps is None else w.select(np.arange(min(max_steps, len(w))))
        fresh = {m: _map(loaded[m].trn.on_floor(floor)) for m in loaded}
        for seed in seeds:
            self_maps = {p: stale for p in ("self", "self_no_nodes") if p in policies}
            for m in months:
                key = (seed, floor, m)
                if "stale" in policies:
                    add("stale", floor, m, run_walk(stale, walks[m], n_particles, key, opts)[0])
                    if offset_opts:  # month 01's map with the receiver-offset estimate
                        calibrated = {**opts, **offset_opts}
                        e = run_walk(stale, walks[m], n_particles, key, calibrated)[0]
                        add("stale_calibrated", floor, m, e)
                if "fresh" in policies or with_offset:
                    add("fresh", floor, m, run_walk(fresh[m], walks[m], n_particles, key, opts)[0])
                for p in self_maps:
                    radio_map = self_maps[p]
                    e, lines, offset = run_walk(
                        radio_map, walks[m], n_particles, key, opts, floor=floor, record=True
                    )
                    add(p, floor, m, e)
                    offsets = {} if offset is None else {ROBOT: offset}
                    if p == "self":  # the nodes' scans of the month go into the same update
                        lines = [*node_lines(loaded[m], floor), *lines]
                    done = update(radio_map, lines, floor, offsets)
                    self_maps[p] = done.radio_map
                    s = done.stats
                    updates.setdefault(p, []).append(
                        {
                            "floor": floor,
                            "seed": seed,
                            "month": m,
                            "aps": done.radio_map.n_aps,
                            "added": s.count("added"),
                            "retired": s.count("retired"),
                            "shifted": s.count("shifted"),
                            "robot_scans": s.scans_robot,
                            "weightless": s.scans_weightless,
                            "inconsistent": s.scans_inconsistent,
                            "level_db": round(s.level_shift_db, 2),
                        }
                    )
                if with_offset:
                    e = run_walk(fresh[m], walks[m], n_particles, key, opts, OFFSET_DB)[0]
                    add("offset_without", floor, m, e)
                    if offset_opts:
                        e = run_walk(
                            fresh[m], walks[m], n_particles, key, {**opts, **offset_opts}, OFFSET_DB
                        )[0]
                        add("offset_with", floor, m, e)
            if with_control:
                base02 = fresh[2]
                current = base02
                for m in CONTROL_MONTHS:
                    key = (seed, floor, m)
                    add(
                        "control_stale02",
                        floor,
                        m,
                        run_walk(base02, walks[m], n_particles, key, opts)[0],
                    )
                    e, lines, _ = run_walk(
                        current, walks[m], n_particles, key, opts, floor=floor, record=True
                    )
                    add("control_self02", floor, m, e)
                    current = update(current, lines, floor, {}).radio_map

    def policy_block(policy: str, fl: Sequence[int]) -> dict[str, Any] | None:
        if policy not in errs:
            return None
        by_month = [
            (m, [e for f in fl for e in errs[policy].get(f, {}).get(m, [])])
            for m in sorted({m for f in fl for m in errs[policy].get(f, {})})
        ]
        every = [e for _, es in by_month for e in es]
        return {
            **_stats(every),
            "per_month": [{"month": m, **_stats(es)} for m, es in by_month],
        }

    result: dict[str, Any] = {}
    groups = [(f"floor{f}", [f]) for f in floors] + [("both", list(floors))]
    for name, fl in groups:
        block: dict[str, Any] = {p: policy_block(p, fl) for p in policies}
        if "stale_calibrated" in errs:
            block["stale_calibrated"] = policy_block("stale_calibrated", fl)
        if with_control:
            block["control"] = {
                "stale02": policy_block("control_stale02", fl),
                "self02": policy_block("control_self02", fl),
            }
        block["targets"] = _targets(block)
        result[name] = block
    if with_offset:
        both = list(floors)
        no_reason = "run with --offset-opt none: no receiver-offset estimate (issue 14 §3)"
        result["offset8db"] = {
            "no_offset": _strip(policy_block("fresh", both)),
            "without_estimate": _strip(policy_block("offset_without", both)),
            "with_estimate": _strip(policy_block("offset_with", both)) if offset_opts else None,
        }
        if not offset_opts:
            result["offset8db"]["with_estimate_reason"] = no_reason
    result["updates"] = updates
    result["params"] = {
        "months": list(months),
        "seeds": list(seeds),
        "floors": list(floors),
        "particles": n_particles,
        "filter_opts": opts,
        "offset_opts": dict(offset_opts or {}),
        "update_opts": dict(UPDATE_OPTS),
        "score_from_scan": SCORE_FROM_SCAN + 1,
        "node_points": [list(p) for p in NODE_POINTS],
        "max_steps": max_steps,
        "dataset": "UJI library long-term, months 01-15: map trn01, nodes tst01, walk tst04",
    }
    result["time_s"] = round(time.perf_counter() - t0, 1)
    result["machine"] = machine()
    return result


def _strip(block: dict[str, Any] | None) -> dict[str, Any] | None:
    return None if block is None else {k: block[k] for k in ("mean_m", "p95_m")}


def _targets(block: Mapping[str, Any]) -> dict[str, Any]:
    """Issue 14 §5's targets on one group's figures (None where a policy did not run)."""
    fresh, own = block.get("fresh"), block.get("self")
    out: dict[str, Any] = {"self_over_fresh": None, "recovered_by_month_13": None}
    cal = block.get("stale_calibrated")
    if fresh and cal and fresh["mean_m"]:
        out["stale_calibrated_over_fresh"] = cal["mean_m"] / fresh["mean_m"]
    if fresh and own and fresh["mean_m"] and own["mean_m"] is not None:
        out["self_over_fresh"] = own["mean_m"] / fresh["mean_m"]
        f_m = {r["month"]: r["mean_m"] for r in fresh["per_month"]}
        late = [r for r in own["per_month"] if r["month"] >= RECOVERY_MONTH and r["month"] in f_m]
        if late:
            out["recovered_by_month_13"] = all(
                r["mean_m"] <= TARGET_SELF_RATIO * f_m[r["month"]] for r in late
            )
    ctl = block.get("control")
    if ctl and ctl["stale02"] and ctl["self02"]:
        out["control_not_worse"] = ctl["self02"]["mean_m"] <= ctl["stale02"]["mean_m"]
    return out


def _text(result: Mapping[str, Any]) -> str:
    p = result["params"]
    lines = [
        f"map aging, UJI library months {p['months'][0]:02d}-{p['months'][-1]:02d}: "
        f"{p['particles']} particles, seeds {p['seeds']}, mean/p95 from scan "
        f"{p['score_from_scan']} (m)",
        f"{'group':<8}{'policy':<16}{'mean_m':>8}{'p95_m':>8}",
    ]
    for group in [k for k in result if k.startswith("floor") or k == "both"]:
        for policy, block in result[group].items():
            if policy in ("targets", "control") or block is None:
                continue
            lines.append(f"{group:<8}{policy:<16}{block['mean_m']:>8.3f}{block['p95_m']:>8.3f}")
        for name, block in (result[group].get("control") or {}).items():
            if block is not None:
                label = f"control {name}"
                lines.append(f"{group:<8}{label:<16}{block['mean_m']:>8.3f}{block['p95_m']:>8.3f}")
        lines.append(f"{group:<8}targets: {result[group]['targets']}")
    if "offset8db" in result:
        lines.append(f"offset8db: {json.dumps(result['offset8db'])}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    ap = parser("Map aging on the UJI long-term data: stale, fresh and self-updated maps.")
    ap.add_argument("--particles", type=int, default=1000, help="particles per filter")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds (default: 0)")
    ap.add_argument("--months", type=int, nargs="+", default=list(MONTHS), help="months 2..15")
    ap.add_argument("--floors", type=int, nargs="+", choices=uji.FLOORS, default=list(uji.FLOORS))
    ap.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES))
    ap.add_argument(
        "--filter-opt",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword option for ParticleFilter in every run (repeatable)",
    )
    ap.add_argument(
        "--offset-opt",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra filter option of offset8db's with_estimate and of stale_calibrated "
        f"(repeatable; default {DEFAULT_OFFSET_OPT}; 'none' for no estimate)",
    )
    ap.add_argument(
        "--update-opt",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="haskond.mapupdate.UpdateOptions field for every update (repeatable)",
    )
    ap.add_argument(
        "--parts",
        nargs="+",
        choices=PARTS,
        default=list(PARTS),
        help="what to run: the policies, the no-runaway control, offset8db (default: all)",
    )
    ap.add_argument("--no-control", action="store_true", help="skip the no-runaway control")
    ap.add_argument("--no-offset", action="store_true", help="skip offset8db")
    ap.add_argument("--max-steps", type=int, default=None, help="first N steps of each walk")
    ap.add_argument("--data-dir", type=Path, default=DATA_DIR, help="the uji_longterm folder")
    args = ap.parse_args(argv)
    if any(not 2 <= m <= 15 for m in args.months):
        ap.error("--months must lie within 2..15")
    try:
        opts = parse_filter_opts(args.filter_opt)
        offset_opts = (
            {}
            if args.offset_opt == ["none"]
            else parse_filter_opts(args.offset_opt or [DEFAULT_OFFSET_OPT])
        )
        UPDATE_OPTS.update(parse_filter_opts(args.update_opt))
    except ValueError as err:
        ap.error(str(err))
    result = run(
        sorted(args.months),
        args.seeds,
        args.floors,
        args.particles,
        opts,
        offset_opts,
        args.policies if "policies" in args.parts else [],
        "control" in args.parts and not args.no_control,
        "offset" in args.parts and not args.no_offset,
        args.max_steps,
        args.data_dir,
    )
    emit(result, args.json, _text(result))


if __name__ == "__main__":
    main()
