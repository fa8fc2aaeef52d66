"""Offline calibration of the reported covariance (issue 16 §2): record the real benches'
clouds once per seed, then score covariance rules against the truth from the cache.

The covariance the filter reports never moves a particle or an estimate, so a rule can be
scored without running the filter again. ``record`` runs the cases of
``bench/real_wifine.py`` (floors 5 and 6: full survey, ``sparse.third``,
``sparse.two_thirds``; the ``multifloor`` test and val rides) and of ``bench/real_uji.py``
(floors 3 and 5, static and walk) through their own functions, with a ``ParticleFilter``
subclass that records at every ``estimate()``: the estimate, the particles' x-y covariance
before the inflation (``Estimator._inflate``'s input), the scans at one place, the map
spacing, the odometry's own pose (its increments composed), whether an update came since
the last estimate, the reported covariance and ``converged`` flag, and ``converged``'s
particle conditions alone (its ellipse-fits test left out, so a wider ellipse can be
judged offline). The benches pair each scored pose with its truth (``_inside_95`` /
``Calibration.add``, wrapped). The multifloor test rides' known-floor re-run
(``known_floor_mean_m``) is not a coverage figure and is not run here.

``score`` applies each rule of ``RULES`` to the cache and prints per case and seed the
fraction of scored scans whose truth lies in the rule's 95 % ellipse and the
``converged_fraction``; ``worst_miss`` is the largest distance of a figure outside the band
0.90-0.97 (0 when every figure is inside). Rules: ``current``, the covariance the filter
reported when the cache was recorded; ``default``, the filter's rule with the constants of
``FilterOptions`` (equal to ``current`` on a cache recorded with the default options);
``no_jump``, the same without the jump memory (before issue 16 §2); ``whole_jump``, the
opt-in rule before it (every jump counted whole, spread factor 1.6). ``--search`` also
scores the grid ``SEARCH`` around the defaults and prints the best ten.

    OMP_NUM_THREADS=1 nice -n 5 python bench/cov_calibration.py [--seeds 0 1 2]
        [--cache /tmp/cov_cal] [--parts wifine rides uji] [--filter-opt K=V ...]
        [--rerecord] [--rules current default no_jump whole_jump] [--search] [--json]

Missing caches (one per seed, part, particles and filter options) are recorded first:
about 5 CPU minutes a seed, most of it the WiFine cases at 5,000 particles. After a change
of the filter that moves particles (e.g. ``k_eff``), record again (``--rerecord``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as `python bench/cov_calibration.py` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import real_uji, real_wifine, uji
from bench.common import emit, parser
from bench.real_uji import parse_filter_opts

CHI2_2D_95 = 5.991464547107979
BAND = (0.90, 0.97)
CASES = (
    "wifine5/full",
    "wifine5/two_thirds",
    "wifine5/third",
    "wifine6/full",
    "wifine6/two_thirds",
    "wifine6/third",
    "rides/test",
    "rides/val",
    "uji3/static",
    "uji3/walk",
    "uji5/static",
    "uji5/walk",
)
FIELDS = (
    "case", "filt", "k", "x", "y", "theta", "tx", "ty", "scored", "updated", "P", "still",
    "spacing", "radius", "odo", "cov", "conv", "conv_free", "z", "ess", "weight",
)  # fmt: skip


class Recorder:
    """The rows of one recording: one per ``estimate()`` call."""

    def __init__(self) -> None:
        self.case = ""
        self.rows: dict[str, list[Any]] = {f: [] for f in FIELDS}
        self.filters = 0
        self.last_pose: Any = None
        self._stash: dict[str, Any] = {}

    def add(self, pf: Any, pose: Any) -> None:
        s = self._stash
        r = self.rows
        r["case"].append(self.case)
        r["filt"].append(pf._rec_id)
        r["k"].append(pf._rec_k)
        r["x"].append(pose.x)
        r["y"].append(pose.y)
        r["theta"].append(pose.theta)
        r["tx"].append(math.nan)
        r["ty"].append(math.nan)
        r["scored"].append(False)
        r["updated"].append(pf._rec_updated)
        r["P"].append(s["P"])
        r["still"].append(s["still"])
        r["spacing"].append(pf._rec_spacing)
        r["radius"].append(pf.converged_radius_m)
        r["odo"].append(tuple(pf._rec_odo))
        r["cov"].append(np.asarray(pose.cov, dtype=np.float64)[:2, :2].copy())
        r["conv"].append(bool(pose.converged))
        r["conv_free"].append(s["conv_free"])
        r["z"].append(float(pf.recovery.z))
        r["ess"].append(float(pose.ess) / pf.n)
        r["weight"].append(float(pose.cluster_weight))
        self.last_pose = pose
        self._stash = {}

    def truth(self, pose: Any, x_m: float, y_m: float, scored: bool) -> None:
        if pose is not self.last_pose:
            raise RuntimeError("a scored pose that is not the last estimate")
        self.rows["tx"][-1], self.rows["ty"][-1] = float(x_m), float(y_m)
        self.rows["scored"][-1] = scored

    def arrays(self) -> dict[str, np.ndarray]:
        return {f: np.asarray(v) for f, v in self.rows.items()}


def _recording_class(rec: Recorder) -> type:
    """A ``ParticleFilter`` that records every estimate into ``rec`` (its particles, weights
    and estimates are the plain filter's: the wrappers only read)."""
    from haskond.filter import ParticleFilter

    class RecordingFilter(ParticleFilter):
        def __init__(self, radio_map: Any, *args: Any, **kw: Any) -> None:
            super().__init__(radio_map, *args, **kw)
            rec.filters += 1
            self._rec_id = rec.filters
            self._rec_k = -1
            self._rec_odo = [0.0, 0.0, 0.0]
            self._rec_updated = False
            self._rec_spacing = float(radio_map.median_spacing_m())
            est = self.estimator
            inflate, converged = est._inflate, est._converged

            def _inflate(cov: np.ndarray, still_scans: int) -> None:
                rec._stash["P"] = cov[:2, :2].copy()
                rec._stash["still"] = int(still_scans)
                inflate(cov, still_scans)

            def _converged(*args: Any) -> bool:
                ok = converged(*args)
                saved = est._var_max_m2
                est._var_max_m2 = math.inf
                try:
                    rec._stash["conv_free"] = bool(converged(*args))
                finally:
                    est._var_max_m2 = saved
                return ok

            est._inflate = _inflate
            est._converged = _converged

        def predict(self, dx_m: float, dy_m: float, dtheta_rad: float) -> None:
            o = self._rec_odo
            c, s = math.cos(o[2]), math.sin(o[2])
            o[0] += c * dx_m - s * dy_m
            o[1] += s * dx_m + c * dy_m
            o[2] += dtheta_rad
            super().predict(dx_m, dy_m, dtheta_rad)

        def update(self, rss: Mapping[str, float]) -> bool:
            ok = super().update(rss)
            self._rec_updated = self._rec_updated or ok is not False
            return ok

        def estimate(self) -> Any:
            pose = super().estimate()
            self._rec_k += 1
            rec.add(self, pose)
            self._rec_updated = False
            return pose

    return RecordingFilter


@contextlib.contextmanager
def _patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


PARTS = ("wifine", "rides", "uji")


def record(
    seed: int,
    opts: Mapping[str, Any],
    part: str,
    wifine_particles: int = 5000,
    uji_particles: int = 1000,
    max_walks: int | None = None,
    max_scans: int | None = None,
) -> dict[str, np.ndarray]:
    """The cases of ``part`` (``PARTS``) at ``seed`` through the benches' own functions;
    the recorded rows."""
    import haskond.filter

    rec = Recorder()
    wf, ru = real_wifine, real_uji
    labels: list[str] = []
    run_filter, inside_95 = wf.run_filter, wf._inside_95

    def labelled_run_filter(*args: Any, **kw: Any) -> Any:
        rec.case = labels.pop(0)
        return run_filter(*args, **kw)

    def scoring_inside(pose: Any, x_m: float, y_m: float) -> bool:
        rec.truth(pose, x_m, y_m, scored=rec.rows["k"][-1] >= wf.SKIP_SCANS)
        return inside_95(pose, x_m, y_m)

    cal_add = ru.Calibration.add

    def scoring_add(self: Any, pose: Any, x_m: float, y_m: float) -> None:
        rec.truth(pose, x_m, y_m, scored=True)
        cal_add(self, pose, x_m, y_m)

    run_static, run_walk = ru.run_static, ru.run_walk

    def labelled_static(
        radio_map: Any, test: Any, n: int, s: int, floor: int, *a: Any, **kw: Any
    ) -> Any:
        rec.case = f"uji{floor}/static"
        return run_static(radio_map, test, n, s, floor, *a, **kw)

    def labelled_walk(
        radio_map: Any, walk: Any, n: int, s: int, floor: int, *a: Any, **kw: Any
    ) -> Any:
        rec.case = f"uji{floor}/walk"
        return run_walk(radio_map, walk, n, s, floor, *a, **kw)

    with contextlib.ExitStack() as stack:
        stack.enter_context(_patched(haskond.filter, "ParticleFilter", _recording_class(rec)))
        stack.enter_context(_patched(wf, "run_filter", labelled_run_filter))
        stack.enter_context(_patched(wf, "_inside_95", scoring_inside))
        stack.enter_context(_patched(ru.Calibration, "add", scoring_add))
        stack.enter_context(_patched(ru, "run_static", labelled_static))
        stack.enter_context(_patched(ru, "run_walk", labelled_walk))
        if part == "wifine":
            for floor in (5, 6):
                labels[:] = [f"wifine{floor}/{d}" for d in ("full", *wf.DENSITIES)]
                wf.run_floor(floor, wifine_particles, seed, opts, max_walks, max_scans, True)
        elif part == "rides":
            radio_map, names = wf.two_floor_map()
            for kind in ("test", "val"):
                labels[:] = [f"rides/{kind}"]
                walks = wf._cut(wf.load(kind, wf.MULTI_DIR), max_walks, max_scans)
                wf.run_filter(radio_map, walks, names, wifine_particles, seed, opts)
        elif part == "uji":
            steps = None if max_scans is None else max_scans * 10
            ru.run(uji.FLOORS, uji_particles, seed, opts, max_points=max_walks, max_steps=steps)
        else:
            raise ValueError(f"unknown part {part!r}; choose from {list(PARTS)}")
    return rec.arrays()


def cache_path(cache: Path, seed: int, part: str, opts: Mapping[str, Any], tag: str) -> Path:
    key = json.dumps({"opts": dict(opts), "tag": tag}, sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:10]
    return cache / f"seed{seed}_{part}_{digest}.npz"


def load_or_record(
    cache: Path,
    seed: int,
    parts: Sequence[str],
    opts: Mapping[str, Any],
    tag: str,
    rerecord: bool,
    **kw: Any,
) -> dict[str, np.ndarray]:
    """The rows of ``parts`` at ``seed``, from the cache or recorded into it; the filter
    ids of each part are offset so that they stay distinct."""
    chunks = []
    for part in parts:
        path = cache_path(cache, seed, part, opts, tag)
        if path.exists() and not rerecord:
            with np.load(path) as z:
                rows = {k: z[k] for k in z.files}
        else:
            rows = record(seed, opts, part, **kw)
            cache.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(path, **rows)
        chunks.append(rows)
    out: dict[str, np.ndarray] = {}
    offset = 0
    for rows in chunks:
        rows = dict(rows)
        rows["filt"] = rows["filt"] + offset
        offset = int(rows["filt"].max()) + 1 if len(rows["filt"]) else offset
        for f in FIELDS:
            out[f] = np.concatenate([out[f], rows[f]]) if f in out else rows[f]
    return out


# -- rules ------------------------------------------------------------------------------------

Rule = Callable[[dict[str, np.ndarray]], np.ndarray]


def base_cov(d: Mapping[str, np.ndarray], spread: float = 3.0, cap: int = 4, mapf: float = 0.10):
    """The filter's rule before the jump term: spread x sqrt(min(n, cap)) x P + mapf s^2 I."""
    a = spread * np.sqrt(np.minimum(np.maximum(d["still"], 1), cap))
    cov = d["P"] * a[:, None, None]
    cov[:, 0, 0] += mapf * d["spacing"] ** 2
    cov[:, 1, 1] += mapf * d["spacing"] ** 2
    return cov


def _mahal2(cov: np.ndarray, ex: float, ey: float) -> float:
    a, b, d = cov[0, 0], cov[0, 1], cov[1, 1]
    det = a * d - b * b
    if not det > 0:
        return math.inf
    return (d * ex * ex - 2 * b * ex * ey + a * ey * ey) / det


def jump_rule(
    d: Mapping[str, np.ndarray],
    base: np.ndarray,
    factor: float = 1.0,
    memory: float = 0.85,
    allow: float = 0.0,
    excess_form: str = "var",
) -> np.ndarray:
    """``base`` plus ``factor`` x J on x and y, J = max(memory x J, excess^2) (m^2), learnt
    at the first estimate after an update; the jump is the estimate's displacement beyond
    the odometry's motion since the last such estimate (``haskond.filter``'s jump memory).
    With ``allow`` > 0 only its part beyond the ellipse of Mahalanobis distance^2 ``allow``
    of the last such estimate's reported covariance counts: ``"len"``, the length beyond
    it, jump x (1 - sqrt(allow / d2)); ``"var"``, jump^2 x (1 - allow / d2)."""
    out = base.copy()
    filt, upd = d["filt"], d["updated"]
    x, y, th, odo = d["x"], d["y"], d["theta"], d["odo"]
    j_var = 0.0
    last = -1
    for i in range(len(x)):
        if i == 0 or filt[i] != filt[i - 1]:
            j_var, last = 0.0, -1
        if upd[i] and last >= 0:
            rot = th[last] - odo[last, 2]
            c, s = math.cos(rot), math.sin(rot)
            dx, dy = odo[i, 0] - odo[last, 0], odo[i, 1] - odo[last, 1]
            jx = x[i] - x[last] - (c * dx - s * dy)
            jy = y[i] - y[last] - (s * dx + c * dy)
            j2 = jx * jx + jy * jy
            if allow > 0.0:
                m2 = _mahal2(out[last], jx, jy)
                if not m2 > allow:
                    j2 = 0.0
                elif excess_form == "len":
                    j2 *= (1.0 - math.sqrt(allow / m2)) ** 2
                else:
                    j2 *= 1.0 - allow / m2
            j_var = max(memory * j_var, j2)
        if j_var > 0.0:
            out[i, 0, 0] += factor * j_var
            out[i, 1, 1] += factor * j_var
        if upd[i]:
            last = i
    return out


def rule_current(d: Mapping[str, np.ndarray]) -> np.ndarray:
    """The covariance the filter reported when the cache was recorded."""
    return d["cov"]


def rule_params(**over: float) -> dict[str, float]:
    """The filter's default covariance constants (``FilterOptions``), with ``over``."""
    from haskond.filter import FilterOptions

    fo = FilterOptions()
    p = {
        "spread": fo.cov_spread_factor,
        "cap": fo.cov_still_scans,
        "mapf": fo.cov_map_factor,
        "factor": fo.cov_jump_factor,
        "memory": fo.cov_jump_memory,
        "allow": fo.cov_jump_allow,
    }
    p.update(over)
    return p


def make_rule(p: Mapping[str, Any], form: str = "var") -> Rule:
    """The filter's covariance rule with the constants ``p`` (``rule_params``)."""

    def rule(d: Mapping[str, np.ndarray]) -> np.ndarray:
        base = base_cov(d, p["spread"], int(p["cap"]), p["mapf"])
        if p["factor"] <= 0.0:
            return base
        return jump_rule(d, base, p["factor"], p["memory"], p["allow"], form)

    return rule


RULES: dict[str, Callable[[], Rule]] = {
    "current": lambda: rule_current,
    # the filter's defaults (the jump memory counting what the reported spread does not
    # explain); equals "current" on a cache recorded with the default options
    "default": lambda: make_rule(rule_params()),
    # before issue 16 §2: the particles' spread, the scans at one place, the map term
    "no_jump": lambda: make_rule(rule_params(factor=0.0)),
    # the opt-in before it: every jump counted whole (docs/filter.md, seed 0 choice)
    "whole_jump": lambda: make_rule(rule_params(spread=1.6, memory=0.85, allow=0.0)),
}
SEARCH = {  # --search: the grid around the defaults
    "spread": (2.5, 3.0, 3.5),
    "factor": (0.5, 1.0, 2.0),
    "memory": (0.85, 0.9, 0.95),
    "allow": (4.0, 6.0, 9.0),
}


def inside(d: Mapping[str, np.ndarray], cov: np.ndarray) -> np.ndarray:
    """Per row: the truth inside the 95 % ellipse of ``cov``."""
    ex, ey = d["tx"] - d["x"], d["ty"] - d["y"]
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        m2 = (c * ex * ex - 2 * b * ex * ey + a * ey * ey) / det
    return (det > 0) & (m2 <= CHI2_2D_95)


def converged(d: Mapping[str, np.ndarray], cov: np.ndarray) -> np.ndarray:
    """``converged`` under ``cov``: the particle conditions and the ellipse fits the radius."""
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    vmax = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    return d["conv_free"] & (vmax <= d["radius"] ** 2 / CHI2_2D_95)


def miss(v: float) -> float:
    return max(0.0, BAND[0] - v, v - BAND[1])


def score(data: Mapping[int, Mapping[str, np.ndarray]], rule: Rule) -> dict[str, Any]:
    """Per case and seed: inside fraction and converged fraction; the worst miss."""
    per: dict[str, dict[str, dict[str, float]]] = {}
    worst = 0.0
    for seed, d in data.items():
        cov = rule(d)
        ins, conv = inside(d, cov), converged(d, cov)
        for case in CASES:
            m = (d["case"] == case) & d["scored"]
            if not m.any():
                continue
            v = float(ins[m].mean())
            worst = max(worst, miss(v))
            per.setdefault(case, {})[str(seed)] = {
                "inside_95_ellipse": round(v, 4),
                "converged_fraction": round(float(conv[m].mean()), 4),
            }
    return {"worst_miss": round(worst, 4), "cases": per}


def search(data: Mapping[int, Mapping[str, np.ndarray]], best: int = 10) -> list[dict[str, Any]]:
    """Every combination of ``SEARCH`` (the rest at the defaults), ranked by the worst
    miss of the band, then the summed misses, then the mean ``converged_fraction`` (the
    more the better): the ``best`` first."""
    import itertools

    rows = []
    keys = list(SEARCH)
    for values in itertools.product(*(SEARCH[k] for k in keys)):
        p = rule_params(**dict(zip(keys, values, strict=True)))
        r = score(data, make_rule(p))
        figs = [v for seeds in r["cases"].values() for v in seeds.values()]
        rows.append(
            {
                "params": p,
                "worst_miss": r["worst_miss"],
                "sum_miss": round(sum(miss(v["inside_95_ellipse"]) for v in figs), 4),
                "mean_converged": round(float(np.mean([v["converged_fraction"] for v in figs])), 4),
            }
        )
    rows.sort(key=lambda r: (r["worst_miss"], r["sum_miss"], -r["mean_converged"]))
    return rows[:best]


def _text(out: Mapping[str, Any]) -> str:
    lines = []
    for name, r in out["rules"].items():
        lines.append(f"rule {name}: worst miss of {BAND} {r['worst_miss']:.3f}")
        for case, seeds in r["cases"].items():
            figs = " ".join(
                f"s{s} {v['inside_95_ellipse']:.3f}/{v['converged_fraction']:.2f}"
                for s, v in seeds.items()
            )
            lines.append(f"  {case:<20} inside/converged {figs}")
    for r in out.get("search", []):
        lines.append(
            f"search: worst {r['worst_miss']:.3f} sum {r['sum_miss']:.3f} converged "
            f"{r['mean_converged']:.3f} {r['params']}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = parser("Offline scoring of covariance rules on the recorded real benches.")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/cov_cal"))
    ap.add_argument("--filter-opt", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--rerecord", action="store_true", help="record even if cached")
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    ap.add_argument("--rules", nargs="+", default=list(RULES), choices=list(RULES))
    ap.add_argument(
        "--search",
        action="store_true",
        help="also score the grid SEARCH around the defaults; print the best 10",
    )
    ap.add_argument("--wifine-particles", type=int, default=5000)
    ap.add_argument("--uji-particles", type=int, default=1000)
    ap.add_argument("--walks", type=int, default=None, help="quick check: first N walks/points")
    ap.add_argument("--scans", type=int, default=None, help="quick check: first N scans")
    args = ap.parse_args(argv)
    try:
        opts = parse_filter_opts(args.filter_opt)
    except ValueError as err:
        ap.error(str(err))
    kw = {
        "wifine_particles": args.wifine_particles,
        "uji_particles": args.uji_particles,
        "max_walks": args.walks,
        "max_scans": args.scans,
    }
    tag = json.dumps(kw, sort_keys=True)
    data = {
        s: load_or_record(args.cache, s, args.parts, opts, tag, args.rerecord, **kw)
        for s in args.seeds
    }
    out: dict[str, Any] = {
        "rules": {name: score(data, RULES[name]()) for name in args.rules},
        "params": {"seeds": args.seeds, "filter_opts": opts, **kw, "band": BAND},
    }
    if args.search:
        out["search"] = search(data)
    emit(out, args.json, _text(out))


if __name__ == "__main__":
    main()
