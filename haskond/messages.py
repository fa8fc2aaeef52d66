"""What the daemon publishes and accepts over MQTT, and the persisted pose (``docs/mqtt.md``).

[P] pure: records and dicts in, JSON text out (and back, validated). Times are given:
``stamp`` is Unix seconds, computed by the caller from an event's monotonic ``t_s`` and the
wall-minus-monotonic offset it took once at start.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from haskond import jsontext
from haskond.pose import Pose

FRAME_ID = "map"
STATE_FORMAT = "haskond-pose"
STATE_VERSION = 1

Localization = Literal["global", "converged", "lost"]
"""``global``: not converged since the start (or a reset); ``converged``; ``lost``: was
converged, is not any more."""


class MessageError(ValueError):
    """An incoming message (or the state file) is malformed; the text says what is wrong."""


@dataclass(frozen=True, slots=True)
class Health:
    """The health fields every pose and status message carries."""

    localization: Localization
    scan_age_s: float | None  # since the last scan that reached the filter; None: none yet
    odom_age_s: float | None  # since the last DSK bytes; None: none yet
    dropped_frames: int  # DSK frames lost (seq gaps) + bad checksums + chunks lost to a full queue
    failed_scans: int  # iw runs that failed (busy, down, not permitted, ...)


def _age(v: float | None) -> float | None:
    return None if v is None else round(max(0.0, v), 3)


def pose_message(
    pose: Pose,
    *,
    robot: str,
    stamp: float,
    health: Health,
    seq: int,
    matched_aps: int,
    source: Literal["filter", "odometry"] = "filter",
) -> dict[str, Any]:
    """The ``rfkon/<robot>/pose`` object (DESIGN.md fields first, then extras; ``floor``
    only on a map with floors).

    ``source`` "filter": the filter's estimate after a scan update or a prediction;
    "odometry": that estimate moved on by the odometry since
    (``haskond.core.Localizer.pose_now``).
    """
    msg = {
        "stamp": stamp,
        "robot": robot,
        "frame_id": FRAME_ID,
        "x": pose.x,
        "y": pose.y,
        "theta": pose.theta,
        "cov": [float(v) for v in pose.cov.reshape(-1)],
        "converged": pose.converged,
        "lost": health.localization == "lost",
        "localization": health.localization,
        "n_particles": pose.n_particles,
        "ess": pose.ess,
        "cluster_weight": pose.cluster_weight,
        "scan_age_s": _age(health.scan_age_s),
        "odom_age_s": _age(health.odom_age_s),
        "dropped_frames": health.dropped_frames,
        "failed_scans": health.failed_scans,
        "matched_aps": matched_aps,
        "source": source,
        "seq": seq,
    }
    if pose.floor is not None:
        msg["floor"] = pose.floor
    return msg


def status_online(
    *, robot: str, stamp: float, health: Health, inputs: Mapping[str, str], extra: Mapping[str, Any]
) -> dict[str, Any]:
    """The retained ``rfkon/<robot>/status`` object while running."""
    return {
        "state": "online",
        "robot": robot,
        "stamp": stamp,
        "localization": health.localization,
        "scan_age_s": _age(health.scan_age_s),
        "odom_age_s": _age(health.odom_age_s),
        "dropped_frames": health.dropped_frames,
        "failed_scans": health.failed_scans,
        "inputs": dict(inputs),
        **dict(extra),
    }


def status_offline(*, robot: str, reason: str, stamp: float | None = None) -> dict[str, Any]:
    """The retained ``offline`` status (a clean stop) and the last will (``stamp`` None)."""
    return {"state": "offline", "robot": robot, "reason": reason, "stamp": stamp}


def particles_message(
    particles: np.ndarray, weights: np.ndarray, *, robot: str, stamp: float, max_count: int
) -> dict[str, Any]:
    """A downsampled cloud: every k-th particle (no randomness), at most ``max_count``.

    ``x``, ``y`` in m (mm resolution), ``theta`` rad (mrad), ``w`` the weights renormalised
    over the sample.
    """
    n = len(particles)
    step = max(1, math.ceil(n / max(1, max_count)))
    p = np.asarray(particles[::step], dtype=np.float64)
    w = np.asarray(weights[::step], dtype=np.float64)
    total = float(w.sum())
    w = w / total if total > 0 else np.full(len(w), 1.0 / max(1, len(w)))
    return {
        "stamp": stamp,
        "robot": robot,
        "frame_id": FRAME_ID,
        "n_particles": n,
        "x": [round(v, 3) for v in p[:, 0].tolist()],
        "y": [round(v, 3) for v in p[:, 1].tolist()],
        "theta": [round(v, 3) for v in p[:, 2].tolist()],
        "w": [float(f"{v:.4g}") for v in w.tolist()],
    }


def dumps(obj: Mapping[str, Any]) -> str:
    """Compact JSON, floats as repr (round-trip exact); NaN refused."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


# --------------------------------------------------------------------------- initial pose


@dataclass(frozen=True, slots=True)
class InitialPose:
    """A validated initial pose: metres, radians, 3 x 3 covariance (m², m·rad, rad²)."""

    x: float
    y: float
    theta: float
    cov: tuple[float, ...]  # 9 numbers, row-major


DEFAULT_INITIAL_COV = (0.25, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 0.0, 0.1)
"""Used when an initial pose comes without ``cov``: 0.5 m and 0.32 rad (1-sigma)."""


def _finite(v: Any) -> float | None:
    """``v`` as a finite float, or None (not a number, a bool, NaN, infinite, or an integer
    too large for a float: JSON allows any number of digits)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def _show(v: Any) -> str:
    """A short ``repr`` for an error message (a 400-digit number is not echoed whole)."""
    if isinstance(v, int) and not isinstance(v, bool) and v.bit_length() > 64:
        return f"an integer of {len(str(abs(v)))} digits"
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _number(doc: Mapping[str, Any], key: str) -> float:
    f = _finite(doc.get(key))
    if f is None:
        raise MessageError(f"{key!r} must be a finite number, got {_show(doc.get(key))}")
    return f


MAX_INITIALPOSE_BYTES = 4096
"""An initial pose is about 100 bytes; anything longer is refused before JSON parsing."""
MAX_HEADING_VAR_RAD2 = math.pi**2
"""A heading 1-sigma of pi is already a uniform heading; more is not a belief."""


def _decode_json(payload: bytes | str) -> Any:
    """The JSON document of an inbound payload; MessageError for anything else (too large,
    not UTF-8, lone surrogates, not JSON, nested too deeply)."""
    if len(payload) > MAX_INITIALPOSE_BYTES:
        raise MessageError(f"payload of {len(payload)} bytes is too large")
    try:
        return jsontext.decode(payload)
    except jsontext.JsonTextError as err:
        raise MessageError(str(err)) from None


def parse_initial_pose(
    payload: bytes | str, bounds: tuple[float, float, float, float]
) -> InitialPose:
    """Validate an ``initialpose`` payload ``{"x", "y", "theta", "cov"}`` (``cov`` optional).

    At most :data:`MAX_INITIALPOSE_BYTES` of UTF-8 JSON. ``x, y`` must lie in the map
    ``bounds`` (xmin, ymin, xmax, ymax); ``cov`` 9 finite numbers forming a symmetric
    positive-definite matrix whose position variances are at most the map's extent squared
    (at least 1 m²) and whose heading variance is at most pi². Raises MessageError, and
    nothing else, whatever the payload.
    """
    doc = _decode_json(payload)
    if not isinstance(doc, dict):
        raise MessageError("must be a JSON object")
    x, y, theta = _number(doc, "x"), _number(doc, "y"), _number(doc, "theta")
    x0, y0, x1, y1 = bounds
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        raise MessageError(f"({x}, {y}) is outside the map bounds {bounds}")
    raw = doc.get("cov", list(DEFAULT_INITIAL_COV))
    if not isinstance(raw, list) or len(raw) != 9:
        raise MessageError("'cov' must be a list of 9 numbers (3 x 3, row-major)")
    values = [_finite(v) for v in raw]
    if any(v is None for v in values):
        raise MessageError("'cov' must hold finite numbers")
    c = np.array(values, dtype=np.float64).reshape(3, 3)
    extent_m = max(x1 - x0, y1 - y0, 1.0)
    if max(c[0, 0], c[1, 1]) > extent_m**2 or c[2, 2] > MAX_HEADING_VAR_RAD2:
        raise MessageError(
            f"'cov' variances must be at most {extent_m**2:.4g} m² (the map's extent squared) "
            f"and {MAX_HEADING_VAR_RAD2:.4g} rad²"
        )
    if not np.allclose(c, c.T, rtol=1e-6, atol=1e-9):
        raise MessageError("'cov' is not symmetric")
    with np.errstate(all="ignore"):
        eig = np.linalg.eigvalsh(c)
    if not np.all(np.isfinite(eig)) or eig.min() <= 0:
        raise MessageError("'cov' is not positive definite")
    theta = math.remainder(theta, 2.0 * math.pi)
    return InitialPose(x, y, theta, tuple(float(v) for v in c.reshape(-1)))


# --------------------------------------------------------------------------- persisted pose


@dataclass(frozen=True, slots=True)
class SavedPose:
    """The last converged pose, as persisted in the state directory."""

    robot: str
    map_hash: str
    wall_s: float  # Unix seconds of the pose
    x: float
    y: float
    theta: float
    cov: tuple[float, ...]  # 9 numbers
    rss_offset_db: float | None = None  # the receiver's RSS offset (filter), None: unknown


def encode_saved(p: SavedPose) -> str:
    """The state file's text (one JSON object and a newline)."""
    doc = {
        "format": STATE_FORMAT,
        "version": STATE_VERSION,
        "robot": p.robot,
        "map_hash": p.map_hash,
        "wall_s": p.wall_s,
        "x": p.x,
        "y": p.y,
        "theta": p.theta,
        "cov": list(p.cov),
    }
    if p.rss_offset_db is not None:  # absent: the file is the same as before issue 14
        doc["rss_offset_db"] = p.rss_offset_db
    return dumps(doc) + "\n"


def decode_saved(text: str) -> SavedPose:
    """Inverse of :func:`encode_saved`; MessageError when it is not a valid state file."""
    try:
        doc = jsontext.decode(text)
    except jsontext.JsonTextError as err:
        raise MessageError(str(err)) from None
    if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
        raise MessageError(f"not a {STATE_FORMAT} file")
    if doc.get("version") != STATE_VERSION:
        raise MessageError(f"unknown version {doc.get('version')!r}")
    cov = doc.get("cov")
    if not isinstance(cov, list) or len(cov) != 9:
        raise MessageError("'cov' must be 9 numbers")
    robot, map_hash = doc.get("robot"), doc.get("map_hash")
    if not isinstance(robot, str) or not isinstance(map_hash, str):
        raise MessageError("'robot' and 'map_hash' must be strings")
    return SavedPose(
        robot,
        map_hash,
        _number(doc, "wall_s"),
        _number(doc, "x"),
        _number(doc, "y"),
        _number(doc, "theta"),
        tuple(_number({"c": v}, "c") for v in cov),
        _number(doc, "rss_offset_db") if "rss_offset_db" in doc else None,
    )


WIDEN_MPS = 0.01
"""Position 1-sigma added per second of a saved pose's age (someone may push the robot)."""
WIDEN_RADPS = 0.005
"""Heading 1-sigma added per second of age."""
MIN_RESTART_SIGMA_M = 0.3
MIN_RESTART_SIGMA_RAD = 0.2


def restart_belief(
    saved: SavedPose | None,
    *,
    robot: str,
    map_hash: str,
    now_wall_s: float,
    max_age_s: float,
) -> tuple[InitialPose | None, str]:
    """Where a (re)started daemon starts: around ``saved`` or globally (None), and why.

    Around it only when it is this robot's, on the same map (hash), and at most
    ``max_age_s`` old (a clock that went backwards counts as age 0). The covariance is the
    saved one widened with age: each sigma grows by ``WIDEN_* x age``, with a floor of
    ``MIN_RESTART_SIGMA_*``.
    """
    if saved is None:
        return None, "no saved pose"
    if saved.robot != robot:
        return None, f"saved pose is robot {saved.robot!r}'s"
    if saved.map_hash != map_hash:
        return None, "saved pose is on another map"
    age_s = max(0.0, now_wall_s - saved.wall_s)
    if age_s > max_age_s:
        return None, f"saved pose is {age_s:.0f} s old (limit {max_age_s:g} s)"
    c = np.array(saved.cov, dtype=np.float64).reshape(3, 3)
    grow = np.array([WIDEN_MPS, WIDEN_MPS, WIDEN_RADPS]) * age_s
    floor = np.array([MIN_RESTART_SIGMA_M, MIN_RESTART_SIGMA_M, MIN_RESTART_SIGMA_RAD])
    sigma = np.maximum(np.sqrt(np.clip(np.diag(c), 0.0, None)) + grow, floor)
    d = np.sqrt(np.clip(np.diag(c), 1e-18, None))
    corr = c / np.outer(d, d)
    np.fill_diagonal(corr, 1.0)
    widened = corr * np.outer(sigma, sigma)
    if np.linalg.eigvalsh(widened).min() <= 0:
        widened = np.diag(sigma**2)
    return (
        InitialPose(saved.x, saved.y, saved.theta, tuple(float(v) for v in widened.reshape(-1))),
        f"saved pose {age_s:.1f} s old",
    )
