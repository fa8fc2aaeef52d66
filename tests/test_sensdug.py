"""SensDug: outbox, backoff, and the agent end to end (fake ``iw`` on PATH -> real
scanner subprocess path -> SQLite outbox -> real TCP -> KONSENS -> nx-27017), including
the outage tests: KONSENS stopped and restarted, MongoDB stopped and restarted, the
agent killed between MongoDB's write and the ack."""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from realparts_konsens import client_context, konsens_config, make_cert, wait_for
from realparts_mongo import MongoServer, free_port
from realparts_notify import NotifySocket
from test_scanner import SIX, FakeIw

from haskond.errors import ConfigError
from haskond.wifi import BSS, Scan
from sensdug.agent import Agent, Backoff, message_from_scan
from sensdug.config import SensdugConfig, parse_sensdug_config
from sensdug.konsens import KonsensInThread
from sensdug.outbox import Outbox
from sensdug.protocol import NodeMessage, Position, Reading
from sensdug.store import COLLECTIONS

WIFI, BT = COLLECTIONS["wifi"], COLLECTIONS["bt"]
SENSDUG = [sys.executable, "-c", "from sensdug.cli import sensdug_main as m; raise SystemExit(m())"]


@pytest.fixture
def fake_iw(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> FakeIw:
    """tests/fake_iw.py as ``iw`` first on PATH, printing a 6-AP capture for every scan."""
    root = tmp_path / "iw"
    root.mkdir()
    fake = FakeIw(root)
    fake.program(trigger=[SIX])
    monkeypatch.setenv("PATH", f"{fake.bin}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.setenv("FAKE_IW_CONTROL", str(fake.control))
    return fake


def stored_ids(server: MongoServer, db: str, coll: str = WIFI) -> list[str]:
    with server.client() as c:
        return [d["msg_id"] for d in c[db][coll].find({}, {"msg_id": 1})]


def agent_config(tmp_path: Path, port: int, **over: Any) -> SensdugConfig:
    return replace(
        SensdugConfig(
            konsens=f"127.0.0.1:{port}",
            node="n1",
            iface="wlan0",
            interval_s=0.02,
            state_dir=str(tmp_path / "state"),
            backoff_s=0.02,
            backoff_max_s=0.2,
            connect_timeout_s=2.0,
            ack_timeout_s=10.0,
        ),
        **over,
    )


def drain(agent: Agent) -> None:
    """Send what a stopped agent left queued, from a new agent on its state dir (as after
    a restart); asserts the outbox empties."""
    agent.outbox.close()
    rest = Agent(agent.cfg, rng=random.Random(99))
    rest.start_sender()
    try:
        assert rest.drain(30), f"{len(rest.outbox)} messages not acknowledged"
    finally:
        rest.stop()
        rest.outbox.close()


class Running:
    """An agent's scan loop in a thread; ``stop()`` ends it."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.thread = threading.Thread(target=agent.run, name="agent")
        self.thread.start()

    def stop(self) -> None:
        self.agent.stop()
        self.thread.join(30)
        assert not self.thread.is_alive()


@pytest.fixture
def running() -> Iterator[list[Running]]:
    started: list[Running] = []
    yield started
    for r in started:
        r.stop()
        r.agent.outbox.close()


# --------------------------------------------------------------------------- pure parts


def test_backoff_is_capped_jittered_and_seeded() -> None:
    a = Backoff(0.5, 8.0, random.Random(7))
    delays = [a.next_s() for _ in range(10)]
    caps = [min(8.0, 0.5 * 2**n) for n in range(10)]
    assert all(c / 2 <= d <= c for d, c in zip(delays, caps, strict=True))
    assert len(set(delays)) == 10  # jittered
    b = Backoff(0.5, 8.0, random.Random(7))
    assert [b.next_s() for _ in range(10)] == delays  # seeded: the same every run
    b.reset()
    assert 0.25 <= b.next_s() <= 0.5


def test_message_from_scan_skips_what_the_protocol_refuses() -> None:
    scan = Scan(
        1.0,
        1_765_000_000.5,
        "wlan0",
        (
            BSS("aa:bb:cc:dd:ee:01", "lab", 2412.0, -48.0),
            BSS("aa:bb:cc:dd:ee:02", "", 5180.0, None),  # no dBm
            BSS("aa:bb:cc:dd:ee:03", "x", 0.0, -70.0),  # no frequency
            BSS("aa:bb:cc:dd:ee:04", "hot", 2437.0, 3.0),  # above 0 dBm
        ),
    )
    pos = Position(1.0, 2.0, 0, "lab")
    m, skipped = message_from_scan(scan, "n1", "n1-1", pos)
    assert m == NodeMessage(
        "n1-1",
        "n1",
        "wifi",
        1_765_000_000.5,
        (Reading("aa:bb:cc:dd:ee:01", -48.0, 2412, "lab"),),
        pos,
    )
    assert skipped == 3


LINE_1001 = b"x" * 1000 + b"\n"  # 65 of them fit in 65,536 bytes (65,065), 66 do not


def test_outbox_is_durable_bounded_and_drops_the_oldest(tmp_path: Path) -> None:
    path = tmp_path / "o.sqlite3"
    box = Outbox(path, max_bytes=65536)
    for i in range(100):
        box.put(f"m{i}", LINE_1001)
    assert box.size_bytes == 65 * 1001
    kept = [e.msg_id for e in box.peek(1000)]
    assert kept == [f"m{i}" for i in range(35, 100)]  # exactly the 35 oldest dropped
    assert box.stats.dropped == 35
    assert box.remove(["m99", "nope"]) == 1
    box.close()
    again = Outbox(path, max_bytes=65536)  # reopened, as after a reboot
    assert [e.msg_id for e in again.peek(1000)] == kept[:-1]
    assert again.stats.dropped_total == 35 and again.size_bytes == 64 * 1001
    assert again.peek(2, after_seq=again.peek(1)[0].seq)[0].msg_id == kept[1]
    again.close()


def test_outbox_ignores_a_duplicate_msg_id_in_its_byte_count(tmp_path: Path) -> None:
    """65 lines of 1,001 B fill 65,065 of 65,536 B; the same msg_id again is ignored and
    adds no bytes, so nothing is dropped; the 66th new line drops exactly the oldest."""
    box = Outbox(tmp_path / "o.sqlite3", max_bytes=65536)
    for i in range(65):
        assert box.put(f"m{i}", LINE_1001)
    assert box.put("m64", LINE_1001)  # a resent scan: already queued
    assert (box.stats.dropped, box.size_bytes, len(box), box.stats.put) == (0, 65065, 65, 65)
    assert box.put("m65", LINE_1001)
    assert (box.stats.dropped, box.size_bytes, len(box)) == (1, 65065, 65)
    assert box.peek(1)[0].msg_id == "m1"
    box.close()


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (
            "[sensdug]\nintervall_s = 3\n",
            "sensdug.intervall_s: unknown key; allowed in [sensdug]: konsens, node",
        ),
        ('[sensdug]\ninterval_s = "3"\n', "sensdug.interval_s: '3' is not a number"),
        ("[sensdug]\ninterval_s = 0\n", "sensdug.interval_s: must be > 0"),
        ('[sensdug]\nkonsens = "host"\n', "sensdug.konsens: expected HOST:PORT"),
        ('[sensdug]\nscan_mode = "active"\n', "sensdug.scan_mode"),
        ("[sensdug.pos]\nx = 1\n", "sensdug.pos.y: missing"),
        ("[sensdug.pos]\nx = 1\ny = 2\nz = 3\n", "sensdug.pos.z: unknown key"),
    ],
)
def test_config_errors_name_the_key(text: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_sensdug_config(text)
    assert words in str(info.value)


def test_config_defaults_file_and_flags() -> None:
    d = parse_sensdug_config()
    assert (d.konsens, d.iface, d.interval_s, d.outbox_max_bytes) == (
        "127.0.0.1:7447",
        "wlan0",
        10.0,
        100_000_000,
    )
    assert d.token is None and d.tls is False and d.node is None
    cfg = parse_sensdug_config(
        '[sensdug]\nnode = "a"\niface = "wlp2s0"\n[sensdug.pos]\nx = 1\ny = 2.5\n',
        {"node": "b", "interval_s": 2.0, "iface": None},
    )
    assert (cfg.node, cfg.iface, cfg.interval_s) == ("b", "wlp2s0", 2.0)
    assert cfg.pos == Position(1.0, 2.5, 0, "default")


# --------------------------------------------------------------------------- end to end


def test_agent_forwards_every_scan_once(
    fake_iw: FakeIw,
    mongo_server: MongoServer,
    mongo_db: str,
    tmp_path: Path,
    running: list[Running],
) -> None:
    with KonsensInThread(konsens_config(mongo_server, mongo_db)) as k:
        pos = Position(2.4, 3.6, 0, "lab")
        agent = Agent(agent_config(tmp_path, k.port, pos=pos), rng=random.Random(1))
        running.append(Running(agent))
        wait_for(lambda: agent.stats.acked >= 10, what="10 acks")
        running[0].stop()
        assert len(agent.outbox) <= 1  # a scan queued just before the stop stays queued
        drain(agent)
        ids = stored_ids(mongo_server, mongo_db)
        assert len(ids) == len(set(ids)) == agent.stats.scans
        with mongo_server.client() as c:
            doc = c[mongo_db][WIFI].find_one()
        assert doc is not None and doc["pos"] == {"x": 2.4, "y": 3.6, "floor": 0, "map": "lab"}
        assert doc["n_readings"] == 6 and doc["node"] == "n1"
        assert len(fake_iw.calls()) >= agent.stats.scans


def test_konsens_stopped_while_the_agent_scans_then_restarted(
    fake_iw: FakeIw,
    mongo_server: MongoServer,
    mongo_db: str,
    tmp_path: Path,
    running: list[Running],
) -> None:
    port = free_port()
    cfg = konsens_config(mongo_server, mongo_db, listen=f"127.0.0.1:{port}")
    k = KonsensInThread(cfg).start()
    agent = Agent(agent_config(tmp_path, port), rng=random.Random(2))
    running.append(Running(agent))
    wait_for(lambda: agent.stats.acked >= 5, what="first acks")
    k.stop()
    acked_before = agent.stats.acked
    wait_for(lambda: agent.stats.connect_failures >= 3, what="reconnect attempts")
    wait_for(lambda: len(agent.outbox) >= 10, what="scans queued while KONSENS is down")
    queued_while_down = len(agent.outbox)
    k = KonsensInThread(cfg).start()
    try:
        wait_for(lambda: agent.stats.acked >= acked_before + queued_while_down, what="resends")
        running[0].stop()
        drain(agent)  # the last scans queued before the stop
        ids = stored_ids(mongo_server, mongo_db)
        total = agent.stats.scans
        assert len(ids) == len(set(ids)) == total  # every scan arrived, exactly once
        print(
            f"KONSENS outage: {total} scans, {queued_while_down} queued while down, "
            f"{agent.stats.connect_failures} failed connects, stored {len(ids)}"
        )
    finally:
        k.stop()


def test_mongodb_stopped_and_restarted_under_load(
    fake_iw: FakeIw, own_mongo_server: MongoServer, tmp_path: Path, running: list[Running]
) -> None:
    cfg = konsens_config(own_mongo_server, "rfkon", db_timeout_s=0.5, db_retry_s=0.1)
    with KonsensInThread(cfg) as k:
        agents = [
            Agent(agent_config(tmp_path / f"a{i}", k.port, node=f"n{i}"), rng=random.Random(i))
            for i in range(3)
        ]
        for a in agents:
            running.append(Running(a))
        wait_for(lambda: all(a.stats.acked >= 5 for a in agents), what="first acks")
        own_mongo_server.stop()
        wait_for(lambda: sum(a.stats.retry_later for a in agents) >= 3, what="db_unavailable")
        own_mongo_server.start()
        wait_for(lambda: sum(a.stats.acked for a in agents) >= sum(a.stats.scans for a in agents)
                 - 3, what="recovery")  # fmt: skip
        for r in running:
            r.stop()
        for a in agents:
            drain(a)
        ids = stored_ids(own_mongo_server, "rfkon")
        scans = sum(a.stats.scans for a in agents)
        retries = sum(a.stats.retry_later for a in agents)
        assert len(ids) == len(set(ids)) == scans
        assert k.stats.db_outages == 1
        print(
            f"MongoDB outage: {scans} scans from 3 agents, {retries} db_unavailable acks "
            f"resent, {k.stats.duplicates} duplicates, stored {len(ids)}"
        )


class AckSwallower:
    """A TCP proxy that forwards lines to KONSENS and drops every reply: MongoDB has the
    write, the agent never hears the ack."""

    def __init__(self, upstream_port: int) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.upstream_port = upstream_port
        self._socks: list[socket.socket] = [self.server]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                down, _ = self.server.accept()
            except OSError:
                return
            up = socket.create_connection(("127.0.0.1", self.upstream_port))
            self._socks += [down, up]
            threading.Thread(target=self._pump, args=(down, up), daemon=True).start()
            threading.Thread(target=self._pump, args=(up, None), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket | None) -> None:
        try:
            while chunk := src.recv(65536):
                if dst is not None:
                    dst.sendall(chunk)
        except OSError:
            pass

    def close(self) -> None:
        for s in self._socks:
            s.close()


def test_agent_killed_between_write_and_ack_resends_without_duplicates(
    fake_iw: FakeIw, mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    state = tmp_path / "state"
    with KonsensInThread(konsens_config(mongo_server, mongo_db)) as k:
        proxy = AckSwallower(k.port)
        try:
            conf = tmp_path / "s.toml"  # no ack in 0.3 s: resend (on a new connection)
            conf.write_text("[sensdug]\nack_timeout_s = 0.3\nbackoff_s = 0.05\n")
            argv = [*SENSDUG, "survey", "--x", "1.5", "--y", "3", "--scans", "8", "--node",
                    "n7", "--interval", "0.01", "--state-dir", str(state), "--konsens",
                    f"127.0.0.1:{proxy.port}", "--config", str(conf)]  # fmt: skip
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            try:
                wait_for(lambda: len(stored_ids(mongo_server, mongo_db)) == 8,
                         what="8 writes that the agent never hears acked")  # fmt: skip
            finally:
                proc.send_signal(signal.SIGKILL)
                proc.communicate(timeout=30)
        finally:
            proxy.close()
        written = sorted(stored_ids(mongo_server, mongo_db))
        dups_before = k.stats.duplicates  # resends after ack timeouts, before the kill
        box = Outbox(state / "outbox.sqlite3")
        queued = sorted(e.msg_id for e in box.peek(100))
        box.close()
        assert queued == written  # killed: all 8 still in the outbox, none acknowledged
        # restart, straight to KONSENS: the 8 are resent, then 2 new scans
        argv = [*SENSDUG, "survey", "--x", "1.5", "--y", "3", "--scans", "2", "--node", "n7",
                "--interval", "0.01", "--state-dir", str(state), "--konsens",
                f"127.0.0.1:{k.port}"]  # fmt: skip
        r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "acked 10, still queued 0" in r.stdout
        ids = stored_ids(mongo_server, mongo_db)
        assert len(ids) == len(set(ids)) == 10 and set(written) <= set(ids)
        assert k.stats.duplicates - dups_before == 8
        print(
            f"killed before ack: 8 written, {dups_before} resent before the kill, 8 after "
            f"the restart, all acknowledged as duplicates; {len(ids)} stored"
        )
        with mongo_server.client() as c:
            doc = c[mongo_db][WIFI].find_one()
        assert doc is not None and doc["pos"] == {"x": 1.5, "y": 3.0, "floor": 0, "map": "default"}


def test_outbox_full_while_konsens_is_down(mongo_server: MongoServer,
                                          mongo_db: str, tmp_path: Path) -> None:  # fmt: skip
    port = free_port()
    agent = Agent(agent_config(tmp_path, port, outbox_max_bytes=65536), rng=random.Random(4))
    assert len(agent.outbox) == 0
    n = 0
    scan = Scan(0.0, time.time(), "wlan0", tuple(
        BSS(f"aa:bb:cc:dd:ee:{i:02x}", f"ssid{i}", 2412.0, -40.0 - i) for i in range(20)
    ))  # fmt: skip
    while agent.outbox.stats.dropped == 0:
        assert agent.enqueue_scan(scan)
        n += 1
    kept = len(agent.outbox)
    assert agent.outbox.stats.dropped == n - kept
    cfg = konsens_config(mongo_server, mongo_db, listen=f"127.0.0.1:{port}")
    with KonsensInThread(cfg):
        agent.start_sender()
        assert agent.drain(30)
        agent.stop()
    assert len(stored_ids(mongo_server, mongo_db)) == kept
    agent.outbox.close()


def test_bt_end_to_end_and_tls_and_token(
    mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    cert, key = make_cert(tmp_path)
    cfg = konsens_config(mongo_server, mongo_db, tls_cert=str(cert), tls_key=str(key),
                         tokens={"n1": "s3cret"})  # fmt: skip
    with KonsensInThread(cfg) as k:
        acfg = agent_config(tmp_path, k.port, tls=True, tls_ca=str(cert),
                            tls_server_name="localhost", token="s3cret")  # fmt: skip
        agent = Agent(acfg, rng=random.Random(5))
        bt = NodeMessage("n1-bt-1", "n1", "bt", time.time(), (Reading("aa:bb:cc:dd:ee:0a", -77.0),),
                         token="s3cret")  # fmt: skip
        assert agent.enqueue(bt)
        agent.start_sender()
        assert agent.drain(30)
        agent.stop()
        agent.outbox.close()
        assert agent.stats.acked == 1 and agent.stats.rejected == 0
        # the KONSENS that acked speaks TLS with this certificate (a plain one fails here)
        with (
            socket.create_connection(("127.0.0.1", k.port), timeout=10) as raw,
            client_context(cert).wrap_socket(raw, server_hostname="localhost") as tls,
        ):
            assert tls.version() in ("TLSv1.2", "TLSv1.3")
    with mongo_server.client() as c:
        (doc,) = list(c[mongo_db][BT].find())
    assert doc["readings"] == [{"mac": "aa:bb:cc:dd:ee:0a", "rss": -77.0}] and "token" not in doc


def test_rejected_messages_are_dropped_and_counted(
    mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, tokens={"n1": "right"})
    with KonsensInThread(cfg) as k:
        agent = Agent(agent_config(tmp_path, k.port, token="wrong"), rng=random.Random(6))
        m = NodeMessage("n1-x", "n1", "wifi", time.time(), (), token="wrong")
        assert agent.enqueue(m)
        agent.start_sender()
        assert agent.drain(30)
        agent.stop()
        agent.outbox.close()
        assert agent.stats.rejected == 1 and agent.stats.acked == 0
    assert stored_ids(mongo_server, mongo_db) == []


def test_survey_cli_tags_every_scan(
    fake_iw: FakeIw, mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    fake_iw.program(dump=[SIX])
    with KonsensInThread(konsens_config(mongo_server, mongo_db)) as k:
        conf = tmp_path / "sensdug.toml"
        # interval_s is run's: a survey scans back to back (3 scans used to take 2 intervals)
        conf.write_text('[sensdug]\nnode = "robot1"\nscan_mode = "dump"\ninterval_s = 3600\n')
        r = subprocess.run(
            [*SENSDUG, "survey", "--config", str(conf), "--x", "4", "--y", "5", "--floor", "2",
             "--map", "hall", "--scans", "3", "--state-dir", str(tmp_path / "s"),
             "--konsens", f"127.0.0.1:{k.port}"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "3 scans queued at (4, 5) floor 2 map hall; acked 3, still queued 0" in r.stdout
    assert all(c[-1] == "dump" for c in fake_iw.calls())
    with mongo_server.client() as c:
        found = list(c[mongo_db][WIFI].find())
    assert len(found) == 3
    assert {json.dumps(d["pos"], sort_keys=True) for d in found} == {
        json.dumps({"floor": 2, "map": "hall", "x": 4.0, "y": 5.0}, sort_keys=True)
    }
    assert {d["node"] for d in found} == {"robot1"}


SYSTEMD = Path(__file__).resolve().parent.parent / "systemd"


def _uncommented(text: str) -> str:
    """The example config with every commented-out key and table switched on."""
    return re.sub(r"^# (\[[a-z.]+\]$|[a-z_0-9-]+ = )", r"\1", text, flags=re.MULTILINE)


def test_example_configs_parse_as_documented() -> None:
    from sensdug.config import KonsensConfig, parse_konsens_config

    k = (SYSTEMD / "konsens.toml").read_text()
    assert parse_konsens_config(k) == KonsensConfig()  # the shown values are the defaults
    full = parse_konsens_config(_uncommented(k))
    assert full.tls_cert and full.tls_key and len(full.tokens) == 2
    s = (SYSTEMD / "sensdug.toml").read_text()
    assert parse_sensdug_config(s) == SensdugConfig()
    sfull = parse_sensdug_config(_uncommented(s))
    assert sfull.tls and sfull.token and sfull.pos == Position(2.4, 3.6, 0, "lab")


@pytest.mark.parametrize("unit", ["konsens.service", "sensdug.service"])
def test_unit_files_verify(unit: str, tmp_path: Path) -> None:
    import shutil

    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is missing (Debian: apt install systemd)")
    text = (SYSTEMD / unit).read_text()
    assert "ExecStart=/opt/rfkon/venv/bin/" in text and "ProtectSystem=strict" in text
    if unit == "sensdug.service":
        assert "AmbientCapabilities=CAP_NET_ADMIN\n" in text
        assert "CapabilityBoundingSet=CAP_NET_ADMIN\n" in text
    else:
        assert "CapabilityBoundingSet=\n" in text
    venv_bin = Path(sys.executable).parent
    (tmp_path / unit).write_text(text.replace("/opt/rfkon/venv/bin/", f"{venv_bin}/"))
    r = subprocess.run([analyze, "verify", str(tmp_path / unit)], capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr


def test_sensdug_run_cli_until_sigterm(
    fake_iw: FakeIw, mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    """The real process under a test-bound NOTIFY_SOCKET (haskond.service's Notifier, as
    haskond): READY=1 with the node's STATUS, WATCHDOG=1 while it works, STOPPING=1."""
    state = tmp_path / "state"
    notify = NotifySocket(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), WATCHDOG_USEC="1000000")
    with KonsensInThread(konsens_config(mongo_server, mongo_db)) as k:
        proc = subprocess.Popen(
            [*SENSDUG, "run", "--konsens", f"127.0.0.1:{k.port}", "--node", "cli-node",
             "--iface", "wlan0", "--interval", "0.02", "--state-dir", str(state)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        try:
            wait_for(lambda: len(stored_ids(mongo_server, mongo_db)) >= 5, what="5 stored")
            wait_for(lambda: "WATCHDOG=1" in notify.fields(), what="WATCHDOG=1")
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=60)
            notify.close()
        assert proc.returncode == 0, err
        summary = re.fullmatch(r"sensdug run: stopped; scans (\d+), sent (\d+), acked (\d+), "
                               r"rejected 0, queued (\d+), dropped 0\n", out)  # fmt: skip
        assert summary is not None, out  # the summary line on stop
        scans, sent, acked, queued = map(int, summary.groups())
        assert scans == acked + queued and sent >= acked >= 5
        fields = notify.fields()
        ready = fields.index("READY=1")
        assert fields[ready + 1].startswith("STATUS=node cli-node"), fields[:3]
        assert "WATCHDOG=1" in fields[ready:]
        assert any(f.startswith("STATUS=scans ") for f in fields)
        assert fields[-1] == "STOPPING=1"
        # what was still unacknowledged at the stop goes with the next start
        drain(Agent(agent_config(tmp_path, k.port, node="cli-node", state_dir=str(state))))
        ids = stored_ids(mongo_server, mongo_db)
        assert len(ids) == len(set(ids)) == len(fake_iw.calls())  # one message per iw scan
        with mongo_server.client() as c:
            assert {d["node"] for d in c[mongo_db][WIFI].find()} == {"cli-node"}


# --------------------------------------------------------------------------- full disk


def big_scan(n_aps: int = 200) -> Scan:
    """A scan whose message line is about 25 kB (long SSIDs), to fill a disk quickly."""
    return Scan(0.0, time.time(), "wlan0", tuple(
        BSS(f"aa:bb:cc:dd:{i // 256:02x}:{i % 256:02x}", f"s{i:03d}" + "x" * 60, 2412.0,
            -30.0 - i % 80) for i in range(n_aps)
    ))  # fmt: skip


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 1 MiB file system: a tmpfs mounted at ``tmp_path/small`` (needs root)."""
    d = tmp_path / "small"
    d.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a 1 MiB tmpfs for the full-disk test needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,mode=0700", "tmpfs", str(d)],
                       capture_output=True, text=True, timeout=30)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip() or r.returncode}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True, timeout=30)


def test_outbox_on_sqlite_full_drops_the_oldest_instead_of_raising(tmp_path: Path) -> None:
    """SQLITE_FULL staged without a mount: the writing connection may grow the database
    to 40 pages (PRAGMA max_page_count). put() used to raise (its ROLLBACK after SQLite's
    own rollback hid the error as "cannot rollback - no transaction is active")."""
    box = Outbox(tmp_path / "o.sqlite3", max_bytes=10_000_000)
    box._db().execute("PRAGMA max_page_count = 40")  # this thread's connection: put's
    line = b"y" * 3000 + b"\n"
    results = [box.put(f"m{i:03d}", line) for i in range(120)]
    assert all(results)  # each new line took the place of old ones
    kept = [e.msg_id for e in box.peek(1000)]
    assert box.stats.dropped == 120 - len(kept) > 0 and box.stats.lost == 0
    assert kept == [f"m{i:03d}" for i in range(120 - len(kept), 120)]  # the newest
    assert box.stats.disk_full >= 1
    assert box.remove(kept) == len(kept) and len(box) == 0
    box.close()


def fill(path: Path) -> None:
    """Write ``path`` until the file system has not one byte left (another process's
    log, say)."""
    with path.open("ab", buffering=0) as f:
        for chunk in (65536, 4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * chunk)


def test_disk_filled_by_another_process_loses_counted_lines_and_keeps_acks(
    small_disk: Path,
) -> None:
    """Not one byte left and the WAL pinned by a reader: a new line cannot be written
    (put False, counted in lost) and acknowledged lines cannot be deleted (kept in memory:
    not resent, not counted as queued). Space back: the deletes are written, the state
    ends."""
    path = small_disk / "outbox.sqlite3"
    box = Outbox(path, max_bytes=10_000_000)
    for i in range(10):
        assert box.put(f"m{i}", LINE_1001)
    reader = sqlite3.connect(path)  # an open read transaction: the WAL cannot restart
    reader.execute("BEGIN")
    reader.execute("SELECT COUNT(*) FROM outbox").fetchone()
    fill(small_disk / "log1")
    n = 10
    while not box.disk_full and n < 500:  # until the WAL's own slack is used up
        assert box.put(f"m{n}", LINE_1001)  # (the last in the reserve given up)
        n += 1
    assert box.disk_full and not box.reserve_path.exists()
    fill(small_disk / "log2")
    while box.put(f"m{n}", LINE_1001) and n < 1000:
        n += 1
    assert box.stats.lost == 1 and box.disk_full
    oldest = [e.msg_id for e in box.peek(2)]
    queued = len(box)
    assert box.remove([*oldest, "nope"]) == 2
    assert len(box) == queued - 2 and box.disk_full
    assert set(oldest).isdisjoint(e.msg_id for e in box.peek(1000))  # not resent
    look = sqlite3.connect(path)  # what is committed: the deletes could not be written
    assert look.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] == queued
    look.close()
    reader.rollback()
    reader.close()
    (small_disk / "log1").unlink()
    (small_disk / "log2").unlink()
    assert box.put("last", LINE_1001)  # writes the waiting deletes, then leaves the state
    assert not box.disk_full and box.reserve_path.exists()
    ids = [e.msg_id for e in box.peek(1000)]
    assert set(oldest).isdisjoint(ids) and ids[-1] == "last" and len(ids) == len(box)
    check = sqlite3.connect(path)
    assert check.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] == len(box)  # deleted
    check.close()
    assert box.stats.disk_full == 1
    box.close()


def test_full_disk_is_a_state_and_the_outbox_drains_when_konsens_returns(
    small_disk: Path,
    fake_iw: FakeIw,
    mongo_server: MongoServer,
    mongo_db: str,
    tmp_path: Path,
    running: list[Running],
    caplog: pytest.LogCaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The state dir on a real 1 MiB tmpfs, KONSENS down: scans fill the disk; the agent
    keeps running, says so once (log, STATUS=), drops the oldest messages, counts them;
    KONSENS back: everything still queued is stored once and the outbox drains."""
    from haskond.service import Notifier

    port = free_port()
    notify = NotifySocket(tmp_path / "notify.sock")
    monkeypatch.setenv("NOTIFY_SOCKET", str(notify.path))  # systemd-python reads it there
    ids = (f"n1-{i:05d}" for i in range(100_000))
    agent = Agent(
        agent_config(tmp_path, port, state_dir=str(small_disk)),
        rng=random.Random(8),
        notifier=Notifier(),
        new_msg_id=lambda: next(ids),
    )
    try:
        caplog.set_level("WARNING", logger="sensdug.outbox")
        for _ in range(60):  # ~25 kB each: about twice what the disk holds
            assert agent.enqueue_scan(big_scan())
        assert agent.outbox.disk_full and agent.outbox.stats.dropped > 0
        running.append(Running(agent))  # the scan loop on a full disk (fake iw scans)
        scans = agent.stats.scans
        wait_for(lambda: agent.stats.scans >= scans + 5, what="5 scans on the full disk")
        wait_for(lambda: any("DISK FULL" in f for f in notify.fields()), what="STATUS=")
        assert running[0].thread.is_alive()
        with KonsensInThread(konsens_config(mongo_server, mongo_db, listen=f"127.0.0.1:{port}")):
            wait_for(lambda: agent.stats.acked >= agent.stats.scans - agent.outbox.stats.dropped,
                     what="every queued message acknowledged")  # fmt: skip
            running[0].stop()
            drain(agent)
        stored = stored_ids(mongo_server, mongo_db)
        queued = agent.stats.scans - agent.outbox.stats.dropped
        assert len(stored) == len(set(stored)) == queued > 0
        assert f"n1-{agent.stats.scans + agent.stats.not_queued - 1:05d}" in stored  # newest
        full_warnings = [r for r in caplog.records if "disk is full" in r.getMessage()]
        assert len(full_warnings) == agent.outbox.stats.disk_full == 1  # logged once
        print(f"full disk: {len(stored)} stored; {agent.status()}")
    finally:
        notify.close()


# --------------------------------------------------------------------------- command line


def one_line_error(r: subprocess.CompletedProcess[str]) -> str:
    """The stderr of a refused command: exactly one line, no traceback."""
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.mark.parametrize(
    ("flags", "words"),
    [
        (["--x", "nan"], "argument --x: expected a finite number of metres"),
        (["--x", "inf"], "argument --x: expected a finite number of metres"),
        (["--y=-inf"], "argument --y: expected a finite number of metres"),
        (["--x", "1e300"], "argument --x: expected a finite number of metres in [-1e+06, 1e+06]"),
        (["--y", "nan"], "argument --y: expected a finite number"),
        (["--floor", "5000"], "argument --floor: expected a floor number in [-1000, 1000]"),
        (["--floor", "1.5"], "argument --floor: expected a floor number"),
        (["--scans", "0"], "argument --scans: expected a number of scans in [1, "),
        (["--timeout", "nan"], "argument --timeout: expected seconds"),
        (["--interval", "inf"], "argument --interval: expected seconds"),
        (["--map", ""], "bad position: pos.map must not be empty"),
    ],
)
def test_survey_refuses_bad_arguments_before_any_scan(
    flags: list[str], words: str, fake_iw: FakeIw, tmp_path: Path
) -> None:
    """`--x nan` used to scan 8 times, then fail to encode (a traceback)."""
    argv = [*SENSDUG, "survey", "--x", "1", "--y", "2", "--scans", "8", "--state-dir",
            str(tmp_path / "s"), "--konsens", f"127.0.0.1:{free_port()}", *flags]  # fmt: skip
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60)  # the last wins
    line = one_line_error(r)
    assert line.startswith("sensdug survey: error: ") and words in line, line
    assert r.returncode == 2 and fake_iw.calls() == []  # refused up front: no scan


def test_survey_on_an_unusable_state_dir_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    for state, why in ((tmp_path / "file", "not a directory"),
                       (Path("/proc/nope/state"), "No such file or directory")):  # fmt: skip
        r = subprocess.run([*SENSDUG, "survey", "--x", "1", "--y", "2", "--scans", "1",
                            "--state-dir", str(state)], capture_output=True, text=True,
                           timeout=60)  # fmt: skip
        line = one_line_error(r)
        assert r.returncode == 1
        assert f"cannot open the outbox {state}/outbox.sqlite3" in line and why in line, line
    r = subprocess.run([*SENSDUG, "run", "--state-dir", str(tmp_path / "file")],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 1 and "sensdug run: error: cannot open the outbox" in one_line_error(r)


def test_survey_as_a_plain_user_on_the_default_state_dir(tmp_path: Path) -> None:
    """A non-root user without --state-dir gets /var/lib/sensdug: Permission denied, one
    line. As root the child drops to nobody (65534) after importing what it needs."""
    default = Path(SensdugConfig().state_dir)
    root = os.geteuid() == 0
    drop = "os.setgroups([]); os.setgid(65534); os.setuid(65534)" if root else "pass"
    if not root and os.access(default if default.exists() else default.parent, os.W_OK):
        pytest.skip(f"{default} is writable by this user")
    code = ("import os, sensdug.cli as c, sensdug.agent, sensdug.outbox\n"
            "c.sensdug_parser().format_help()\n"
            f"{drop}\nraise SystemExit(c.sensdug_main())")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code, "survey", "--x", "1", "--y", "2",
                        "--scans", "1"], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)  # fmt: skip
    line = one_line_error(r)
    assert f"cannot open the outbox {default}/outbox.sqlite3" in line, line
    assert "Permission denied" in line and "--state-dir" in line, line


@pytest.mark.parametrize("prog", ["sensdug", "konsens"])
def test_version_log_level_and_verbose_before_the_sub_command(prog: str) -> None:
    """One convention on haskond, sensdug and konsens: --version, --log-level LEVEL and
    -v/--verbose (= debug) before the sub-command; --log-level keeps its old spelling."""
    from haskond import __version__
    from sensdug.cli import konsens_parser, sensdug_parser

    main = [sys.executable, "-c", f"from sensdug.cli import {prog}_main as m; "
            "raise SystemExit(m())"]  # fmt: skip
    r = subprocess.run([*main, "--version"], capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout.strip()) == (0, f"{prog} {__version__}")
    parser = sensdug_parser() if prog == "sensdug" else konsens_parser()[0]
    sub = ["run"] if prog == "sensdug" else ["serve"]
    assert parser.parse_args(["-v", *sub]).verbose == 1
    assert parser.parse_args(["--verbose", *sub]).verbose == 1
    assert parser.parse_args(["--log-level", "warning", *sub]).log_level == "warning"
    assert parser.parse_args(["--log-level", "DEBUG", *sub]).log_level == "debug"
    assert parser.parse_args(sub).log_level == "info"
    r = subprocess.run([*main, "--log-level", "loud", *sub], capture_output=True, text=True,
                       timeout=60)  # fmt: skip
    assert "invalid choice: 'loud'" in one_line_error(r)


def test_every_flag_has_help_with_its_default() -> None:
    import argparse

    from sensdug.cli import konsens_parser, sensdug_parser

    kparser, ksub = konsens_parser()
    parsers = {"sensdug": sensdug_parser(), "konsens": kparser,
               "konsens serve": ksub.choices["serve"]}  # fmt: skip
    sparser = parsers["sensdug"]
    for action in sparser._actions:
        if isinstance(action, argparse._SubParsersAction):
            parsers.update({f"sensdug {k}": v for k, v in action.choices.items()})
    missing = []
    for name, parser in parsers.items():
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction | argparse._HelpAction):
                continue
            if isinstance(a, argparse._VersionAction) or a.required:
                ok = bool(a.help)
            else:
                ok = bool(a.help) and "(default: " in a.help
            if not ok:
                missing.append(f"{name} {a.option_strings[0]}")
    assert missing == []


def test_verbose_means_debug(fake_iw: FakeIw, tmp_path: Path) -> None:
    """-v shows the scanner's debug lines (a busy radio retried); --log-level info not."""
    from test_scanner import BUSY

    def survey(*top: str) -> str:
        done = len(fake_iw.calls())  # the fake's steps count every call so far
        fake_iw.program(trigger=[SIX] * done + [BUSY, SIX])
        r = subprocess.run([*SENSDUG, *top, "survey", "--x", "1", "--y", "2", "--scans", "1",
                            "--timeout", "0", "--state-dir", str(tmp_path / "s"),
                            "--konsens", f"127.0.0.1:{free_port()}"],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
        assert "1 scans queued" in r.stdout, r.stderr
        return r.stderr

    assert "busy" in survey("-v") and "DEBUG" in survey("--verbose")
    assert "busy" not in survey("--log-level", "info")
