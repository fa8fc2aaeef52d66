"""Contributions (issue 14): ``haskond run`` sends its own scans to KONSENS, tagged with
its pose and covariance, through SensDug's durable outbox and sender; ``[map] refresh_s``.

The e2e tests run the real ``haskond run`` among real parts as tests/test_daemon_e2e.py
does (DSK simulator on a pty, fake ``iw``, Mosquitto), with a real KONSENS in a thread on
nx-27017 (or MONGODB_URI), and a silent KONSENS: a TCP server that reads and never acks.
"""

from __future__ import annotations

import json
import math
import re
import signal
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from realparts_konsens import konsens_config
from realparts_mongo import MongoServer
from realparts_mqtt import mosquitto  # noqa: F401 - fixture
from realparts_notify import NotifySocket
from test_daemon_e2e import Harness, schema

from bench.livesim import Mosquitto, free_port
from haskond.config import parse_config
from haskond.contrib import OUTBOX_FILE, position_of
from haskond.errors import ConfigError
from haskond.outbox import Outbox
from haskond.pose import Pose
from haskond.radiomap import RadioMap
from sensdug.konsens import KonsensInThread
from sensdug.protocol import NodeMessage, Position, ProtocolError, Reading, decode_line, encode_line
from sensdug.store import COLLECTIONS, to_document

pytestmark = pytest.mark.timeout(180)
NOW = 1_765_000_000.0


def wire(pos: dict[str, Any]) -> bytes:
    d = {
        "v": 1, "msg_id": "r1-1", "node": "r1", "tech": "wifi", "t": NOW - 1, "pos": pos,
        "readings": [{"mac": "aa:bb:cc:dd:ee:01", "rss": -61.0, "freq": 2412, "ssid": "lab"}],
    }  # fmt: skip
    return json.dumps(d).encode() + b"\n"


POS = {"x": 2.4, "y": 3.6, "floor": 0, "map": "lab"}


# --------------------------------------------------------------------------- pos.cov


def test_pos_cov_round_trips_and_is_stored_as_given() -> None:
    m = decode_line(wire({**POS, "cov": [0.04, -0.01, 0.09]}))
    assert m.pos == Position(2.4, 3.6, 0, "lab", (0.04, -0.01, 0.09))
    assert decode_line(encode_line(m)) == m
    assert to_document(m, NOW)["pos"]["cov"] == [0.04, -0.01, 0.09]
    plain = decode_line(wire(POS))  # a fixed node's pos: no cov, none stored
    assert plain.pos is not None and plain.pos.cov is None
    assert "cov" not in to_document(plain, NOW)["pos"]
    assert "cov" not in json.loads(encode_line(plain))["pos"]


@pytest.mark.parametrize(
    ("cov", "words"),
    [
        ([0.04, 0.0], "[var_x, cov_xy, var_y]"),
        ({"var_x": 1}, "[var_x, cov_xy, var_y]"),
        ([-0.01, 0.0, 0.09], "must be >= 0"),
        ([0.04, 0.0, -1e-9], "must be >= 0"),
        ([0.04, 0.07, 0.09], "positive semidefinite"),  # 0.0049 > 0.0036
        ([0.04, "0", 0.09], "pos.cov[1] must be a number"),
        ([0.04, True, 0.09], "pos.cov[1] must be a number"),
        ([1e13, 0.0, 1.0], "beyond"),
    ],
)
def test_bad_pos_cov_is_invalid_naming_the_field(cov: Any, words: str) -> None:
    with pytest.raises(ProtocolError) as err:
        decode_line(wire({**POS, "cov": cov}))
    assert err.value.code == "invalid" and err.value.msg_id == "r1-1"
    assert words in err.value.detail


def test_non_finite_pos_cov_is_refused_on_both_ends() -> None:
    raw = wire(POS).replace(b'"map": "lab"', b'"map": "lab", "cov": [NaN, 0, 1]')
    with pytest.raises(ProtocolError, match="not JSON"):
        decode_line(raw)
    m = NodeMessage(
        "r1-2", "r1", "wifi", NOW, (Reading("aa:bb:cc:dd:ee:01", -61.0, 2412, ""),),
        Position(1.0, 2.0, 0, "lab", (math.inf, 0.0, 1.0)),
    )  # fmt: skip
    with pytest.raises(ProtocolError):
        encode_line(m)


def test_position_of_takes_the_xy_block_made_semidefinite() -> None:
    cov = np.array([[0.04, 0.01, 0.3], [0.01, 0.09, 0.2], [0.3, 0.2, 0.5]])
    assert position_of(Pose(1.0, 2.0, 0.3, cov), 0, "lab") == Position(
        1.0, 2.0, 0, "lab", (0.04, 0.01, 0.09)
    )
    # round-off may leave a covariance a hair outside: sent clamped, KONSENS takes it
    off = np.array([[-1e-18, 0.2, 0.0], [0.2, 0.09, 0.0], [0.0, 0.0, 0.1]])
    pos = position_of(Pose(1.0, 2.0, 0.0, off), 0, "lab")
    assert pos is not None and pos.cov is not None
    vx, cxy, vy = pos.cov
    assert vx == 0.0 and cxy == 0.0 and vy == 0.09
    assert position_of(Pose(math.nan, 2.0, 0.0, cov), 0, "lab") is None


def test_konsens_section_is_checked_at_start() -> None:
    base = '[map]\nfile = "m.json"\n'
    cfg = parse_config(base + '[konsens]\nenabled = true\naddress = "k:7447"\nsend = "all"\n')
    assert cfg.konsens.enabled and cfg.konsens.send == "all"
    for bad, words in [
        ('[konsens]\nenabled = true\naddress = "nowhere"', "konsens.address"),
        ('[konsens]\nsend = "some"', "konsens.send"),
        ('[robot]\nid = "_robot"\n[konsens]\nenabled = true', "not a KONSENS node id"),
    ]:
        with pytest.raises(ConfigError, match=words):
            parse_config(base + bad)
    parse_config(base + '[robot]\nid = "_robot"\n')  # without contributions: any robot id


# --------------------------------------------------------------------------- live


def ids_seq(ids: list[str]) -> list[int]:
    """The contribution sequence numbers of message ids ``<robot>-<run>-<seq>``."""
    return sorted(int(m.group(1)) for i in ids if (m := re.search(r"-(\d+)$", i)))


def stored(server: MongoServer, db: str) -> list[dict[str, Any]]:
    with server.client() as c:
        return list(c[db][COLLECTIONS["wifi"]].find({}))


def add_konsens(h: Harness, port: int, **keys: Any) -> None:
    body = "".join(f"{k} = {json.dumps(v)}\n" for k, v in keys.items())
    h.config.write_text(
        h.config.read_text()
        + f'\n[konsens]\nenabled = true\naddress = "127.0.0.1:{port}"\n'
        + "backoff_s = 0.1\nbackoff_max_s = 0.3\n"
        + body
    )


def test_live_contributions_survive_a_konsens_outage_and_the_map_refreshes(
    tmp_path: Path,
    mosquitto: Mosquitto,  # noqa: F811
    mongo_server: MongoServer,
    mongo_db: str,
) -> None:
    """KONSENS down at the start: the robot's scans wait in the outbox (the status says
    so) and poses flow; KONSENS up: every scan queued is stored once, node = the robot,
    pos with its covariance, nothing lost (stored + still queued = every sequence number).
    Meanwhile ``[map] refresh_s`` swaps a changed map file in, the pose kept."""
    status_schema = schema("status.schema.json")
    port = free_port()
    h = Harness(tmp_path, mosquitto)
    h.config.write_text(
        h.config.read_text().replace(
            "reload_retry_s = 0.3", "reload_retry_s = 0.3\nrefresh_s = 0.5"
        )
    )
    add_konsens(h, port, send="all")
    notify = NotifySocket(tmp_path / "notify.sock")
    try:
        proc = h.start_daemon(notify)
        down = h.wait_status(
            lambda s: s["konsens"]["queued"] >= 5 and s["konsens"]["connect_failures"] >= 1,
            "scans queued while KONSENS is down",
        )
        assert down["konsens"]["state"] == "down" and down["konsens"]["acked"] == 0
        jsonschema.validate(down, status_schema)
        n_pose = len(h.poses())
        assert n_pose > 0

        with KonsensInThread(konsens_config(mongo_server, mongo_db, listen=f"127.0.0.1:{port}")):
            n = len(h.statuses())
            up = h.wait_status(
                lambda s: (
                    s["konsens"]["acked"] >= down["konsens"]["queued"]
                    and s["konsens"]["state"] == "ok"
                ),
                "the backlog acknowledged",
                n,
            )
            jsonschema.validate(up, status_schema)

            # refresh_s: a changed map file is picked up by itself, the pose kept
            # the first converged pose: every contribution after it is scored below (the
            # latest one could postdate every scan acked by the end of the run)
            converged = h.sub.wait_for(
                lambda: [m for m in h.poses() if m["converged"]][:1], "a converged pose"
            )
            old_hash = h.statuses()[-1]["map_hash"]
            changed = RadioMap.load(h.map_path)
            rss = np.array(changed.rss)
            rss[:, 0] += 0.5
            RadioMap(changed.positions, list(changed.bssids), rss, changed.std).save(h.map_path)
            n = len(h.statuses())
            swapped = h.wait_status(lambda s: s["counters"]["map_reloads"] == 1, "refresh", n)
            assert swapped["map_hash"] != old_hash and swapped["counters"]["reload_requests"] == 0
            assert swapped["counters"]["map_refreshes"] >= 1
            assert swapped["localization"] == "converged"  # not re-globalised
            assert converged[0]["stamp"] > 0
            h.wait_status(lambda s: s["konsens"]["acked"] > up["konsens"]["acked"], "more sent", n)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0

        docs = stored(mongo_server, mongo_db)
        box = Outbox(tmp_path / "state" / OUTBOX_FILE)
        try:
            left = [e.msg_id for e in box.peek(100_000)]
        finally:
            box.close()
        got = ids_seq([d.get("msg_id", d["_id"]) for d in docs])
        assert len(got) == len(set(got)) == len(docs)  # stored once each
        assert sorted(got + ids_seq(left)) == list(range(1, max(got + ids_seq(left)) + 1))
        assert len(docs) >= up["konsens"]["acked"] > down["konsens"]["queued"] - 1
        for d in docs:
            assert d["node"] == "e2e" and d["n_readings"] > 0
            vx, cxy, vy = d["pos"]["cov"]
            assert vx >= 0 and vy >= 0 and cxy * cxy <= vx * vy
            assert set(d["pos"]) == {"x", "y", "floor", "map", "cov"}
        # the positions sent are the filter's estimates: converged ones near the truth
        near = [d for d in docs if d["t"] > converged[0]["stamp"]]
        assert near, "no converged contribution"
        errors = [
            h.error_m({"stamp": d["t"], "x": d["pos"]["x"], "y": d["pos"]["y"]}) for d in near
        ]
        print("contributions after convergence:", len(near), "median error",
              float(np.median(errors)), "cov", [d["pos"]["cov"] for d in near[:3]])  # fmt: skip
        # within 1.5 landmark spacings (the paper world's 1.2 m): the e2e tests hold converged
        # published poses to 1.0 m, but a contribution's position is the estimate at the
        # scan's measurement time (lag-compensated, before that scan was applied), and there
        # may be a single one; 1.036 m was seen on a loaded machine. A wrong lock is metres off.
        assert float(np.median(errors)) < 1.8
        log = (tmp_path / "daemon0.log").read_text()
        assert "Traceback" not in log and "cannot reach KONSENS" in log
    finally:
        h.close()
        notify.close()


class SilentKonsens:
    """A TCP server that accepts, reads everything and never answers (a hung KONSENS)."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.received = 0
        self._conns: list[socket.socket] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._conns.append(conn)
            threading.Thread(target=self._read, args=(conn,), daemon=True).start()

    def _read(self, conn: socket.socket) -> None:
        with conn:
            while True:
                try:
                    data = conn.recv(65536)
                except OSError:
                    return
                if not data:
                    return
                self.received += data.count(b"\n")

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        for c in self._conns:
            c.close()


@pytest.fixture
def silent_konsens() -> Iterator[SilentKonsens]:
    s = SilentKonsens()
    yield s
    s.close()


def count_poses_over_scans(h: Harness, n_scans: int) -> tuple[int, int]:
    """(pose messages, filter poses of scans) published while the simulated robot makes
    ``n_scans`` more scans (the fake iw counts them), from the first converged pose on."""
    h.sub.wait_for(lambda: [m for m in h.poses() if m["converged"]], "a converged pose")
    start = scans_done(h)
    n0 = len(h.poses())
    h.sub.wait_for(lambda: scans_done(h) >= start + n_scans, f"{n_scans} scans")
    window = h.poses()[n0:]
    return len(window), sum(1 for m in window if m["source"] == "filter" and m["matched_aps"])


def scans_done(h: Harness) -> int:
    """Scans the fake iw has answered (it logs one line per run)."""
    path = h.iw_dir / "iw_exits.log"
    return path.read_text().count("\n") if path.exists() else 0


def test_a_konsens_that_never_acks_never_delays_a_pose(
    tmp_path: Path,
    mosquitto: Mosquitto,  # noqa: F811
    silent_konsens: SilentKonsens,
) -> None:
    """Contributions toward a KONSENS that takes the connection and never answers: the
    sender waits for acks that never come, the poses flow as in a run without."""
    (tmp_path / "without").mkdir()
    (tmp_path / "with").mkdir()
    base = Harness(tmp_path / "without", mosquitto)
    notify = NotifySocket(tmp_path / "n0.sock")
    try:
        base.start_daemon(notify)
        without = count_poses_over_scans(base, 12)
    finally:
        base.close()
        notify.close()
    h = Harness(tmp_path / "with", mosquitto)
    add_konsens(h, silent_konsens.port, send="all", ack_timeout_s=120.0)
    notify = NotifySocket(tmp_path / "n1.sock")
    try:
        h.start_daemon(notify)
        h.wait_status(
            lambda s: s["konsens"]["sent"] >= 1 and s["konsens"]["state"] == "ok",
            "lines sent to the silent KONSENS",
        )
        with_ = count_poses_over_scans(h, 12)
        last = h.wait_status(lambda s: s["konsens"]["offered"] > 12, "scans offered")
        assert last["konsens"]["acked"] == 0 and last["konsens"]["queued"] >= 12
        assert silent_konsens.received >= 1
        # the same scans give the same filter poses; the pose count differs only by the
        # odometry poses between them (scheduling), never by what KONSENS does
        assert with_[1] >= without[1] - 2, (with_, without)
        assert with_[0] >= 0.8 * without[0], (with_, without)
        print(f"pose messages, scan poses over 12 scans: without {without}, with {with_}")
        assert last["counters"]["queue_dropped"] == 0
    finally:
        h.close()
        notify.close()
