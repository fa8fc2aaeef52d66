"""``haskond replay --bag DIR``: the ROS 2 bag read back with rosbags (types, stamps, frames,
values against the replay's own pose output)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from haskond.rosbag import compose, covariance_6x6, inverse, stamp_of, yaw_quaternion

rosbags = pytest.importorskip("rosbags", reason="rosbags not installed (pip install 'rfkon[ros]')")
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MAP = ROOT / "tests" / "data" / "maps" / "paper_synthetic.json"
DEMO = ROOT / "tests" / "data" / "sessions" / "demo.jsonl"


def test_covariance_goes_to_x_y_yaw_of_the_6x6() -> None:
    c = covariance_6x6([1, 2, 3, 2, 5, 6, 3, 6, 9])
    m = [c[6 * i : 6 * i + 6] for i in range(6)]
    assert (m[0][0], m[0][1], m[0][5], m[1][1], m[1][5], m[5][5], m[5][0]) == (1, 2, 3, 5, 6, 9, 3)
    assert sum(c) == 1 + 2 + 3 + 2 + 5 + 6 + 3 + 6 + 9  # nothing else set


def test_yaw_quaternion_and_transforms() -> None:
    x, y, z, w = yaw_quaternion(math.pi / 2)
    assert (x, y) == (0, 0) and z == pytest.approx(math.sqrt(0.5)) and w == pytest.approx(z)
    a = (1.0, 2.0, 0.7)
    ident = compose(a, inverse(a))
    assert ident == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert stamp_of(5000.357) == (5000, 357_000_000)


def yaw(q: object) -> float:
    return 2.0 * math.atan2(q.z, q.w)  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    tmp = tmp_path_factory.mktemp("bag")
    out = tmp / "poses.jsonl"
    res = subprocess.run(
        [sys.executable, "-m", "haskond", "replay", str(DEMO), "--map", str(MAP), "--out",
         str(out), "--bag", str(tmp / "demo_bag")],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "wrote the ROS 2 bag" in res.stderr
    return tmp / "demo_bag", [json.loads(line) for line in out.read_text().splitlines()]


def test_bag_has_the_topics_and_types(demo_bag: tuple[Path, list[dict]]) -> None:
    path, poses = demo_bag
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert types == {
        "/rfkon/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/rfkon/particles": "geometry_msgs/msg/PoseArray",
        "/odom": "nav_msgs/msg/Odometry",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/rfkon/truth": "geometry_msgs/msg/PoseStamped",
    }
    assert counts["/rfkon/pose"] == len(poses) == counts["/rfkon/particles"]
    assert counts["/odom"] > 1000 and counts["/rfkon/truth"] > 100


def test_bag_poses_are_the_replay_poses(demo_bag: tuple[Path, list[dict]]) -> None:
    path, poses = demo_bag
    ts = get_typestore(Stores.ROS2_HUMBLE)
    got = []
    tf_map_odom = []
    odom = []
    with Reader(path) as reader:
        last_ns = 0
        for conn, ns, raw in reader.messages():
            assert ns >= last_ns  # in time order
            last_ns = ns
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/rfkon/pose":
                got.append((ns, msg))
            elif conn.topic == "/tf":
                for t in msg.transforms:
                    if t.header.frame_id == "map":
                        tf_map_odom.append((ns, t))
                    else:
                        assert (t.header.frame_id, t.child_frame_id) == ("odom", "base_link")
            elif conn.topic == "/odom":
                assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
                odom.append((ns, msg))
            elif conn.topic in ("/rfkon/particles", "/rfkon/truth"):
                assert msg.header.frame_id == "map"
    assert len(got) == len(poses)
    for (ns, msg), want in zip(got, poses, strict=True):
        sec, nsec = stamp_of(want["t"])
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nsec)
        assert ns == sec * 1_000_000_000 + nsec
        assert msg.header.frame_id == "map"
        p = msg.pose.pose
        assert (p.position.x, p.position.y, p.position.z) == (want["x"], want["y"], 0.0)
        assert yaw(p.orientation) == pytest.approx(
            math.remainder(want["theta"], 2 * math.pi), abs=1e-9
        )
        c = msg.pose.covariance
        assert list(c[[0, 1, 5, 6, 7, 11, 30, 31, 35]]) == want["cov"]
    # map -> odom composed with odom -> base_link at a pose's time gives that pose
    assert len(tf_map_odom) == len(poses)
    odom_ns = [ns for ns, _ in odom]
    import bisect

    for (ns, t), want in zip(tf_map_odom, poses, strict=True):
        i = bisect.bisect_right(odom_ns, ns) - 1
        o = odom[i][1].pose.pose
        mo = (t.transform.translation.x, t.transform.translation.y, yaw(t.transform.rotation))
        x, y, th = compose(mo, (o.position.x, o.position.y, yaw(o.orientation)))
        assert (x, y) == (pytest.approx(want["x"], abs=1e-9), pytest.approx(want["y"], abs=1e-9))
        assert math.remainder(th - want["theta"], 2 * math.pi) == pytest.approx(0, abs=1e-9)


def test_bag_into_an_existing_directory_is_refused(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    res = subprocess.run(
        [sys.executable, "-m", "haskond", "replay", str(DEMO), "--map", str(MAP), "--out",
         str(tmp_path / "p.jsonl"), "--bag", str(tmp_path / "taken")],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [
        f"haskond replay: error: --bag {tmp_path / 'taken'}: already exists (a bag is a new "
        "directory)"
    ]
