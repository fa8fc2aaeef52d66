"""A replay as a ROS 2 bag (``haskond replay LOG --map MAP --bag DIR``), for rviz2 and
Foxglove: the optional ``ros`` extra (``pip install 'rfkon[ros]'``, the pure-Python
``rosbags``), not a dependency of the daemon.

[IO] writes a bag directory (MCAP storage, bag format version 9). Topics (``docs/view.md``):

* ``/rfkon/pose`` ``geometry_msgs/msg/PoseWithCovarianceStamped``, frame ``map``: every
  pose record; REP-103 orientation (a yaw quaternion), the 3 x 3 covariance over
  (x, y, theta) placed in the 6 x 6 over (x, y, z, roll, pitch, yaw) at rows/columns
  0, 1, 5 (the others 0: a planar estimate);
* ``/rfkon/particles`` ``geometry_msgs/msg/PoseArray``, frame ``map``: every k-th particle
  (at most :data:`MAX_PARTICLES`) at each pose record;
* ``/odom`` ``nav_msgs/msg/Odometry``, frame ``odom``, child ``base_link``: the DSK's
  wheel odometry integrated from the log's encoder frames, one per frame that moved it;
* ``/tf`` ``tf2_msgs/msg/TFMessage``: ``odom -> base_link`` with each odometry message,
  ``map -> odom`` with each pose (the estimate composed with the inverse odometry);
* ``/rfkon/truth`` ``geometry_msgs/msg/PoseStamped``, frame ``map``: the log's ground truth.

Stamps are the log's clock (``t`` of the session log, seconds -> ``sec``/``nanosec``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from haskond.core import Localizer, PoseRecord
    from haskond.radiomap import RadioMap

MAX_PARTICLES = 500
TOPICS = {
    "/rfkon/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "/rfkon/particles": "geometry_msgs/msg/PoseArray",
    "/odom": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/rfkon/truth": "geometry_msgs/msg/PoseStamped",
}
MAP_FRAME, ODOM_FRAME, BASE_FRAME = "map", "odom", "base_link"

Pose2 = tuple[float, float, float]


class BagError(Exception):
    """The bag cannot be written; the text is the one-line reason."""


def yaw_quaternion(theta_rad: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation by ``theta_rad`` about +z (REP-103: counter-clockwise)."""
    return 0.0, 0.0, math.sin(0.5 * theta_rad), math.cos(0.5 * theta_rad)


def covariance_6x6(cov3: Sequence[float]) -> list[float]:
    """The 3 x 3 row-major covariance over (x, y, theta) as the row-major 6 x 6 over
    (x, y, z, roll, pitch, yaw) of ``PoseWithCovariance`` (unmodelled entries 0)."""
    out = [0.0] * 36
    idx = (0, 1, 5)
    for i in range(3):
        for j in range(3):
            out[6 * idx[i] + idx[j]] = float(cov3[3 * i + j])
    return out


def stamp_of(t_s: float) -> tuple[int, int]:
    """``(sec, nanosec)`` of ``t_s`` seconds."""
    ns = round(t_s * 1e9)
    return ns // 1_000_000_000, ns % 1_000_000_000


def compose(a: Pose2, b: Pose2) -> Pose2:
    """``a * b`` of planar transforms (x m, y m, theta rad)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]


def inverse(a: Pose2) -> Pose2:
    """The inverse planar transform."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return -c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]


@dataclass(slots=True)
class _Entry:
    t_s: float
    pose: Pose2
    cov: tuple[float, ...]
    particles: list[Pose2] = field(default_factory=list)


class BagRecorder:
    """Collects the replay's poses (:meth:`add`), then writes the bag (:meth:`write`)."""

    def __init__(self, path: str | Path, radio_map: RadioMap | None = None) -> None:
        try:
            import rosbags.rosbag2  # noqa: F401
        except ImportError:
            raise BagError("--bag needs the rosbags package: pip install 'rfkon[ros]'") from None
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"--bag {path}: already exists (a bag is a new directory)")
        if not self.path.parent.is_dir():
            raise BagError(f"--bag {path}: the directory {self.path.parent} does not exist")
        self.radio_map = radio_map
        self.entries: list[_Entry] = []

    def add(self, rec: PoseRecord, localizer: Localizer | None = None) -> None:
        """One pose record (and a sample of the filter's particles right after it)."""
        p = rec.pose
        entry = _Entry(
            rec.t_s,
            (float(p.x), float(p.y), math.remainder(float(p.theta), 2 * math.pi)),
            tuple(float(v) for v in p.cov.reshape(-1)),
        )
        if localizer is not None:
            parts = localizer.filter.particles
            step = max(1, math.ceil(len(parts) / MAX_PARTICLES))
            entry.particles = [(float(a), float(b), float(c)) for a, b, c in parts[::step, :3]]
        self.entries.append(entry)

    def write(self, log_path: str | Path) -> str:
        """Write the bag from the collected poses and the log's DSK frames and truth;
        returns a one-line summary. BagError when it cannot."""
        from haskond.errors import SessionLogError

        try:
            odom, truth = odometry_and_truth(log_path)
        except (OSError, UnicodeDecodeError, SessionLogError) as err:
            raise BagError(f"--bag: cannot read {log_path}: {err}") from None
        try:
            counts = _write(self.path, self.entries, odom, truth)
        except Exception as err:  # rosbags raises its own error types, also OSError
            raise BagError(f"--bag {self.path}: cannot write: {err}") from None
        shown = ", ".join(f"{n} {t}" for t, n in counts.items())
        return f"wrote the ROS 2 bag {self.path} (mcap): {shown}"


def odometry_and_truth(
    log_path: str | Path,
) -> tuple[list[tuple[float, Pose2, Pose2]], list[tuple[float, Pose2]]]:
    """From a session log: ``(t_s, odom pose, robot-frame increment)`` for every DSK frame
    that moved the robot (integrated from (0, 0, 0)), and the ground truth ``(t_s, pose)``."""
    from haskond.dsk import FrameParser
    from haskond.events import DskBytes, Truth
    from haskond.odometry import DiffDrive
    from haskond.odometry import compose as odo_compose
    from haskond.sessionlog import read_session

    odom: list[tuple[float, Pose2, Pose2]] = []
    truth: list[tuple[float, Pose2]] = []
    with open(log_path, encoding="utf-8") as f:
        session = read_session(f)
        drive = DiffDrive(session.header.robot)
        parser = FrameParser()
        pose: Pose2 = (0.0, 0.0, 0.0)
        for ev in session:
            if isinstance(ev, DskBytes):
                for frame in parser.feed(ev.data):
                    d = drive.step(frame)
                    if d is None:
                        continue
                    pose = odo_compose(pose, d)
                    odom.append((ev.t_s, pose, (d.dx_m, d.dy_m, d.dtheta_rad)))
            elif isinstance(ev, Truth):
                truth.append((ev.t_s, (ev.x, ev.y, ev.theta)))
    return odom, truth


def _write(
    path: Path,
    entries: list[_Entry],
    odom: list[tuple[float, Pose2, Pose2]],
    truth: list[tuple[float, Pose2]],
) -> dict[str, int]:
    import bisect

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types  # noqa: N806 - message classes keep their ROS names
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]  # noqa: N806
    Point, Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]  # noqa: N806
    Pose, Vec3 = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Vector3"]  # noqa: N806
    Twist, Transform = T["geometry_msgs/msg/Twist"], T["geometry_msgs/msg/Transform"]  # noqa: N806

    def header(t_s: float, frame: str) -> Any:
        sec, nsec = stamp_of(t_s)
        return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame)

    def pose_msg(p: Pose2) -> Any:
        return Pose(position=Point(x=p[0], y=p[1], z=0.0), orientation=Quat(*yaw_quaternion(p[2])))

    def tf(t_s: float, parent: str, child: str, p: Pose2) -> Any:
        q = yaw_quaternion(p[2])
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(t_s, parent),
            child_frame_id=child,
            transform=Transform(translation=Vec3(x=p[0], y=p[1], z=0.0), rotation=Quat(*q)),
        )

    import numpy as np

    out: list[tuple[float, int, str, Any]] = []  # (t, order, topic, message)
    for e in entries:
        pwc = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose_msg(e.pose), covariance=np.array(covariance_6x6(e.cov), dtype=np.float64)
        )
        out.append(
            (e.t_s, 0, "/rfkon/pose", T[TOPICS["/rfkon/pose"]](header(e.t_s, MAP_FRAME), pwc))
        )
        if e.particles:
            arr = T["geometry_msgs/msg/PoseArray"](
                header=header(e.t_s, MAP_FRAME), poses=[pose_msg(p) for p in e.particles]
            )
            out.append((e.t_s, 1, "/rfkon/particles", arr))
    odom_t = [t for t, _, _ in odom]
    prev_t: float | None = None
    for t, p, d in odom:
        dt = t - prev_t if prev_t is not None and t > prev_t else None
        prev_t = t
        lin = (d[0] / dt, d[1] / dt) if dt else (0.0, 0.0)
        ang = d[2] / dt if dt else 0.0
        msg = T["nav_msgs/msg/Odometry"](
            header=header(t, ODOM_FRAME),
            child_frame_id=BASE_FRAME,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=pose_msg(p), covariance=np.zeros(36, dtype=np.float64)
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=Twist(
                    linear=Vec3(x=lin[0], y=lin[1], z=0.0), angular=Vec3(x=0.0, y=0.0, z=ang)
                ),
                covariance=np.zeros(36, dtype=np.float64),
            ),
        )
        out.append((t, 2, "/odom", msg))
        out.append((t, 3, "/tf", T["tf2_msgs/msg/TFMessage"]([tf(t, ODOM_FRAME, BASE_FRAME, p)])))
    for e in entries:
        i = bisect.bisect_right(odom_t, e.t_s) - 1
        odom_pose = odom[i][1] if i >= 0 else (0.0, 0.0, 0.0)
        map_odom = compose(e.pose, inverse(odom_pose))
        out.append(
            (
                e.t_s,
                4,
                "/tf",
                T["tf2_msgs/msg/TFMessage"]([tf(e.t_s, MAP_FRAME, ODOM_FRAME, map_odom)]),
            )
        )
    for t, p in truth:
        out.append(
            (
                t,
                5,
                "/rfkon/truth",
                T["geometry_msgs/msg/PoseStamped"](header(t, MAP_FRAME), pose_msg(p)),
            )
        )
    out.sort(key=lambda item: (item[0], item[1]))
    counts: dict[str, int] = {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for topic, msgtype in TOPICS.items():
            if topic == "/rfkon/truth" and not truth:
                continue
            conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for t, _, topic, msg in out:
            ns = round(t * 1e9)
            writer.write(conns[topic], ns, ts.serialize_cdr(msg, TOPICS[topic]))
            counts[topic] = counts.get(topic, 0) + 1
    return counts
