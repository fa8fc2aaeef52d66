"""The UJI library WiFi dataset (month 02) as numpy arrays, and a 3-NN fingerprinting baseline.

Data: ``bench/data/uji_lib_month02/`` (CC-BY-4.0; origin and citation in ``bench/data/README.md``).
Each set ``NAME`` is four CSV files with one sample a row:

* ``NAMErss.csv``: 620 AP columns, dBm, ``100`` = not detected (here: NaN);
* ``NAMEcrd.csv``: x (m), y (m), floor (3 or 5);
* ``NAMEtms.csv``: time stamp as the integer ``yyyymmddHHMMSSmmm`` (sorts like time);
* ``NAMEids.csv``: sample id.

The APs are anonymous: column ``i`` gets the invented, locally administered BSSID
``02:00:00:00:HH:LL`` with ``HHLL`` = ``i`` in hex (see :func:`ap_bssid`).

Pure numpy, no haskond import: the benchmark feeds these arrays to
``haskond.radiomap.RadioMap.from_samples`` and the particle filter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

DATA_DIR = Path(__file__).resolve().parent / "data" / "uji_lib_month02"
FLOORS = (3, 5)
NOT_DETECTED_DBM = 100.0  # the dataset's "not detected" marker (a positive dBm cannot occur)
KNN_MISSING_DBM = -105.0  # value of an AP missing from a scan or from a landmark, for 3-NN
POSITION_DECIMALS = 6  # positions equal to 1 µm are one point (the CSVs repeat the same text)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def ap_bssid(column: int) -> str:
    """The invented BSSID of AP column ``column`` (0-based): ``02:00:00:00:HH:LL``, lower-case."""
    if not 0 <= column <= 0xFFFF:
        raise ValueError(f"AP column {column} out of range 0..65535")
    return f"02:00:00:00:{column >> 8:02x}:{column & 0xFF:02x}"


@dataclass(frozen=True, slots=True)
class Samples:
    """Fingerprint samples of one set (or a selection of its rows).

    ``xy_m`` (S, 2) metres; ``floor`` (S,) int; ``rss_dbm`` (S, A) dBm, NaN = not detected;
    ``tms`` (S,) int ``yyyymmddHHMMSSmmm``; ``ids`` (S,) int; ``bssids`` A strings, one per
    column of ``rss_dbm``.
    """

    xy_m: FloatArray
    floor: IntArray
    rss_dbm: FloatArray
    tms: IntArray
    ids: IntArray
    bssids: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])

    def select(self, rows: NDArray[np.bool_] | NDArray[np.intp]) -> Samples:
        """The samples at ``rows`` (boolean mask or indexes), in that order. Allocates."""
        return Samples(
            self.xy_m[rows],
            self.floor[rows],
            self.rss_dbm[rows],
            self.tms[rows],
            self.ids[rows],
            self.bssids,
        )

    def on_floor(self, floor: int) -> Samples:
        """The samples taken on ``floor`` (3 or 5), in file order."""
        return self.select(self.floor == floor)

    def in_time_order(self) -> Samples:
        """The samples sorted by time stamp (stable: equal stamps keep file order)."""
        return self.select(np.argsort(self.tms, kind="stable"))

    def scan(self, row: int) -> dict[str, float]:
        """Row ``row`` as a scan: bssid -> dBm of the detected APs only."""
        values = self.rss_dbm[row]
        heard = np.flatnonzero(~np.isnan(values))
        return {self.bssids[j]: float(values[j]) for j in heard}


def load_set(name: str, data_dir: Path = DATA_DIR, suffix: str = ".csv") -> Samples:
    """Read set ``name`` (e.g. ``"trn01"``, ``"tst04"``) from ``data_dir``; ``suffix``
    ``".csv.gz"`` reads the long-term copy's compressed files.

    Raises ``ValueError`` when the four files disagree on the number of rows or the
    coordinates file does not have three columns.
    """
    rss = np.loadtxt(data_dir / f"{name}rss{suffix}", delimiter=",", dtype=np.float64, ndmin=2)
    crd = np.loadtxt(data_dir / f"{name}crd{suffix}", delimiter=",", dtype=np.float64, ndmin=2)
    tms = np.loadtxt(data_dir / f"{name}tms{suffix}", dtype=np.int64, ndmin=1)
    ids = np.loadtxt(data_dir / f"{name}ids{suffix}", dtype=np.int64, ndmin=1)
    if crd.shape[1] != 3:
        raise ValueError(f"{name}crd.csv: expected 3 columns (x, y, floor), got {crd.shape[1]}")
    n = rss.shape[0]
    if not crd.shape[0] == tms.shape[0] == ids.shape[0] == n:
        raise ValueError(
            f"{name}: row counts differ: rss {n}, crd {crd.shape[0]}, "
            f"tms {tms.shape[0]}, ids {ids.shape[0]}"
        )
    rss[rss == NOT_DETECTED_DBM] = np.nan
    bssids = tuple(ap_bssid(j) for j in range(rss.shape[1]))
    return Samples(crd[:, :2].copy(), crd[:, 2].astype(np.int64), rss, tms, ids, bssids)


def training(floor: int, data_dir: Path = DATA_DIR) -> Samples:
    """The training set (``trn01``) of ``floor``: input for the radio map."""
    return load_set("trn01", data_dir).on_floor(floor)


def static_test(floor: int, data_dir: Path = DATA_DIR) -> Samples:
    """Test set ``tst01`` of ``floor``: repeated samples at the training positions."""
    return load_set("tst01", data_dir).on_floor(floor)


def walk(floor: int, data_dir: Path = DATA_DIR) -> Samples:
    """Test set ``tst04`` of ``floor`` in time order: a slow walk along lines 0.89 m apart."""
    return load_set("tst04", data_dir).on_floor(floor).in_time_order()


def group_positions(xy_m: FloatArray) -> tuple[FloatArray, IntArray]:
    """Distinct positions of ``xy_m`` (S, 2) m, in order of first appearance.

    Returns ``(positions (L, 2), group (S,))`` with ``positions[group[s]]`` the position of
    sample ``s``. Positions equal to ``POSITION_DECIMALS`` decimals (m) are one.
    """
    key = np.round(np.asarray(xy_m, dtype=np.float64), POSITION_DECIMALS)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first, kind="stable")  # unique() sorts; restore first-appearance order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return key[first[order]], rank[inverse].astype(np.int64)


@dataclass(frozen=True, slots=True)
class Fingerprints:
    """A radio map as plain arrays (what ``RadioMap.from_samples`` is contracted to build).

    ``positions`` (L, 2) m; ``bssids`` A strings; ``rss_dbm`` (L, A) mean of the detected
    values, NaN where never detected; ``std_db`` (L, A) population std of the detected
    values, NaN where never detected; ``count`` (L, A) detections per cell.
    """

    positions: FloatArray
    bssids: tuple[str, ...]
    rss_dbm: FloatArray
    std_db: FloatArray
    count: IntArray


def fingerprints(samples: Samples) -> Fingerprints:
    """Group ``samples`` by position; per AP mean/std/count of the detected values only.

    APs never detected in ``samples`` are dropped. Landmarks are in order of first appearance.
    """
    positions, group = group_positions(samples.xy_m)
    heard = ~np.isnan(samples.rss_dbm)
    keep = np.flatnonzero(heard.any(axis=0))
    rss = np.where(heard, samples.rss_dbm, 0.0)[:, keep]
    heard = heard[:, keep]
    n_landmarks = positions.shape[0]
    count = np.zeros((n_landmarks, keep.size), dtype=np.int64)
    total = np.zeros((n_landmarks, keep.size))
    total_sq = np.zeros((n_landmarks, keep.size))
    np.add.at(count, group, heard.astype(np.int64))
    np.add.at(total, group, rss)
    np.add.at(total_sq, group, rss * rss)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        var = np.maximum(total_sq / count - mean * mean, 0.0)  # round-off can go below 0
    mean[count == 0] = np.nan
    std = np.sqrt(var)
    std[count == 0] = np.nan
    bssids = tuple(samples.bssids[j] for j in keep)
    return Fingerprints(positions, bssids, mean, std, count)


def align(rss_dbm: FloatArray, bssids: Sequence[str], to_bssids: Sequence[str]) -> FloatArray:
    """Columns of ``rss_dbm`` (M, A) reordered to ``to_bssids`` (B); NaN for unknown ones."""
    column = {b: j for j, b in enumerate(bssids)}
    rss_dbm = np.asarray(rss_dbm, dtype=np.float64)
    out = np.full((rss_dbm.shape[0], len(to_bssids)), np.nan)
    src = np.array([column.get(b, -1) for b in to_bssids], dtype=np.intp)
    found = src >= 0
    out[:, found] = rss_dbm[:, src[found]]
    return out


def knn_locate(
    map_positions: FloatArray,
    map_rss_dbm: FloatArray,
    scans_dbm: FloatArray,
    k: int = 3,
    missing_dbm: float = KNN_MISSING_DBM,
) -> FloatArray:
    """Single-scan k-nearest-neighbour fingerprinting: one position (m) per scan.

    ``map_positions`` (L, 2) m and ``map_rss_dbm`` (L, A) dBm are the map; ``scans_dbm``
    (M, A) dBm has the same AP columns (see :func:`align`). NaN, on either side, counts as
    ``missing_dbm``. Distance: Euclidean in dBm over the A APs; ties go to the landmark that
    comes first. Returns (M, 2): the plain mean of the ``k`` nearest landmarks.
    """
    fp = np.nan_to_num(np.asarray(map_rss_dbm, dtype=np.float64), nan=missing_dbm)
    sc = np.nan_to_num(np.asarray(scans_dbm, dtype=np.float64), nan=missing_dbm)
    if fp.shape[1] != sc.shape[1]:
        raise ValueError(f"map has {fp.shape[1]} APs, scans have {sc.shape[1]}")
    if not 1 <= k <= fp.shape[0]:
        raise ValueError(f"k = {k} needs 1..{fp.shape[0]} landmarks")
    # M x L squared distances, exact (no |a|^2 + |b|^2 - 2ab cancellation): L is small.
    d2 = np.empty((sc.shape[0], fp.shape[0]))
    for j in range(fp.shape[0]):
        diff = sc - fp[j]
        d2[:, j] = np.einsum("ma,ma->m", diff, diff)
    nearest = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return np.asarray(map_positions, dtype=np.float64)[nearest].mean(axis=1)


def error_stats(errors_m: FloatArray) -> dict[str, float | int]:
    """Mean, median, 95th percentile and max of positioning errors (m), and their number."""
    e = np.asarray(errors_m, dtype=np.float64)
    return {
        "mean_m": float(e.mean()),
        "median_m": float(np.median(e)),
        "p95_m": float(np.percentile(e, 95)),
        "max_m": float(e.max()),
        "n": int(e.size),
    }
