"""Quality report of a radio map: coverage, samples, APs.

[P] pure: :func:`report_map` turns a :class:`~haskond.radiomap.RadioMap` into a
:class:`MapReport` (numbers, ``to_dict()`` for JSON, ``text()`` for people). Drawing it is
:mod:`haskond.mapplot`. What each figure means: ``docs/map-building.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from haskond.errors import RadioMapError
from haskond.radiomap import RadioMap, normalize_bssid

MAX_GRID_CELLS = 1_000_000  # a coarser grid beyond this; a report must not eat the memory


@dataclass(frozen=True, slots=True)
class CoverageGrid:
    """The report's grid: ``nx`` x ``ny`` cells of ``cell_x_m`` x ``cell_y_m`` tiling the
    map bounds from ``(x0_m, y0_m)``; ``empty`` lists the centres (m) of cells with no
    landmark, row by row."""

    x0_m: float
    y0_m: float
    cell_x_m: float
    cell_y_m: float
    nx: int
    ny: int
    empty: tuple[tuple[float, float], ...]


@dataclass(frozen=True, slots=True)
class MapReport:
    """Figures of one radio map.

    ``samples_per_landmark``: scans taken at each landmark (``n_scans``), else the largest
    detection count of its row (a version-1 map), else ``None`` (no counts in the file).
    ``aps_per_landmark``: APs heard at each landmark. ``landmarks_per_ap``: landmarks that
    heard each AP (``bssids`` order). ``single_landmark_aps``: APs heard at exactly one.
    """

    n_landmarks: int
    n_aps: int
    bounds: tuple[float, float, float, float]
    median_spacing_m: float
    bssids: tuple[str, ...]
    positions: tuple[tuple[float, float], ...]
    samples_known: str  # "n_scans", "count" or "none"
    samples_per_landmark: tuple[int, ...] | None
    aps_per_landmark: tuple[int, ...]
    landmarks_per_ap: tuple[int, ...]
    single_landmark_aps: tuple[str, ...]
    grid: CoverageGrid

    @property
    def most_heard_ap(self) -> str | None:
        """The AP heard at the most landmarks (the first of equals); None without APs."""
        if not self.bssids:
            return None
        return self.bssids[int(np.argmax(self.landmarks_per_ap))]

    def choose_ap(self, bssid: str | None) -> str:
        """``bssid`` normalised if the map has it; the most heard AP when ``None``.

        Raises:
            RadioMapError: the map has no such AP.
        """
        if bssid is None:
            if self.most_heard_ap is None:
                raise RadioMapError("the map has no AP")
            return self.most_heard_ap
        name = normalize_bssid(bssid)
        if name not in self.bssids:
            raise RadioMapError(f"the map has no AP {name}")
        return name

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of every figure."""
        g = self.grid
        return {
            "landmarks": self.n_landmarks,
            "aps": self.n_aps,
            "bounds": list(self.bounds),
            "median_spacing_m": self.median_spacing_m,
            "samples_known": self.samples_known,
            "samples_per_landmark": _spread(self.samples_per_landmark),
            "aps_per_landmark": _spread(self.aps_per_landmark),
            "landmarks_without_ap": sum(1 for n in self.aps_per_landmark if n == 0),
            "grid": {
                "cell_m": [g.cell_x_m, g.cell_y_m],
                "cells": g.nx * g.ny,
                "empty_cells": len(g.empty),
                "empty_centers_m": [list(c) for c in g.empty],
            },
            "single_landmark_aps": list(self.single_landmark_aps),
            "most_heard_ap": self.most_heard_ap,
            "landmarks_per_ap": dict(zip(self.bssids, self.landmarks_per_ap, strict=True)),
        }

    def text(self, *, max_listed: int = 10) -> str:
        """The report as lines of text (lists cut after ``max_listed`` entries)."""
        b, g = self.bounds, self.grid
        lines = [
            f"landmarks: {self.n_landmarks}, APs: {self.n_aps}, bounds "
            f"({b[0]:g}, {b[1]:g})-({b[2]:g}, {b[3]:g}) m, median spacing "
            f"{self.median_spacing_m:.3g} m",
        ]
        what = {"n_scans": "scans", "count": "samples (most detections)"}
        if self.samples_per_landmark is None:
            lines.append("samples per landmark: unknown (the map has no counts)")
        else:
            spread = _spread_text(self.samples_per_landmark)
            lines.append(f"{what[self.samples_known]} per landmark: {spread}")
        lines.append(f"APs heard per landmark: {_spread_text(self.aps_per_landmark)}")
        deaf = [i for i, n in enumerate(self.aps_per_landmark) if n == 0]
        if deaf:
            lines.append(
                f"landmarks that heard no AP: {len(deaf)}: "
                + _listing(
                    [f"({self.positions[i][0]:g}, {self.positions[i][1]:g})" for i in deaf],
                    max_listed,
                )
            )
        lines.append(
            f"cells without data: {len(g.empty)} of {g.nx * g.ny} "
            f"({g.cell_x_m:.3g} x {g.cell_y_m:.3g} m cells)"
            + (
                ": centres " + _listing([f"({x:.3g}, {y:.3g})" for x, y in g.empty], max_listed)
                if g.empty
                else ""
            )
        )
        lines.append(
            f"APs heard at only one landmark: {len(self.single_landmark_aps)}"
            + (
                ": " + _listing(list(self.single_landmark_aps), max_listed)
                if self.single_landmark_aps
                else ""
            )
        )
        if self.most_heard_ap is not None:
            lines.append(
                f"most heard AP: {self.most_heard_ap} "
                f"({max(self.landmarks_per_ap)} of {self.n_landmarks} landmarks)"
            )
        return "\n".join(lines)


def _spread(values: tuple[int, ...] | None) -> dict[str, float] | None:
    if values is None:
        return None
    a = np.asarray(values, dtype=np.float64)
    return {"min": float(a.min()), "median": float(np.median(a)), "max": float(a.max())}


def _spread_text(values: tuple[int, ...]) -> str:
    s = _spread(values)
    assert s is not None
    return f"min {s['min']:g}, median {s['median']:g}, max {s['max']:g}"


def _listing(items: list[str], max_listed: int) -> str:
    more = len(items) - max_listed
    return ", ".join(items[:max_listed]) + (f" and {more} more" if more > 0 else "")


def coverage_grid(radio_map: RadioMap) -> CoverageGrid:
    """Cells of about the median landmark spacing tiling the bounds, and the empty ones.

    The bounds are split into ``max(1, round(width / spacing))`` columns (rows alike), so the
    cells tile them exactly and are within a factor 2/3..2 of the spacing; a landmark on a
    cell edge belongs to the cell above/right of it (the last cell keeps the far edge).
    """
    x0, y0, x1, y1 = radio_map.bounds
    spacing = radio_map.median_spacing_m()
    nx = max(1, round((x1 - x0) / spacing))
    ny = max(1, round((y1 - y0) / spacing))
    if nx * ny > MAX_GRID_CELLS:
        f = math.sqrt(nx * ny / MAX_GRID_CELLS)
        nx, ny = max(1, int(nx / f)), max(1, int(ny / f))
    cx, cy = (x1 - x0) / nx, (y1 - y0) / ny
    pos = radio_map.positions
    ix = np.clip(np.floor((pos[:, 0] - x0) / cx), 0, nx - 1).astype(np.intp)
    iy = np.clip(np.floor((pos[:, 1] - y0) / cy), 0, ny - 1).astype(np.intp)
    filled = np.zeros((ny, nx), dtype=bool)
    filled[iy, ix] = True
    ey, ex = np.nonzero(~filled)
    empty = tuple(
        (x0 + (i + 0.5) * cx, y0 + (j + 0.5) * cy)
        for j, i in zip(ey.tolist(), ex.tolist(), strict=True)
    )
    return CoverageGrid(x0, y0, cx, cy, nx, ny, empty)


def report_map(radio_map: RadioMap) -> MapReport:
    """The quality report of ``radio_map`` (allocates O(L x A) plus the grid)."""
    heard = ~np.isnan(radio_map.rss)
    if radio_map.n_scans is not None:
        samples: tuple[int, ...] | None = tuple(int(v) for v in radio_map.n_scans)
        known = "n_scans"
    elif radio_map.count is not None:
        samples = tuple(int(v) for v in radio_map.count.max(axis=1, initial=0))
        known = "count"
    else:
        samples, known = None, "none"
    per_ap = tuple(int(v) for v in heard.sum(axis=0))
    return MapReport(
        n_landmarks=radio_map.n_landmarks,
        n_aps=radio_map.n_aps,
        bounds=radio_map.bounds,
        median_spacing_m=radio_map.median_spacing_m(),
        bssids=radio_map.bssids,
        positions=tuple((float(x), float(y)) for x, y in radio_map.positions),
        samples_known=known,
        samples_per_landmark=samples,
        aps_per_landmark=tuple(int(v) for v in heard.sum(axis=1)),
        landmarks_per_ap=per_ap,
        single_landmark_aps=tuple(
            b for b, n in zip(radio_map.bssids, per_ap, strict=True) if n == 1
        ),
        grid=coverage_grid(radio_map),
    )
