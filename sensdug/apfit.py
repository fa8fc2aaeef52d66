"""Where an access point is: a robust log-distance path-loss fit to RSS at known positions.

[P] pure (numpy only). Model, fit and limits: ``docs/ap-positions.md``.

Model, for readings ``rss_i`` (dBm) at positions ``(x_i, y_i)`` (m)::

    rss_i = p0 - 10 * n * log10(r_i / 1 m),   r_i = sqrt((x - x_i)^2 + (y - y_i)^2 + h^2)

with the AP at ``(x, y)``, ``p0`` the RSS at 1 m (dBm), ``n`` the path-loss exponent and
``h`` a fixed height offset between AP and receivers (``FitOptions.height_m``, default 1 m;
it also keeps the model smooth under the AP). Fit: Levenberg-Marquardt on the four
parameters inside iteratively reweighted least squares with Huber weights (scale = 1.4826 x
the median absolute residual), from several starts (the strongest readings' positions and
their power-weighted centroid); the start whose solution has the smallest median absolute
residual wins. Uncertainty: Huber's M-estimator covariance ``c (J^T J)^-1`` at the solution,
``c`` the robust residual variance (:func:`_huber_variance`; the plain residual variance
``sum(r^2) / (m - 4)`` when no reading is down-weighted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
LN10 = math.log(10.0)
MAD_TO_SIGMA = 1.4826  # median absolute deviation -> sigma for Gaussian residuals
N_PARAMS = 4  # x, y, p0, n


@dataclass(frozen=True, slots=True)
class FitOptions:
    """Tunables of :func:`fit_ap` (defaults are what ``konsens aps estimate`` uses)."""

    height_m: float = 1.0  # AP above the receivers; also smooths the model at r -> 0
    min_positions: int = 5  # distinct positions needed: 4 parameters + 1 for the scale
    min_spread_m: float = 0.5  # RMS distance of the positions from their best line
    n_starts: int = 4  # strongest distinct positions tried as starts (+ their centroid)
    huber_k: float = 1.345  # Huber threshold in robust sigmas (95 % efficiency)
    min_scale_db: float = 0.1  # floor of the robust scale (noiseless data: MAD 0)
    max_outer: int = 30  # IRLS reweightings
    max_inner: int = 100  # LM steps per reweighting
    plausible_exponent: tuple[float, float] = (1.0, 6.0)
    area_margin: float = 0.5  # "outside_survey_area" beyond the box grown by this fraction

    def __post_init__(self) -> None:
        if not (self.height_m > 0 and math.isfinite(self.height_m)):
            # starts sit exactly on survey positions: r = 0 there without a height
            raise ValueError(f"height_m must be a finite number > 0, got {self.height_m}")
        if self.min_positions < N_PARAMS + 1:
            raise ValueError(f"min_positions must be >= {N_PARAMS + 1}, got {self.min_positions}")


@dataclass(frozen=True, slots=True)
class ApFit:
    """One AP's fit. ``status`` "ok" or "unidentifiable" (then ``reason`` says why and the
    numbers are NaN, ``cov`` None). ``cov``: 4 x 4 over (x_m, y_m, p0_dbm, exponent).
    ``sigma_pos_m``: square root of the larger eigenvalue of the position covariance (the
    1-sigma semi-major axis). ``scale_db``: the robust residual sigma. ``outliers``:
    readings more than 3 robust sigmas off. ``flags``: "implausible_exponent",
    "outside_survey_area", "not_converged"."""

    status: str
    reason: str
    x_m: float
    y_m: float
    p0_dbm: float
    exponent: float
    cov: tuple[tuple[float, ...], ...] | None
    sigma_x_m: float
    sigma_y_m: float
    sigma_pos_m: float
    scale_db: float
    rms_db: float
    n_positions: int
    outliers: int
    flags: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when the AP's position was estimated."""
        return self.status == "ok"


def _unidentifiable(reason: str, n_positions: int) -> ApFit:
    nan = math.nan
    return ApFit("unidentifiable", reason, nan, nan, nan, nan, None, nan, nan, nan, nan, nan,
                 n_positions, 0)  # fmt: skip


def predict_rss(params: ArrayLike, xy: ArrayLike, height_m: float = 1.0) -> FloatArray:
    """Model RSS (dBm) at ``xy`` ``(m, 2)`` m for ``params`` = (x_m, y_m, p0_dbm, exponent)."""
    x, y, p0, n = (float(v) for v in np.asarray(params, dtype=np.float64))
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    r2 = (x - pts[:, 0]) ** 2 + (y - pts[:, 1]) ** 2 + height_m**2
    return p0 - 5.0 * n * np.log10(r2)  # 10 n log10(r) = 5 n log10(r^2)


def _jacobian(p: FloatArray, xy: FloatArray, h: float) -> tuple[FloatArray, FloatArray]:
    dx = p[0] - xy[:, 0]
    dy = p[1] - xy[:, 1]
    r2 = dx * dx + dy * dy + h * h
    f = p[2] - 5.0 * p[3] * np.log10(r2)
    jac = np.empty((xy.shape[0], N_PARAMS))
    g = -10.0 * p[3] / LN10 / r2
    jac[:, 0] = g * dx
    jac[:, 1] = g * dy
    jac[:, 2] = 1.0
    jac[:, 3] = -5.0 * np.log10(r2)
    return f, jac


def _linear_p0_n(xy: FloatArray, rss: FloatArray, x: float, y: float, h: float) -> FloatArray:
    """p0 and n by least squares with the AP held at (x, y): the model is linear in them."""
    a = np.column_stack(
        [np.ones(len(rss)), -5.0 * np.log10((x - xy[:, 0]) ** 2 + (y - xy[:, 1]) ** 2 + h * h)]
    )
    sol, *_ = np.linalg.lstsq(a, rss, rcond=None)
    return np.array([x, y, sol[0], sol[1]])


def _lm(
    p: FloatArray, xy: FloatArray, rss: FloatArray, w: FloatArray, h: float, max_iter: int
) -> tuple[FloatArray, bool]:
    """Weighted Levenberg-Marquardt (Marquardt's diagonal scaling) from ``p``."""
    f, jac = _jacobian(p, xy, h)
    r = rss - f
    cost = float(np.sum(w * r * r))
    lam = 1e-3
    for _ in range(max_iter):
        jw = jac * w[:, None]
        hess = jac.T @ jw
        grad = jw.T @ r
        damp = np.diag(np.diag(hess) + 1e-12)
        while True:
            try:
                step = np.linalg.solve(hess + lam * damp, grad)
            except np.linalg.LinAlgError:
                step = np.zeros(N_PARAMS)
            trial = p + step
            f_t, jac_t = _jacobian(trial, xy, h)
            r_t = rss - f_t
            cost_t = float(np.sum(w * r_t * r_t))
            if cost_t <= cost:
                break
            lam *= 4.0
            if lam > 1e12:
                return p, True  # no step lowers the cost: a minimum (to round-off)
        # converged: the step no longer moves the parameters or lowers the cost materially
        done = cost - cost_t <= 1e-12 * (1.0 + cost) or bool(
            np.all(np.abs(step) <= 1e-9 * (1.0 + np.abs(p)))
        )
        p, jac, r, cost = trial, jac_t, r_t, cost_t
        lam = max(lam / 3.0, 1e-12)
        if done:
            return p, True
    return p, False


def _robust_scale(r: FloatArray, floor_db: float) -> float:
    return max(floor_db, MAD_TO_SIGMA * float(np.median(np.abs(r))))


def _solve(
    start: FloatArray, xy: FloatArray, rss: FloatArray, o: FitOptions
) -> tuple[FloatArray, FloatArray, float, bool]:
    """IRLS with Huber weights around LM: (params, weights, scale, converged)."""
    p = _linear_p0_n(xy, rss, float(start[0]), float(start[1]), o.height_m)
    w = np.ones(len(rss))
    converged = False
    scale = o.min_scale_db
    for _ in range(o.max_outer):
        p, inner_ok = _lm(p, xy, rss, w, o.height_m, o.max_inner)
        r = rss - predict_rss(p, xy, o.height_m)
        scale = _robust_scale(r, o.min_scale_db)
        a = np.abs(r)
        w_new = np.where(a <= o.huber_k * scale, 1.0, o.huber_k * scale / np.maximum(a, 1e-300))
        if inner_ok and float(np.max(np.abs(w_new - w))) < 1e-4:
            converged = True
            w = w_new
            break
        w = w_new
    return p, w, scale, converged


def _huber_variance(r: FloatArray, scale: float, k: float) -> float:
    """The variance factor of Huber's M-estimator covariance ``factor (J^T J)^-1``:
    ``K^2 scale^2 mean(psi^2) m / (m - 4) / mean(psi')^2`` with ``psi`` the clipped
    standardised residual and ``K = 1 + (4 / m) var(psi') / mean(psi')^2`` (Huber 1981,
    7.6); without outliers it is the residual variance ``sum(r^2) / (m - 4)``."""
    m = len(r)
    u = r / scale
    psi = np.clip(u, -k, k)
    dpsi = (np.abs(u) <= k).astype(np.float64)
    mean_d = max(float(dpsi.mean()), 1.0 / m)
    corr = 1.0 + N_PARAMS / m * float(dpsi.var()) / mean_d**2
    dof = max(m - N_PARAMS, 1)
    return corr**2 * scale**2 * float(np.sum(psi * psi)) / dof / mean_d**2


def _starts(xy: FloatArray, rss: FloatArray, n_starts: int) -> list[FloatArray]:
    order = np.argsort(-rss, kind="stable")
    starts: list[FloatArray] = []
    for i in order:
        if len(starts) == n_starts:
            break
        if not any(np.array_equal(xy[i], s) for s in starts):
            starts.append(xy[i].copy())
    top = order[: max(5, n_starts)]
    power = 10.0 ** ((rss[top] - rss[top].max()) / 10.0)  # mW, relative: no overflow
    starts.append((xy[top] * power[:, None]).sum(axis=0) / power.sum())
    return starts


def fit_ap(xy: ArrayLike, rss_dbm: ArrayLike, options: FitOptions | None = None) -> ApFit:
    """Fit one AP's position, RSS at 1 m and exponent to readings at known positions.

    ``xy`` ``(m, 2)`` receiver positions (m), ``rss_dbm`` ``(m,)`` RSS (dBm), one row per
    observation (a landmark's mean, say); rows must be finite. Unidentifiable (returned,
    not raised): fewer than ``min_positions`` distinct positions, positions (nearly)
    collinear (the AP's mirror image fits as well), a singular normal matrix.

    Raises:
        ValueError: shapes do not match or values are not finite.
    """
    o = options or FitOptions()
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    rss = np.asarray(rss_dbm, dtype=np.float64).reshape(-1)
    if pts.shape[0] != rss.shape[0]:
        raise ValueError(f"xy has {pts.shape[0]} rows but rss_dbm {rss.shape[0]} values")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(rss))):
        raise ValueError("positions and RSS must be finite")
    distinct = int(np.unique(pts, axis=0).shape[0]) if len(pts) else 0
    if distinct < o.min_positions:
        return _unidentifiable(
            f"heard at {distinct} distinct positions; needs at least {o.min_positions}",
            distinct,
        )
    centred = pts - pts.mean(axis=0)
    width_m = float(np.linalg.svd(centred, compute_uv=False)[1]) / math.sqrt(len(pts))
    if width_m < o.min_spread_m:
        return _unidentifiable(
            f"positions (nearly) collinear: {width_m:.2f} m RMS off their best line, "
            f"needs {o.min_spread_m:g} m (the AP's mirror image fits as well)",
            distinct,
        )
    best: tuple[float, FloatArray, FloatArray, float, bool] | None = None
    for start in _starts(pts, rss, o.n_starts):
        p, w, scale, conv = _solve(start, pts, rss, o)
        med = float(np.median(np.abs(rss - predict_rss(p, pts, o.height_m))))
        if best is None or med < best[0] - 1e-12:
            best = (med, p, w, scale, conv)
    assert best is not None
    _, p, _w, scale, converged = best
    f, jac = _jacobian(p, pts, o.height_m)
    r = rss - f
    hess = jac.T @ jac
    if not np.all(np.isfinite(hess)) or np.linalg.cond(hess) > 1e12:
        return _unidentifiable("singular normal matrix at the solution", distinct)
    cov = np.linalg.inv(hess) * _huber_variance(r, scale, o.huber_k)
    cov = (cov + cov.T) / 2.0
    pos_cov = cov[:2, :2]
    flags = []
    lo_n, hi_n = o.plausible_exponent
    if not lo_n <= p[3] <= hi_n:
        flags.append("implausible_exponent")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    grow = o.area_margin * (hi - lo)
    if np.any(p[:2] < lo - grow) or np.any(p[:2] > hi + grow):
        flags.append("outside_survey_area")
    if not converged:
        flags.append("not_converged")
    return ApFit(
        status="ok",
        reason="",
        x_m=float(p[0]),
        y_m=float(p[1]),
        p0_dbm=float(p[2]),
        exponent=float(p[3]),
        cov=tuple(tuple(float(v) for v in row) for row in cov),
        sigma_x_m=math.sqrt(max(float(cov[0, 0]), 0.0)),
        sigma_y_m=math.sqrt(max(float(cov[1, 1]), 0.0)),
        sigma_pos_m=math.sqrt(max(float(np.linalg.eigvalsh(pos_cov)[-1]), 0.0)),
        scale_db=scale,
        rms_db=float(np.sqrt(np.mean(r * r))),
        n_positions=distinct,
        outliers=int(np.sum(np.abs(r) > 3.0 * scale)),
        flags=tuple(flags),
    )
