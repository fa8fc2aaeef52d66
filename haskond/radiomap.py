"""Radio maps: RSS fingerprints of access points measured at known landmark positions.

[P] pure (file wrappers ``load``/``save``/``from_csv`` aside, which only read or write text).

A :class:`RadioMap` holds ``L`` landmarks (metres), ``A`` access points (BSSIDs, lower-case)
and an ``L x A`` matrix of mean RSS in dBm, NaN where the AP was not heard at a landmark;
optionally the per-cell standard deviation (dB), the detection count per landmark and AP and the
number of scans taken at each landmark (so that "not heard in 19 of 20 scans" is known). The
JSON file format is documented in ``docs/radio-map.md``.

Nearest-landmark lookup (the paper's eq. 6) is answered in O(1) per query point by
:class:`NearestLandmarkIndex`: a raster over the map bounds whose cells list every landmark
that can be the nearest for *some* point of the cell; a query measures the distance to those
few candidates only, so the answer equals brute force exactly (ties aside) at a cost of
``K`` distance evaluations per point instead of ``L``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haskond import jsontext
from haskond.errors import RadioMapError

FORMAT = "rfkon-radiomap"
VERSION = 2
"""The version a map without floors is written as (unchanged, so its content hash too)."""
FLOORS_VERSION = 3
"""The version a map with floors is written as."""
READ_VERSIONS = (1, 2, 3)
"""Version 2 adds ``n_scans`` per landmark (how many scans the survey took there); version
3 adds ``floor`` per landmark and the optional ``transitions`` list."""
RSS_MIN_DBM = -120.0
RSS_MAX_DBM = 0.0
DEFAULT_MARGIN_M = 1.0

FloatArray = NDArray[np.float64]


_BSSID = re.compile(r"[0-9a-f]{2}(?::[0-9a-f]{2}){5}")
_BSSID_DASHES = re.compile(r"[0-9a-f]{2}(?:-[0-9a-f]{2}){5}")


def normalize_bssid(bssid: str) -> str:
    """The canonical spelling of a BSSID: stripped, lower-case, ``:``-separated
    (``AA-BB-CC-DD-EE-FF`` -> ``aa:bb:cc:dd:ee:ff``)."""
    low = bssid.strip().lower()
    return low.replace("-", ":") if _BSSID_DASHES.fullmatch(low) else low


def is_bssid(text: str) -> bool:
    """True for a normalised BSSID: six lower-case hex pairs separated by ``:``."""
    return _BSSID.fullmatch(text) is not None


def _check_distinct_positions(pos: FloatArray, floors: NDArray[np.int64] | None) -> None:
    """RadioMapError naming the first two landmarks at the same position of one floor (one
    place is one landmark: its scans belong together, and the nearest-landmark lookup needs
    it). The same x-y on two floors is two landmarks."""
    key = pos if floors is None else np.column_stack([floors.astype(np.float64), pos])
    _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    if np.all(counts == 1):
        return
    k = int(np.argmax(counts > 1))
    same = np.flatnonzero(np.all(key == key[first[k]], axis=1))
    x, y = (float(v) for v in pos[same[0]])
    where = "" if floors is None else f" on floor {int(floors[same[0]])}"
    raise RadioMapError(
        f"landmarks {same[0]} and {same[1]} are both at ({x:g}, {y:g}) m{where}: one "
        "position, one landmark (merge their readings)"
    )


@dataclass(frozen=True, slots=True)
class Transition:
    """A place where the robot can change floor (a lift, a staircase): a disc of
    ``radius_m`` around ``(x_m, y_m)`` (m, map frame) joining ``floor_a`` and ``floor_b``."""

    floor_a: int
    floor_b: int
    x_m: float
    y_m: float
    radius_m: float

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of ``docs/radio-map.md``: ``floor_a, floor_b, x, y, radius_m``."""
        return {
            "floor_a": self.floor_a,
            "floor_b": self.floor_b,
            "x": self.x_m,
            "y": self.y_m,
            "radius_m": self.radius_m,
        }


def _transition(t: Transition | Mapping[str, Any], i: int) -> Transition:
    if isinstance(t, Transition):
        return t
    if not isinstance(t, Mapping):
        raise RadioMapError(f"transition {i} must be an object")
    try:
        fa, fb = t["floor_a"], t["floor_b"]
        if any(isinstance(f, bool) or not isinstance(f, int) for f in (fa, fb)):
            raise TypeError(f"floor_a and floor_b must be integers, got {fa!r}, {fb!r}")
        vals = [t["x"], t["y"], t["radius_m"]]
        if any(isinstance(v, bool) or not isinstance(v, int | float) for v in vals):
            raise TypeError("x, y and radius_m must be numbers")
    except (KeyError, TypeError) as err:
        raise RadioMapError(f"transition {i} is malformed: {err}") from err
    return Transition(int(fa), int(fb), float(vals[0]), float(vals[1]), float(vals[2]))


class RadioMap:
    """RSS fingerprints at landmarks. Immutable after construction (arrays are read-only).

    Args:
        positions: ``(L, 2)`` landmark positions, metres.
        bssids: ``A`` access-point identifiers (normalised to lower case; must be unique).
        rss: ``(L, A)`` mean RSS in dBm within -120..0, NaN where the AP was not heard.
        std: optional ``(L, A)`` standard deviation of the RSS samples, dB (NaN allowed).
        count: optional ``(L, A)`` number of detections behind each mean (0 where not heard).
        n_scans: optional ``(L,)`` number of scans taken at each landmark (>= 1, and >= every
            ``count`` of its row); with ``count`` it gives the detection rate.
        bounds: ``(xmin, ymin, xmax, ymax)`` of the mapped area in metres; default: the
            landmarks' bounding box grown by ``margin_m``. Every landmark must lie inside.
        margin_m: the margin used when ``bounds`` is not given.
        floors: optional ``(L,)`` integer floor of each landmark (a building is one map;
            the floors share the frame, the bounds and the AP columns). None: one floor.
        transitions: optional places where the floor can change (:class:`Transition` or
            dicts with ``floor_a, floor_b, x, y, radius_m``); only with ``floors``, each
            joining two different floors of the map, radius > 0.

    Raises:
        RadioMapError: naming the problem (shape mismatch, duplicate BSSID, RSS out of
        range, no landmarks, non-finite positions, two landmarks at one position of one
        floor, a BSSID that is not a MAC address, a negative count, landmark outside the
        bounds, more detections than scans, a floor that is not a whole number, a bad
        transition).
    """

    def __init__(
        self,
        positions: ArrayLike,
        bssids: Sequence[str],
        rss: ArrayLike,
        std: ArrayLike | None = None,
        count: ArrayLike | None = None,
        bounds: Sequence[float] | None = None,
        margin_m: float = DEFAULT_MARGIN_M,
        n_scans: ArrayLike | None = None,
        floors: ArrayLike | None = None,
        transitions: Sequence[Transition | Mapping[str, Any]] | None = None,
    ) -> None:
        pos = _as_float_array(positions, "positions")
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise RadioMapError(f"positions must be L x 2 (metres), got shape {pos.shape}")
        n_landmarks = pos.shape[0]
        if n_landmarks == 0:
            raise RadioMapError("a radio map needs at least one landmark")
        if not np.all(np.isfinite(pos)):
            raise RadioMapError("landmark positions must be finite numbers")
        names = tuple(normalize_bssid(str(b)) for b in bssids)
        if len(set(names)) != len(names):
            dupes = sorted({b for b in names if names.count(b) > 1})
            raise RadioMapError(f"duplicate BSSIDs: {', '.join(dupes)}")
        if any(not b for b in names):
            raise RadioMapError("empty BSSID in the radio map")
        bad = [b for b in names if not is_bssid(b)]
        if bad:
            raise RadioMapError(
                f"BSSID {bad[0]!r} is not a MAC address (aa:bb:cc:dd:ee:ff)"
                + (f"; {len(bad) - 1} more" if len(bad) > 1 else "")
            )
        values = _as_float_array(rss, "rss")
        if values.shape != (n_landmarks, len(names)):
            raise RadioMapError(
                f"rss must be L x A = {n_landmarks} x {len(names)}, got shape {values.shape}"
            )
        heard = ~np.isnan(values)
        if np.any(np.isinf(values)):
            raise RadioMapError("rss contains infinite values (use NaN for 'not heard')")
        out_of_range = heard & ((values < RSS_MIN_DBM) | (values > RSS_MAX_DBM))
        if np.any(out_of_range):
            i, j = (int(v) for v in np.argwhere(out_of_range)[0])
            raise RadioMapError(
                f"rss {values[i, j]} dBm at landmark {i}, AP {names[j]} is outside "
                f"{RSS_MIN_DBM:g}..{RSS_MAX_DBM:g} dBm"
            )
        self._positions = _frozen(pos)
        self._bssids = names
        self._rss = _frozen(values)
        self._std = None if std is None else _frozen(self._check_extra(std, "std", values))
        if self._std is not None and np.any(self._std[~np.isnan(self._std)] < 0):
            raise RadioMapError("std must not be negative")
        self._count = None
        if count is not None:
            c = np.asarray(count)
            if c.shape != values.shape:
                raise RadioMapError(f"count must have the shape of rss {values.shape}")
            if not np.all(np.isfinite(c)) or np.any(c < 0) or np.any(c != np.round(c)):
                raise RadioMapError("count must hold non-negative whole numbers")
            self._count = _frozen(c.astype(np.int64))
        self._n_scans = None
        if n_scans is not None:
            ns = np.asarray(n_scans, dtype=np.float64).reshape(-1)
            if ns.shape != (n_landmarks,):
                raise RadioMapError(f"n_scans must hold one number per landmark ({n_landmarks})")
            if not np.all(np.isfinite(ns)) or np.any(ns < 1) or np.any(ns != np.round(ns)):
                raise RadioMapError("n_scans must hold whole numbers >= 1")
            self._n_scans = _frozen(ns.astype(np.int64))
            if self._count is not None:
                over = self._count > self._n_scans[:, None]
                if np.any(over):
                    i, j = (int(v) for v in np.argwhere(over)[0])
                    raise RadioMapError(
                        f"count {int(self._count[i, j])} at landmark {i}, AP {names[j]} exceeds "
                        f"the {int(self._n_scans[i])} scans taken there"
                    )
            if self._count is not None:
                bad = (self._count == 0) & heard
                if np.any(bad):
                    i, j = (int(v) for v in np.argwhere(bad)[0])
                    raise RadioMapError(
                        f"landmark {i}, AP {names[j]} has an RSS but a detection count of 0"
                    )
        lo = pos.min(axis=0)
        hi = pos.max(axis=0)
        if bounds is None:
            if not margin_m >= 0:
                raise RadioMapError(f"margin_m must be >= 0, got {margin_m}")
            b = (lo[0] - margin_m, lo[1] - margin_m, hi[0] + margin_m, hi[1] + margin_m)
        else:
            if len(bounds) != 4:
                raise RadioMapError("bounds must be (xmin, ymin, xmax, ymax)")
            b = tuple(float(v) for v in bounds)  # type: ignore[assignment]
            if not all(math.isfinite(v) for v in b) or b[2] <= b[0] or b[3] <= b[1]:
                raise RadioMapError(f"bounds {b} are not a non-empty finite rectangle")
            if lo[0] < b[0] or lo[1] < b[1] or hi[0] > b[2] or hi[1] > b[3]:
                raise RadioMapError(f"a landmark lies outside the bounds {b}")
        if b[2] - b[0] <= 0 or b[3] - b[1] <= 0:
            raise RadioMapError("the map area is empty: give bounds or a margin > 0")
        self._bounds = (float(b[0]), float(b[1]), float(b[2]), float(b[3]))
        self._floors, self._transitions = _check_floors(floors, transitions, n_landmarks)
        _check_distinct_positions(pos, self._floors)
        self._floor_ids: tuple[int, ...] = (
            () if self._floors is None else tuple(int(f) for f in np.unique(self._floors))
        )
        self._floor_maps: dict[int, RadioMap] = {}
        self._spacing_m: float | None = None  # median_spacing_m, computed once (immutable)
        self._index: NearestLandmarkIndex | None = None

    @staticmethod
    def _check_extra(arr: ArrayLike, name: str, like: FloatArray) -> FloatArray:
        a = _as_float_array(arr, name)
        if a.shape != like.shape:
            raise RadioMapError(f"{name} must have the shape of rss {like.shape}, got {a.shape}")
        return a

    # -- properties -------------------------------------------------------------------------

    @property
    def positions(self) -> FloatArray:
        """``(L, 2)`` landmark positions, metres (read-only)."""
        return self._positions

    @property
    def bssids(self) -> tuple[str, ...]:
        """The ``A`` access points, lower-case, in column order."""
        return self._bssids

    @property
    def rss(self) -> FloatArray:
        """``(L, A)`` mean RSS, dBm; NaN where not heard (read-only)."""
        return self._rss

    @property
    def std(self) -> FloatArray | None:
        """``(L, A)`` RSS standard deviation, dB, or None when unknown."""
        return self._std

    @property
    def count(self) -> NDArray[np.int64] | None:
        """``(L, A)`` samples behind each mean, or None when unknown."""
        return self._count

    @property
    def n_scans(self) -> NDArray[np.int64] | None:
        """``(L,)`` scans taken at each landmark, or None when unknown (version-1 maps)."""
        return self._n_scans

    @property
    def floors(self) -> NDArray[np.int64] | None:
        """``(L,)`` floor of each landmark, or None for a map without floors (one floor)."""
        return self._floors

    @property
    def floor_ids(self) -> tuple[int, ...]:
        """The distinct floors, ascending; ``()`` for a map without floors."""
        return self._floor_ids

    @property
    def n_floors(self) -> int:
        """Number of floors (1 for a map without floors)."""
        return max(1, len(self._floor_ids))

    @property
    def transitions(self) -> tuple[Transition, ...]:
        """The declared floor-change places (empty: none declared)."""
        return self._transitions

    def floor_landmarks(self, floor: int) -> NDArray[np.intp]:
        """Indexes of the landmarks on ``floor`` (allocates). A map without floors: all.

        Raises RadioMapError for a floor the map does not have."""
        if self._floors is None:
            return np.arange(self.n_landmarks, dtype=np.intp)
        if floor not in self._floor_ids:
            raise RadioMapError(f"the map has no floor {floor} (floors {list(self._floor_ids)})")
        return np.flatnonzero(self._floors == floor).astype(np.intp)

    def floor_map(self, floor: int) -> RadioMap:
        """The landmarks of one floor as a map without floors, with this map's bounds and AP
        columns (an AP never heard on that floor is an all-NaN column). Cached: the map is
        immutable. A map without floors returns itself."""
        if self._floors is None:
            return self
        sub = self._floor_maps.get(floor)
        if sub is None:
            rows = self.floor_landmarks(floor)
            sub = RadioMap(
                self._positions[rows],
                self._bssids,
                self._rss[rows],
                std=None if self._std is None else self._std[rows],
                count=None if self._count is None else self._count[rows],
                bounds=self._bounds,
                n_scans=None if self._n_scans is None else self._n_scans[rows],
            )
            self._floor_maps[floor] = sub
        return sub

    def detection_rate(self) -> FloatArray | None:
        """``(L, A)`` fraction of a landmark's scans that detected each AP (allocates).

        None unless both ``count`` and ``n_scans`` are known.
        """
        if self._count is None or self._n_scans is None:
            return None
        return self._count / self._n_scans[:, None]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the mapped area, metres."""
        return self._bounds

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks ``L``."""
        return int(self._positions.shape[0])

    @property
    def n_aps(self) -> int:
        """Number of access points ``A``."""
        return len(self._bssids)

    def ap_index(self) -> dict[str, int]:
        """BSSID -> column index."""
        return {b: i for i, b in enumerate(self._bssids)}

    @property
    def nearest_index(self) -> NearestLandmarkIndex:
        """The O(1) nearest-landmark lookup structure (built on first use, then cached)."""
        if self._index is None:
            self._index = NearestLandmarkIndex(self._positions, self._bounds)
        return self._index

    def nearest_landmark(self, xy: ArrayLike, floor: int | None = None) -> NDArray[np.intp]:
        """Index of the nearest landmark for each of the ``(N, 2)`` points (allocates).

        ``floor``: only that floor's landmarks are candidates (the index returned is still
        this map's); None: every landmark (a map with floors compares x-y only)."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if floor is None or self._floors is None:
            return self.nearest_index.query(pts[:, 0], pts[:, 1])
        rows = self.floor_landmarks(floor)
        return rows[self.floor_map(floor).nearest_index.query(pts[:, 0], pts[:, 1])]

    def median_spacing_m(self) -> float:
        """Median distance from a landmark to its nearest neighbour on the same floor (area
        scale if L == 1). O(L^2) the first time; the map is immutable, so later calls
        return that value."""
        if self._spacing_m is None:
            if self._floors is None:
                self._spacing_m = _median_spacing(self._positions, self._bounds)
            else:
                nn = [
                    _nearest_distances(self._positions[self._floors == f]) for f in self._floor_ids
                ]
                self._spacing_m = _median_of(np.concatenate(nn), self._bounds)
        return self._spacing_m

    # -- equality and conversion ------------------------------------------------------------

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RadioMap):
            return NotImplemented
        return (
            self._bssids == other._bssids
            and self._bounds == other._bounds
            and _same(self._positions, other._positions)
            and _same(self._rss, other._rss)
            and _same(self._std, other._std)
            and _same(self._count, other._count)
            and _same(self._n_scans, other._n_scans)
            and _same(self._floors, other._floors)
            and self._transitions == other._transitions
        )

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        floors = f", floors={list(self._floor_ids)}" if self._floors is not None else ""
        return (
            f"RadioMap({self.n_landmarks} landmarks, {self.n_aps} APs, "
            f"bounds={self._bounds}{floors})"
        )

    def content_hash(self) -> str:
        """16 hex digits identifying the map's content (sha256 of its canonical JSON): a
        persisted pose and a recorded map swap name the map by it."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        """The JSON document of ``docs/radio-map.md`` (NaN written as null); version 2
        without floors (as before floors existed), version 3 with them."""
        doc: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION if self._floors is None else FLOORS_VERSION,
            "bounds": list(self._bounds),
            "bssids": list(self._bssids),
            "landmarks": [],
        }
        for i in range(self.n_landmarks):
            lm: dict[str, Any] = {
                "x": float(self._positions[i, 0]),
                "y": float(self._positions[i, 1]),
                "rss": _nan_to_none(self._rss[i]),
            }
            if self._std is not None:
                lm["std"] = _nan_to_none(self._std[i])
            if self._count is not None:
                lm["count"] = [int(c) for c in self._count[i]]
            if self._n_scans is not None:
                lm["n_scans"] = int(self._n_scans[i])
            if self._floors is not None:
                lm["floor"] = int(self._floors[i])
            doc["landmarks"].append(lm)
        if self._transitions:
            doc["transitions"] = [t.to_dict() for t in self._transitions]
        return doc

    @classmethod
    def from_dict(cls, doc: Any) -> RadioMap:
        """Inverse of :meth:`to_dict`. Raises :class:`RadioMapError` naming what is wrong."""
        if not isinstance(doc, dict):
            raise RadioMapError("a radio map document must be a JSON object")
        if doc.get("format") != FORMAT:
            raise RadioMapError(f"not a radio map: format is {doc.get('format')!r}, not {FORMAT!r}")
        version = doc.get("version")
        if version not in READ_VERSIONS or isinstance(version, bool):
            raise RadioMapError(f"unsupported radio map version {version!r}")
        for key in ("bssids", "landmarks"):
            if not isinstance(doc.get(key), list):
                raise RadioMapError(f"radio map field {key!r} must be a list")
        landmarks = doc["landmarks"]
        if not landmarks:
            raise RadioMapError("a radio map needs at least one landmark")
        a = len(doc["bssids"])
        dicts = [lm for lm in landmarks if isinstance(lm, dict)]
        has_std = all("std" in lm for lm in dicts)
        has_count = all("count" in lm for lm in dicts)
        has_scans = version >= 2 and all("n_scans" in lm for lm in dicts)
        has_floor = version >= 3 and all("floor" in lm for lm in dicts)
        keys = [("std", has_std), ("count", has_count)]
        if version >= 2:
            keys.append(("n_scans", has_scans))
        if version >= 3:
            keys.append(("floor", has_floor))
        for key, every in keys:
            if not every and any(key in lm for lm in dicts):
                raise RadioMapError(f"{key!r} must be given for every landmark or for none")
        pos, rss, std, cnt, scans, floors = [], [], [], [], [], []
        for i, lm in enumerate(landmarks):
            if not isinstance(lm, dict):
                raise RadioMapError(f"landmark {i} must be an object")
            try:
                pos.append((float(lm["x"]), float(lm["y"])))
                rss.append(_none_to_nan(lm["rss"], a, f"landmark {i} rss"))
                if has_std:
                    std.append(_none_to_nan(lm["std"], a, f"landmark {i} std"))
                if has_count:
                    cnt.append(_none_to_nan(lm["count"], a, f"landmark {i} count"))
                if has_scans:
                    if isinstance(lm["n_scans"], bool) or not isinstance(lm["n_scans"], int):
                        raise TypeError(f"n_scans must be a whole number, got {lm['n_scans']!r}")
                    scans.append(lm["n_scans"])
                if has_floor:
                    if isinstance(lm["floor"], bool) or not isinstance(lm["floor"], int):
                        raise TypeError(f"floor must be an integer, got {lm['floor']!r}")
                    floors.append(lm["floor"])
            except (KeyError, TypeError, ValueError, OverflowError) as err:
                raise RadioMapError(f"landmark {i} is malformed: {err}") from err
        if not all(isinstance(b, str) for b in doc["bssids"]):
            raise RadioMapError("bssids must be strings")
        bounds = doc.get("bounds")
        transitions = doc.get("transitions") if version >= 3 else None
        if transitions is not None and not isinstance(transitions, list):
            raise RadioMapError("radio map field 'transitions' must be a list")
        return cls(
            np.array(pos, dtype=np.float64),
            doc["bssids"],
            np.array(rss, dtype=np.float64),
            std=np.array(std, dtype=np.float64) if has_std else None,
            count=np.array(cnt, dtype=np.float64) if has_count else None,
            bounds=bounds,
            n_scans=np.array(scans, dtype=np.float64) if has_scans else None,
            floors=np.array(floors, dtype=np.int64) if has_floor else None,
            transitions=transitions,
        )

    def save(self, path: str | Path) -> None:
        """Write the JSON file (``docs/radio-map.md``); floats round-trip exactly."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> RadioMap:
        """Read a JSON radio map. Raises :class:`RadioMapError` for a malformed file."""
        try:
            doc = jsontext.decode(Path(path).read_bytes())
        except OSError as err:
            raise RadioMapError(f"{path}: cannot read: {err}") from err
        except jsontext.JsonTextError as err:
            if err.kind == "utf8":
                raise RadioMapError(f"{path}: cannot read: {err}") from None
            raise RadioMapError(f"{path}: not valid JSON: {err.detail}") from None
        try:
            return cls.from_dict(doc)
        except RadioMapError as err:
            raise RadioMapError(f"{path}: {err}") from err

    # -- builders ---------------------------------------------------------------------------

    @classmethod
    def from_samples(
        cls,
        positions: ArrayLike,
        bssids: Sequence[str],
        rss: ArrayLike,
        *,
        drop_unheard: bool = True,
        floors: ArrayLike | None = None,
        **kwargs: Any,
    ) -> RadioMap:
        """Build a map from raw survey samples.

        ``positions`` ``(S, 2)`` metres and ``rss`` ``(S, A)`` dBm (NaN = not detected), one
        row per scan. Rows at the same position are one landmark, and their number is the
        landmark's ``n_scans``; per AP the mean, standard deviation (ddof 0) and count of the
        *detected* values only. APs never detected are dropped when ``drop_unheard``.
        ``floors``: one integer floor per sample; rows at the same position on the same floor
        are one landmark (landmarks ordered by floor, then x, then y); None: one floor (the
        map has no floors). Other keyword arguments go to :class:`RadioMap`.
        """
        pos = _as_float_array(positions, "positions").reshape(-1, 2)
        values = _as_float_array(rss, "rss")
        names = [normalize_bssid(str(b)) for b in bssids]
        if values.ndim != 2 or values.shape != (pos.shape[0], len(names)):
            raise RadioMapError(
                f"samples: rss must be S x A = {pos.shape[0]} x {len(names)}, got {values.shape}"
            )
        if pos.shape[0] == 0:
            raise RadioMapError("no samples")
        landmark_floors = None
        if floors is None:
            uniq, inverse = np.unique(pos, axis=0, return_inverse=True)
        else:
            per_sample = _whole_numbers(floors, "floors")
            if per_sample.shape != (pos.shape[0],):
                raise RadioMapError(f"floors must hold one floor per sample ({pos.shape[0]})")
            keyed = np.column_stack([per_sample.astype(np.float64), pos])
            uniq_f, inverse = np.unique(keyed, axis=0, return_inverse=True)
            landmark_floors, uniq = uniq_f[:, 0].astype(np.int64), uniq_f[:, 1:]
        inverse = inverse.reshape(-1)
        heard = ~np.isnan(values)
        n_l, n_a = uniq.shape[0], len(names)
        count = np.zeros((n_l, n_a))
        total = np.zeros((n_l, n_a))
        total_sq = np.zeros((n_l, n_a))
        filled = np.where(heard, values, 0.0)
        np.add.at(count, inverse, heard.astype(np.float64))
        np.add.at(total, inverse, filled)
        np.add.at(total_sq, inverse, filled * filled)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = total / count
            var = np.maximum(total_sq / count - mean * mean, 0.0)
        mean[count == 0] = np.nan
        std = np.sqrt(var)
        std[count == 0] = np.nan
        n_scans = np.bincount(inverse, minlength=n_l)
        keep = count.sum(axis=0) > 0 if drop_unheard else np.ones(n_a, dtype=bool)
        if not np.any(keep):
            raise RadioMapError("no AP was detected in any sample")
        return cls(
            uniq,
            [n for n, k in zip(names, keep, strict=True) if k],
            mean[:, keep],
            std=std[:, keep],
            count=count[:, keep],
            n_scans=kwargs.pop("n_scans", n_scans),
            floors=landmark_floors,
            **kwargs,
        )

    @classmethod
    def from_csv_text(cls, text: str, **kwargs: Any) -> RadioMap:
        """Build a map from CSV text: one row per (landmark, AP) reading.

        Header ``x_m,y_m,bssid,rss_dbm`` and optionally ``scan`` (further columns ignored).
        With a ``scan`` column, rows with the same ``(x_m, y_m, scan)`` are one scan: the map
        knows how many scans were taken at each landmark (``n_scans``) and so how often each
        AP was missed. Without it, every row is its own sample, ``count`` is the number of
        rows, and ``n_scans`` is unknown. Landmarks are the distinct ``(x_m, y_m)`` pairs.
        Other keyword arguments go to :class:`RadioMap`.
        """
        reader = csv.DictReader(io.StringIO(text))
        need = {"x_m", "y_m", "bssid", "rss_dbm"}
        if reader.fieldnames is None or not need <= set(reader.fieldnames):
            raise RadioMapError(f"CSV radio map needs the columns {sorted(need)}")
        by_scan = "scan" in reader.fieldnames
        fieldnames = list(reader.fieldnames)
        columns = [*sorted(need), *(["scan"] if by_scan else [])]
        rows: list[tuple[float, float, str, float, str, int]] = []
        for row in reader:
            lineno = reader.line_num  # the row's last line: quoted fields may span lines
            missing = [k for k in columns if row.get(k) is None]
            if missing:
                raise RadioMapError(
                    f"CSV line {lineno}: too few fields: {len(fieldnames) - len(missing)} of "
                    f"{len(fieldnames)}, no {', '.join(missing)}"
                )
            x_m = _csv_number(row["x_m"], "x_m", lineno)
            y_m = _csv_number(row["y_m"], "y_m", lineno)
            rss_dbm = _csv_number(row["rss_dbm"], "rss_dbm", lineno)
            bssid = normalize_bssid(row["bssid"])
            if not bssid:
                raise RadioMapError(f"CSV line {lineno}: empty bssid")
            if not is_bssid(bssid):
                raise RadioMapError(
                    f"CSV line {lineno}: bssid {row['bssid']!r} is not a MAC address "
                    "(aa:bb:cc:dd:ee:ff)"
                )
            if not RSS_MIN_DBM <= rss_dbm <= RSS_MAX_DBM:
                raise RadioMapError(
                    f"CSV line {lineno}: rss_dbm {rss_dbm:g} is outside "
                    f"{RSS_MIN_DBM:g}..{RSS_MAX_DBM:g} dBm"
                )
            scan = row["scan"].strip() if by_scan else str(lineno)
            if not scan:
                raise RadioMapError(f"CSV line {lineno}: empty scan")
            rows.append((x_m, y_m, bssid, rss_dbm, scan, lineno))
        if not rows:
            raise RadioMapError("CSV radio map has no rows")
        names = sorted({r[2] for r in rows})
        col = {b: i for i, b in enumerate(names)}
        scan_row: dict[tuple[float, float, str], int] = {}
        for r in rows:
            scan_row.setdefault((r[0], r[1], r[4]), len(scan_row))
        sample = np.full((len(scan_row), len(names)), np.nan)
        for r in rows:
            i = scan_row[(r[0], r[1], r[4])]
            if not np.isnan(sample[i, col[r[2]]]):
                raise RadioMapError(
                    f"CSV line {r[5]}: AP {r[2]} read twice in scan {r[4]!r} at ({r[0]}, {r[1]})"
                )
            sample[i, col[r[2]]] = r[3]
        where = np.array([(k[0], k[1]) for k in scan_row], dtype=np.float64)
        if not by_scan:
            kwargs.setdefault("n_scans", None)
        return cls.from_samples(where, names, sample, **kwargs)

    @classmethod
    def from_csv(cls, path: str | Path, **kwargs: Any) -> RadioMap:
        """Read a CSV survey file (see :meth:`from_csv_text`)."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise RadioMapError(f"{path}: cannot read: {err}") from err
        try:
            return cls.from_csv_text(text, **kwargs)
        except RadioMapError as err:
            raise RadioMapError(f"{path}: {err}") from err


class Raster:
    """A regular grid from the lower-left corner of a rectangle: cell ``(ix, iy)`` covers
    ``[x0 + ix*cell_m, x0 + (ix+1)*cell_m) x [y0 + iy*cell_m, ...)``; flat index
    ``iy * nx + ix``. The grid reaches at least half a cell beyond the far edges, so every
    point of the rectangle, rounding included, falls in a cell without clipping.
    """

    def __init__(self, bounds: Sequence[float], cell_m: float) -> None:
        if not cell_m > 0:
            raise RadioMapError(f"raster cell must be > 0 m, got {cell_m}")
        x0, y0, x1, y1 = (float(v) for v in bounds)
        self.x0, self.y0, self.cell_m = x0, y0, float(cell_m)
        self.nx = math.floor((x1 - x0) / cell_m + 0.5) + 1
        self.ny = math.floor((y1 - y0) / cell_m + 0.5) + 1

    @property
    def n_cells(self) -> int:
        """Number of cells ``nx * ny``."""
        return self.nx * self.ny

    def centers(self) -> FloatArray:
        """``(G, 2)`` cell centres, metres, in flat-index order (allocates)."""
        xs = self.x0 + (np.arange(self.nx) + 0.5) * self.cell_m
        ys = self.y0 + (np.arange(self.ny) + 0.5) * self.cell_m
        gx, gy = np.meshgrid(xs, ys)
        return np.column_stack([gx.ravel(), gy.ravel()])

    def cell_of(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.intp]:
        """Flat cell index of each point, clipped into the raster (allocates)."""
        ix = np.clip(np.floor((np.asarray(x) - self.x0) / self.cell_m), 0, self.nx - 1).astype(
            np.intp
        )
        iy = np.clip(np.floor((np.asarray(y) - self.y0) / self.cell_m), 0, self.ny - 1).astype(
            np.intp
        )
        return iy * self.nx + ix


class CellIndexer:
    """Flat raster cell of up to ``n`` float32 points, into preallocated buffers.

    ``fill(xy, out)`` takes ``(2, m)`` positions in metres (``m <= n``) that lie inside the
    rectangle the raster was built for (the filter clamps its particles into it; no
    clipping is done here) and writes their cell indexes into ``out``. No allocation.
    """

    def __init__(self, raster: Raster, n: int) -> None:
        self.raster = raster
        self._xy = np.empty((2, n), np.float32)
        self._ixy = np.empty((2, n), np.intp)
        self._inv = np.float32(1.0 / raster.cell_m)
        self._off_x = float(np.float32(raster.x0) * self._inv)
        self._off_y = float(np.float32(raster.y0) * self._inv)

    def fill(self, xy: NDArray[np.float32], out: NDArray[np.intp]) -> NDArray[np.intp]:
        """Cell index of each column of ``xy`` into ``out`` (returned)."""
        m = xy.shape[1]
        c, ixy = self._xy[:, :m], self._ixy[:, :m]
        np.multiply(xy, self._inv, out=c)
        np.subtract(c[0], self._off_x, out=c[0])  # scalars: a (2, 1) broadcast costs more
        np.subtract(c[1], self._off_y, out=c[1])
        np.copyto(ixy, c, casting="unsafe")  # truncation == floor for c >= 0
        np.multiply(ixy[1], self.raster.nx, out=out)
        np.add(out, ixy[0], out=out)
        return out


def choose_cell_m(
    bounds: Sequence[float], spacing_m: float, per_spacing: float, max_cells: int
) -> float:
    """A raster cell size: ``spacing_m / per_spacing``, grown until at most ``max_cells``."""
    x0, y0, x1, y1 = bounds
    cell = max(spacing_m / per_spacing, 1e-3)
    area = (x1 - x0) * (y1 - y0)
    return max(cell, math.sqrt(area / max_cells) * 1.0001)


class NearestLandmarkIndex:
    """Exact nearest-landmark lookup in O(K) per point (K: candidates per raster cell).

    For each raster cell the candidates are the landmarks whose distance to the cell's
    rectangle is at most the smallest farthest-corner distance of any landmark: only those
    can be nearest for a point in the cell. ``candidates`` is ``(G, K)`` (short lists are
    padded with their first entry). Built once, from ``(L, 2)`` positions and the bounds.
    """

    MAX_CELLS = 1 << 16

    def __init__(self, positions: FloatArray, bounds: Sequence[float]) -> None:
        self.positions = positions
        spacing = _median_spacing(positions, bounds)
        self.raster = Raster(bounds, choose_cell_m(bounds, spacing, 3.0, self.MAX_CELLS))
        self.candidates = _nearest_candidates(positions, self.raster)
        self.k = int(self.candidates.shape[1])
        self.lx = np.ascontiguousarray(positions[:, 0])
        self.ly = np.ascontiguousarray(positions[:, 1])

    def query(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.intp]:
        """Nearest landmark index of each point (allocates; the filter's allocation-free
        lookup is in :class:`haskond.measurement.MeasurementModel`)."""
        xa = np.asarray(x, dtype=np.float64).reshape(-1)
        ya = np.asarray(y, dtype=np.float64).reshape(-1)
        cells = self.raster.cell_of(xa, ya)
        cand = self.candidates[cells]  # (N, K)
        d2 = (xa[:, None] - self.lx[cand]) ** 2 + (ya[:, None] - self.ly[cand]) ** 2
        best = cand[np.arange(cand.shape[0]), np.argmin(d2, axis=1)]
        r = self.raster
        outside = (
            (xa < r.x0)
            | (ya < r.y0)
            | (xa > r.x0 + r.nx * r.cell_m)
            | (ya > r.y0 + r.ny * r.cell_m)
        )
        if np.any(outside):  # the raster covers the bounds only: brute force beyond them
            d2o = (xa[outside, None] - self.lx) ** 2 + (ya[outside, None] - self.ly) ** 2
            best[outside] = np.argmin(d2o, axis=1)
        return best


def _nearest_candidates(positions: FloatArray, raster: Raster) -> NDArray[np.intp]:
    centers = raster.centers()
    half = raster.cell_m / 2.0
    lists: list[NDArray[np.intp]] = []
    chunk = max(1, 4_000_000 // max(1, positions.shape[0]))
    for start in range(0, centers.shape[0], chunk):
        c = centers[start : start + chunk]
        dx = np.abs(c[:, None, 0] - positions[None, :, 0])
        dy = np.abs(c[:, None, 1] - positions[None, :, 1])
        near = np.hypot(np.maximum(dx - half, 0.0), np.maximum(dy - half, 0.0))
        far = np.hypot(dx + half, dy + half)
        limit = far.min(axis=1, keepdims=True)
        ok = near <= limit * (1 + 1e-12) + 1e-12
        for row in ok:
            lists.append(np.flatnonzero(row))
    k = max(len(v) for v in lists)
    out = np.empty((len(lists), k), dtype=np.intp)
    for i, v in enumerate(lists):
        out[i, : len(v)] = v
        out[i, len(v) :] = v[0]
    out.setflags(write=False)
    return out


def _median_spacing(positions: FloatArray, bounds: Sequence[float]) -> float:
    return _median_of(_nearest_distances(positions), bounds)


def _median_of(nearest_m: FloatArray, bounds: Sequence[float]) -> float:
    """The median of the finite, positive nearest-neighbour distances (area scale if none)."""
    x0, y0, x1, y1 = bounds
    finite = nearest_m[np.isfinite(nearest_m) & (nearest_m > 0)]
    if finite.size == 0:
        return max(x1 - x0, y1 - y0) / 4.0
    return float(np.median(finite))


def _nearest_distances(positions: FloatArray) -> FloatArray:
    """Each landmark's distance to its nearest other landmark (inf for a lone one)."""
    n = positions.shape[0]
    if n < 2:
        return np.full(n, np.inf)
    best = np.full(n, np.inf)
    chunk = max(1, 2_000_000 // n)
    for s in range(0, n, chunk):
        d = np.hypot(
            positions[s : s + chunk, None, 0] - positions[None, :, 0],
            positions[s : s + chunk, None, 1] - positions[None, :, 1],
        )
        rows = np.arange(d.shape[0])
        d[rows, rows + s] = np.inf
        best[s : s + chunk] = d.min(axis=1)
    return best


def _whole_numbers(value: ArrayLike, name: str) -> NDArray[np.int64]:
    a = np.asarray(value)
    if a.dtype == bool or a.ndim != 1:
        raise RadioMapError(f"{name} must be a list of integers")
    f = _as_float_array(a, name)
    if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
        raise RadioMapError(f"{name} must hold whole numbers")
    return f.astype(np.int64)


def _check_floors(
    floors: ArrayLike | None,
    transitions: Sequence[Transition | Mapping[str, Any]] | None,
    n_landmarks: int,
) -> tuple[NDArray[np.int64] | None, tuple[Transition, ...]]:
    """The validated, read-only ``floors`` and the transitions of a map."""
    if floors is None:
        if transitions:
            raise RadioMapError("transitions need a map with floors")
        return None, ()
    fl = _whole_numbers(floors, "floors")
    if fl.shape != (n_landmarks,):
        raise RadioMapError(f"floors must hold one floor per landmark ({n_landmarks})")
    have = set(int(f) for f in np.unique(fl))
    out = []
    for i, raw in enumerate(transitions or ()):
        t = _transition(raw, i)
        if t.floor_a == t.floor_b or not {t.floor_a, t.floor_b} <= have:
            raise RadioMapError(
                f"transition {i} must join two different floors of the map "
                f"({sorted(have)}), got {t.floor_a} and {t.floor_b}"
            )
        if not all(math.isfinite(v) for v in (t.x_m, t.y_m)) or not t.radius_m > 0:
            raise RadioMapError(f"transition {i}: x, y must be finite and radius_m > 0")
        out.append(t)
    return _frozen(fl), tuple(out)


def _as_float_array(value: ArrayLike, name: str) -> FloatArray:
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise RadioMapError(f"{name} must be numeric: {err}") from err


def _frozen(a: NDArray[Any]) -> NDArray[Any]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _same(a: NDArray[Any] | None, b: NDArray[Any] | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))


def _nan_to_none(row: Iterable[float]) -> list[float | None]:
    return [None if math.isnan(v) else float(v) for v in row]


def _csv_number(text: str, column: str, lineno: int) -> float:
    """A finite number of a CSV field; RadioMapError naming the line and the column."""
    try:
        value = float(text)
    except ValueError:
        raise RadioMapError(f"CSV line {lineno}: {column}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise RadioMapError(f"CSV line {lineno}: {column}: {text!r} is not a finite number")
    return value


def _none_to_nan(row: Any, n: int, what: str) -> list[float]:
    if not isinstance(row, list) or len(row) != n:
        raise RadioMapError(f"{what} must be a list of {n} values (one per BSSID)")
    return [math.nan if v is None else float(v) for v in row]
