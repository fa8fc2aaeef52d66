"""What the view shows: MQTT messages in, per-robot rows and page events out.

[P] pure: the caller passes the payloads and the receive time (monotonic seconds); no
clock, no I/O. :class:`ViewState` keeps the latest pose, status, trail and particle cloud
of every robot (so a page that connects late gets them first: :meth:`ViewState.snapshot`)
and counts every malformed message by reason instead of raising.

Page events (``docs/view.md``), each ``(name, JSON-ready dict)``:

* ``pose``: one robot's row (:func:`robot_row`) after a pose or a status change;
* ``particles``: ``{"robot", "x": [...], "y": [...]}`` (m);
* ``stats``: the counters (:meth:`ViewState.stats`);
* ``snapshot``: everything at once, sent first to every new client.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from haskond import jsontext

CHI2_2D_95 = 5.991464547107979
"""chi² quantile of 2 degrees of freedom at 0.95: the 95 % ellipse is x^T C^-1 x = this."""
MAX_PAYLOAD_BYTES = 1 << 20
"""A bigger message is refused unread (a particle cloud of 10 000 is about 400 kB)."""
MAX_PARTICLES = 5000
"""Particles forwarded to the page per cloud at most (every k-th beyond)."""
ROBOT_ID_MAX = 64

PageEvent = tuple[str, dict[str, Any]]


class BadMessageError(ValueError):
    """A message the view cannot use; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


_NUMBER = (float, int)  # exact types: a bool is an int subclass, not a number here
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)  # made once: per-call is slow


def _finite(doc: Mapping[str, Any], key: str) -> float:
    v = doc.get(key)
    if type(v) not in _NUMBER or not math.isfinite(v):
        raise BadMessageError("bad_field", f"{key!r} must be a finite number, got {v!r}")
    return float(v)


def _optional_finite(doc: Mapping[str, Any], key: str) -> float | None:
    return None if doc.get(key) is None else _finite(doc, key)


def ellipse_95(cov: list[float]) -> tuple[float, float, float]:
    """The 95 % ellipse of the x-y block of a 3 x 3 row-major covariance (m²):
    ``(semi-major m, semi-minor m, angle of the major axis rad from +x)``."""
    a, b, d = cov[0], cov[1], cov[4]
    mean = 0.5 * (a + d)
    half = math.hypot(0.5 * (a - d), b)
    major = max(0.0, mean + half)
    minor = max(0.0, mean - half)
    angle = 0.5 * math.atan2(2.0 * b, a - d)
    return math.sqrt(CHI2_2D_95 * major), math.sqrt(CHI2_2D_95 * minor), angle


def parse_topic(topic: str) -> tuple[str, str]:
    """``rfkon/<robot>/<kind>`` -> ``(robot, kind)``; BadMessageError otherwise."""
    parts = topic.split("/")
    if len(parts) != 3 or parts[0] != "rfkon" or not parts[1] or len(parts[1]) > ROBOT_ID_MAX:
        raise BadMessageError("bad_topic", f"unexpected topic {topic!r}")
    return parts[1], parts[2]


def decode_json(payload: bytes) -> dict[str, Any]:
    """A JSON object, or BadMessageError (``too_large``, ``not_json``, ``not_object``)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise BadMessageError("too_large", f"{len(payload)} bytes")
    try:
        doc = jsontext.decode(payload)
    except jsontext.JsonTextError as err:
        raise BadMessageError("not_json", str(err)) from None
    if not isinstance(doc, dict):
        raise BadMessageError("not_object", f"a JSON {type(doc).__name__}, not an object")
    return doc


@dataclass(frozen=True, slots=True)
class PoseFix:
    """A validated pose: metres, radians (REP-103), 3 x 3 covariance row-major."""

    stamp: float | None
    x: float
    y: float
    theta: float
    cov: tuple[float, ...]
    localization: str
    scan_age_s: float | None
    seq: int | None
    truth: tuple[float, float, float] | None = None

    @classmethod
    def from_doc(cls, doc: Mapping[str, Any]) -> PoseFix:
        """Validate a ``rfkon/<robot>/pose`` object (``docs/mqtt.md``); BadMessageError."""
        x, y, theta = _finite(doc, "x"), _finite(doc, "y"), _finite(doc, "theta")
        raw = doc.get("cov")
        if not isinstance(raw, list) or len(raw) != 9:
            raise BadMessageError("bad_field", "'cov' must be a list of 9 numbers")
        if not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in raw
        ):
            raise BadMessageError("bad_field", "'cov' must hold finite numbers")
        cov = tuple(float(v) for v in raw)
        if cov[0] < 0 or cov[4] < 0:
            raise BadMessageError("bad_field", "'cov' has a negative variance")
        loc = doc.get("localization")
        if loc not in ("global", "converged", "lost"):
            loc = "lost" if doc.get("lost") else "converged" if doc.get("converged") else "global"
        seq = doc.get("seq")
        truth = None
        t = doc.get("truth")
        if isinstance(t, dict):
            truth = (_finite(t, "x"), _finite(t, "y"), _finite(t, "theta"))
        return cls(
            stamp=_optional_finite(doc, "stamp"),
            x=x,
            y=y,
            theta=theta,
            cov=cov,
            localization=str(loc),
            scan_age_s=_optional_finite(doc, "scan_age_s"),
            seq=seq if isinstance(seq, int) and not isinstance(seq, bool) else None,
            truth=truth,
        )


@dataclass(slots=True)
class RobotView:
    """What the view knows about one robot."""

    robot: str
    colour: str
    pose: PoseFix | None = None
    status: str | None = None  # "online" / "offline" (retained status), None: not seen
    status_reason: str = ""
    received_s: float | None = None  # receive time of the latest pose (caller's clock)
    poses: int = 0
    trail: deque[tuple[float, float]] = field(default_factory=deque)
    truth_trail: deque[tuple[float, float]] = field(default_factory=deque)
    particles: tuple[list[float], list[float]] | None = None


PALETTE = (
    "#d62728",
    "#1f77b4",
    "#2ca02c",
    "#9467bd",
    "#ff7f0e",
    "#17becf",
    "#e377c2",
    "#8c564b",
    "#bcbd22",
    "#7f7f7f",
)
"""Robot colours, in the order robots appear (then again from the start)."""


def robot_state(rv: RobotView) -> str:
    """``offline`` (its retained status says so), else ``lost`` / ``converged`` from the
    latest pose, else ``online`` (running, not converged yet, or no pose yet)."""
    if rv.status == "offline":
        return "offline"
    if rv.pose is not None and rv.pose.localization in ("lost", "converged"):
        return rv.pose.localization
    return "online"


def robot_row(rv: RobotView) -> dict[str, Any]:
    """The legend row and drawing data of one robot (JSON-ready): ``id``, ``state``,
    ``x``/``y`` m, ``theta_deg``, ``r95_m`` (semi-major axis of the 95 % ellipse),
    ``ellipse`` (a m, b m, angle rad), ``scan_age_s``, ``truth``, ``colour``."""
    row: dict[str, Any] = {
        "id": rv.robot,
        "colour": rv.colour,
        "state": robot_state(rv),
        "status": rv.status,
        "reason": rv.status_reason,
        "poses": rv.poses,
    }
    p = rv.pose
    if p is None:
        return row
    a, b, angle = ellipse_95(list(p.cov))
    row.update(
        x=p.x,
        y=p.y,
        theta=p.theta,
        theta_deg=math.degrees(p.theta),
        r95_m=a,
        ellipse=[a, b, angle],
        scan_age_s=p.scan_age_s,
        stamp=p.stamp,
        seq=p.seq,
        localization=p.localization,
    )
    if p.truth is not None:
        tx, ty, tt = p.truth
        row["truth"] = {"x": tx, "y": ty, "theta": tt, "error_m": math.hypot(p.x - tx, p.y - ty)}
    return row


class ViewState:
    """Every robot's latest pose, status, trail (``trail_len`` poses) and particles, and
    the counters; ``robots`` (empty: all) limits which robots are kept."""

    def __init__(self, *, trail_len: int = 200, robots: tuple[str, ...] = ()) -> None:
        if trail_len < 1:
            raise ValueError("trail_len must be >= 1")
        self.trail_len = trail_len
        self.only = frozenset(robots)
        self.robots: dict[str, RobotView] = {}
        self.received = 0
        self.malformed: dict[str, int] = {}
        self.last_error = ""
        self.ignored = 0  # well-formed, but of a robot or topic the view does not show

    def _robot(self, robot: str) -> RobotView:
        rv = self.robots.get(robot)
        if rv is None:
            colour = PALETTE[len(self.robots) % len(PALETTE)]
            rv = RobotView(
                robot,
                colour,
                trail=deque(maxlen=self.trail_len),
                truth_trail=deque(maxlen=self.trail_len),
            )
            self.robots[robot] = rv
        return rv

    def _bad(self, topic: str, err: BadMessageError) -> list[PageEvent]:
        self.malformed[err.reason] = self.malformed.get(err.reason, 0) + 1
        self.last_error = f"{topic}: {err}"[:300]
        return [("stats", self.stats())]

    def ingest(self, topic: str, payload: bytes, now_s: float) -> list[PageEvent]:
        """One MQTT message -> the page events it causes (a malformed one: counted, a
        ``stats`` event; never raises)."""
        self.received += 1
        try:
            robot, kind = parse_topic(topic)
            if (self.only and robot not in self.only) or kind not in (
                "pose",
                "status",
                "particles",
            ):
                self.ignored += 1
                return []
            doc = decode_json(payload)
            if kind == "pose":
                return self.add_pose(robot, PoseFix.from_doc(doc), now_s)
            if kind == "status":
                return self._on_status(robot, doc)
            return self._on_particles(robot, doc)
        except BadMessageError as err:
            return self._bad(topic, err)

    def add_pose(self, robot: str, fix: PoseFix, now_s: float) -> list[PageEvent]:
        """A validated pose of ``robot`` (also the replay's way in)."""
        rv = self._robot(robot)
        rv.pose = fix
        rv.received_s = now_s
        rv.poses += 1
        rv.trail.append((fix.x, fix.y))
        if fix.truth is not None:
            rv.truth_trail.append(fix.truth[:2])
        return [("pose", robot_row(rv))]

    def _on_status(self, robot: str, doc: Mapping[str, Any]) -> list[PageEvent]:
        state = doc.get("state")
        if state not in ("online", "offline"):
            raise BadMessageError(
                "bad_field", f"status 'state' must be online/offline, got {state!r}"
            )
        rv = self._robot(robot)
        rv.status = str(state)
        reason = doc.get("reason")
        rv.status_reason = str(reason)[:80] if isinstance(reason, str) else ""
        return [("pose", robot_row(rv))]

    def _on_particles(self, robot: str, doc: Mapping[str, Any]) -> list[PageEvent]:
        xs, ys = doc.get("x"), doc.get("y")
        if not isinstance(xs, list) or not isinstance(ys, list) or len(xs) != len(ys):
            raise BadMessageError("bad_field", "particles need lists 'x' and 'y' of one length")
        step = max(1, math.ceil(len(xs) / MAX_PARTICLES))
        out_x: list[float] = []
        out_y: list[float] = []
        for vx, vy in zip(xs[::step], ys[::step], strict=True):
            ok = all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in (vx, vy)
            )
            if not ok:
                raise BadMessageError("bad_field", "particle coordinates must be finite numbers")
            out_x.append(round(float(vx), 3))
            out_y.append(round(float(vy), 3))
        return self.add_particles(robot, out_x, out_y)

    def add_particles(self, robot: str, xs: list[float], ys: list[float]) -> list[PageEvent]:
        """A validated particle cloud of ``robot`` (m; also the replay's way in)."""
        rv = self._robot(robot)
        rv.particles = (xs, ys)
        return [("particles", {"robot": robot, "x": xs, "y": ys})]

    def stats(self) -> dict[str, Any]:
        """Counters: ``received``, ``malformed`` (total and ``by_reason``), ``last_error``,
        ``ignored``, ``robots``."""
        return {
            "received": self.received,
            "malformed": sum(self.malformed.values()),
            "by_reason": dict(sorted(self.malformed.items())),
            "last_error": self.last_error,
            "ignored": self.ignored,
            "robots": len(self.robots),
        }

    def snapshot(self) -> PageEvent:
        """Everything a new page needs first: every robot's row with its trails and
        particles, the trail length and the counters."""
        robots = []
        for rv in self.robots.values():
            row = robot_row(rv)
            row["trail"] = [list(p) for p in rv.trail]
            row["truth_trail"] = [list(p) for p in rv.truth_trail]
            if rv.particles is not None:
                row["particles"] = {"x": rv.particles[0], "y": rv.particles[1]}
            robots.append(row)
        return ("snapshot", {"robots": robots, "trail_len": self.trail_len, "stats": self.stats()})


def encode_event(event: PageEvent) -> bytes:
    """One Server-Sent Event: ``event: <name>`` and one ``data:`` line of compact JSON
    (JSON text has no raw newline), then a blank line."""
    name, data = event
    body = _ENCODER.encode(data)
    return f"event: {name}\ndata: {body}\n\n".encode()


@dataclass(frozen=True, slots=True)
class FloorPlan:
    """A floor-plan image registered to the map frame: pixel ``(u, v)`` (u right, v down)
    of metre point ``(x, y)`` is ``(origin_u + x * px_per_m, origin_v - y * px_per_m)``."""

    image: str  # path of the image, relative to the file that names it
    px_per_m: float
    origin_px: tuple[float, float]

    @classmethod
    def from_doc(cls, doc: Any) -> FloorPlan:
        """``{"image": "plan.png", "px_per_m": 50, "origin_px": [u, v]}``; ValueError."""
        if not isinstance(doc, dict):
            raise ValueError("floorplan must be an object")
        image = doc.get("image")
        if not isinstance(image, str) or not image:
            raise ValueError("floorplan.image must be a file name")
        if not image.lower().endswith((".png", ".jpg", ".jpeg", ".svg", ".webp")):
            raise ValueError("floorplan.image must be a .png, .jpg, .svg or .webp file")
        try:
            scale = _finite(doc, "px_per_m")
        except BadMessageError as err:
            raise ValueError(f"floorplan: {err.detail}") from None
        if scale <= 0:
            raise ValueError("floorplan.px_per_m must be > 0")
        origin = doc.get("origin_px")
        if (
            not isinstance(origin, list)
            or len(origin) != 2
            or not all(isinstance(v, int | float) and math.isfinite(v) for v in origin)
        ):
            raise ValueError("floorplan.origin_px must be [u, v] (pixels)")
        return cls(image, scale, (float(origin[0]), float(origin[1])))

    def to_metres(self, u: float, v: float) -> tuple[float, float]:
        """The map point (m) at pixel ``(u, v)``."""
        return (u - self.origin_px[0]) / self.px_per_m, (self.origin_px[1] - v) / self.px_per_m


def map_layer(
    bounds: tuple[float, float, float, float] | None,
    landmarks: list[tuple[float, float]],
    aps: list[dict[str, Any]],
    floorplan: FloorPlan | None,
    *,
    allow_initialpose: bool,
    title: str,
) -> dict[str, Any]:
    """The static drawing data the page fetches once (``/map.json``)."""
    return {
        "title": title,
        "bounds": list(bounds) if bounds is not None else None,
        "landmarks": [[round(x, 4), round(y, 4)] for x, y in landmarks],
        "aps": aps,
        "floorplan": None
        if floorplan is None
        else {
            "url": "/floorplan",
            "px_per_m": floorplan.px_per_m,
            "origin_px": list(floorplan.origin_px),
        },
        "allow_initialpose": allow_initialpose,
    }


def aps_layer(doc: Any) -> list[dict[str, Any]]:
    """The located APs of a ``konsens aps estimate`` file (``docs/ap-positions.md``):
    ``[{"bssid", "x", "y", "sigma_m"}]``; ValueError when it is not such a file."""
    if not isinstance(doc, dict) or doc.get("format") != "rfkon-aps":
        raise ValueError("not an AP file of `konsens aps estimate` (format rfkon-aps)")
    out = []
    for ap in doc.get("aps") or []:
        if not isinstance(ap, dict) or ap.get("status") != "ok":
            continue
        try:
            x, y = _finite(ap, "x_m"), _finite(ap, "y_m")
        except BadMessageError:
            continue
        sigma = ap.get("sigma_pos_m")
        out.append(
            {
                "bssid": str(ap.get("bssid", "")),
                "x": x,
                "y": y,
                "sigma_m": float(sigma) if isinstance(sigma, int | float) else None,
            }
        )
    return out


@dataclass(frozen=True, slots=True)
class InitialPoseRequest:
    """An initial pose the page asks to publish: ``robot``, metres and radians."""

    robot: str
    payload: dict[str, Any]


def parse_initialpose_request(body: bytes, known: frozenset[str]) -> InitialPoseRequest:
    """The page's ``POST /initialpose`` body ``{"robot", "x", "y", "theta"}`` -> what to
    publish on ``rfkon/<robot>/initialpose`` (the daemon validates the bounds and cov).
    ``known``: robots the view has seen; ValueError naming what is wrong."""
    try:
        doc = decode_json(body)
        robot = doc.get("robot")
        if not isinstance(robot, str) or robot not in known:
            raise ValueError(f"unknown robot {robot!r}")
        x, y, theta = _finite(doc, "x"), _finite(doc, "y"), _finite(doc, "theta")
    except BadMessageError as err:
        raise ValueError(err.detail) from None
    return InitialPoseRequest(robot, {"x": x, "y": y, "theta": math.remainder(theta, 2 * math.pi)})
