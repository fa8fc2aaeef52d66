"""KONSENS against hostile clients (issue 13 §2), over real TCP/TLS and a real MongoDB
wire server (nx-27017, or MONGODB_URI).

Each test reproduces one way a client could lock KONSENS out, poison other nodes' writes
or make a node lose a scan, and checks the behaviour that prevents it. Waits have
generous safety-net timeouts; nothing asserts on elapsed time.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
from realparts_konsens import (
    WAIT_S,
    LineClient,
    as_line,
    client_context,
    konsens_config,
    make_cert,
    wait_for,
    wifi_doc,
)
from realparts_mongo import MongoServer

from bench.livesim import free_port
from haskond.mapstore import build_radio_map
from sensdug.apstore import load_observations
from sensdug.config import KonsensConfig
from sensdug.konsens import HoldOff, KonsensInThread, _put
from sensdug.protocol import decode_line
from sensdug.store import COLLECTIONS, Store, document_id, pending_bytes, to_document

WIFI = COLLECTIONS["wifi"]
KONSENS = [sys.executable, "-c", "from sensdug.cli import konsens_main as m; raise SystemExit(m())"]
HUGE = 10**400  # json.dumps writes all 401 digits; float() of it overflows


def docs(server: MongoServer, db: str, **query: Any) -> list[dict[str, Any]]:
    with server.client() as c:
        return list(c[db][WIFI].find(query))


def utf8_line(d: Any) -> bytes:
    """``d`` as a line with raw UTF-8 (no \\u escapes): short lines, long acks."""
    return json.dumps(d, ensure_ascii=False, separators=(",", ":")).encode() + b"\n"


# --------------------------------------------------------------------------- slots


class NonReader:
    """A client with a 4 KiB receive buffer that pipelines ``lines`` and never reads its
    acks; its sending stops when the server stops reading (send timeout) or resets it,
    then ``ending`` ("close", "half-close") is applied."""

    def __init__(self, port: int, lines: bytes, ending: str, max_bytes: int = 10_000_000):
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.connect(("127.0.0.1", port))
        self.sock.settimeout(5.0)  # the server stopped reading: stop sending
        self.sent = 0
        self._lines, self._ending, self._max = lines, ending, max_bytes
        self.thread = threading.Thread(target=self._run)
        self.thread.start()

    def _run(self) -> None:
        try:
            while self.sent < self._max:
                self.sock.sendall(self._lines)
                self.sent += len(self._lines)
        except OSError:
            pass
        try:
            if self._ending == "close":
                self.sock.close()
            else:
                self.sock.shutdown(socket.SHUT_WR)  # still open, still not reading
        except OSError:
            pass

    def close(self) -> None:
        self.thread.join(WAIT_S)
        self.sock.close()


@pytest.mark.parametrize("ending", ["close", "half-close"])
def test_clients_that_never_read_their_acks_free_their_slots(
    own_mongo_server: MongoServer, ending: str
) -> None:
    # MongoDB down: every line is answered at once (db_unavailable), so the acks pile up
    # fast; a 512-byte msg_id makes each ack ~600 bytes against the client's 4 KiB buffer
    own_mongo_server.stop()
    cfg = konsens_config(
        own_mongo_server, "rfkon", max_connections=2, idle_timeout_s=1.0,
        max_inflight_per_connection=4, db_timeout_s=0.3, db_retry_s=0.2,
    )  # fmt: skip
    k = KonsensInThread(cfg).start(wait_db_s=None)
    hostile: list[NonReader] = []
    try:
        good = utf8_line(wifi_doc("\U0001f600" * 128, n=0)) * 200
        hostile += [NonReader(k.port, good, ending) for _ in range(2)]
        # accepted first (connect() returns before the server's accept is counted)
        wait_for(lambda: k.stats.connections == 2, what="both clients accepted")
        wait_for(lambda: k.stats.active == 0, what="both slots freed")
        if ending == "half-close":  # (a closing client may reset the socket before it is cut)
            assert k.stats.cut_unread == 2  # cut off: they never left
        own_mongo_server.start()
        c = LineClient(k.port)
        wait_for(lambda: (c.exchange(wifi_doc("after")) or {}).get("ok") is True,
                 what="a new client to be served")  # fmt: skip
        assert k.stats.refused_limit == 0
    finally:
        for h in hostile:
            h.close()
        k.stop()


@pytest.mark.parametrize("tls", [False, True])
def test_a_client_that_never_reads_gets_few_lines_answered(
    mongo_server: MongoServer, mongo_db: str, tmp_path: Path, tls: bool
) -> None:
    # what KONSENS decodes for a client that never reads is bounded by the acks its
    # buffers hold (8 KiB unsent, an 8 KiB send buffer) and its 64 KiB receive buffer:
    # with autotuned buffers one such client cost 7,722 (plain) / 15,484 (TLS) lines
    over: dict[str, Any] = {}
    if tls:
        cert, key = make_cert(tmp_path)
        over = {"tls_cert": str(cert), "tls_key": str(key)}
    with KonsensInThread(konsens_config(mongo_server, mongo_db, **over)) as k:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(("127.0.0.1", k.port))
        if tls:
            s = client_context(cert).wrap_socket(s, server_hostname="localhost")
        s.settimeout(5.0)  # a send blocked this long: KONSENS stopped reading this socket
        lines = b"".join(as_line(wifi_doc(f"m{i}", n=30)) for i in range(100))
        with s, contextlib.suppress(OSError):
            while True:
                s.sendall(lines)
            # no line of it read now, none answered
        assert 0 < k.stats.lines <= 3000


def test_a_reply_put_never_waits_for_an_ack_writer_that_ended() -> None:
    # the one step every way out of a connection (a line, EOF, the flood cut) takes: the
    # reader hands the ack writer an item; a writer that gave up must not strand it
    async def scenario() -> tuple[bool, bool, bool]:
        replies: asyncio.Queue[Any] = asyncio.Queue(1)
        replies.put_nowait("the acks of a client that does not read")
        stalled = asyncio.get_running_loop().create_future()
        writer = asyncio.ensure_future(stalled)  # an ack writer, stalled on a drain
        pending = asyncio.ensure_future(_put(replies, None, writer))
        await asyncio.sleep(0)
        waited = not pending.done()  # full queue, writer alive: the put waits
        stalled.cancel()  # the writer gives up (its drain timed out)
        given_up = await asyncio.wait_for(pending, WAIT_S)
        replies.get_nowait()
        return waited, given_up, await _put(replies, "next", writer)

    waited, given_up, with_room = asyncio.run(scenario())
    assert waited and given_up is False and with_room is True


def test_tokenless_clients_sending_blank_lines_are_closed_after_the_grace(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, tokens={"n1": "s3cret"}, max_connections=3,
                         auth_grace_s=0.5)  # fmt: skip
    with KonsensInThread(cfg) as k:
        stop = threading.Event()
        squatters = [LineClient(k.port) for _ in range(3)]

        def keep_alive(c: LineClient) -> None:
            try:
                while not stop.is_set():
                    c.send(b"\n")
                    stop.wait(0.1)
            except OSError:
                pass

        threads = [threading.Thread(target=keep_alive, args=(c,)) for c in squatters]
        for t in threads:
            t.start()
        try:
            assert all(c.closed_by_server() for c in squatters)
        finally:
            stop.set()
            for t in threads:
                t.join()
        assert k.stats.cut_grace == 3
        wait_for(lambda: k.stats.active == 0, what="the squatters' slots")
        c = LineClient(k.port)
        assert c.exchange(wifi_doc("real", token="s3cret")) == {"ack": "real", "ok": True}
        # authenticated, it outlives the grace period
        time.sleep(0.7)
        assert c.exchange(wifi_doc("later", token="s3cret")) == {"ack": "later", "ok": True}


def test_blank_lines_are_no_sign_of_life(mongo_server: MongoServer, mongo_db: str) -> None:
    cfg = konsens_config(mongo_server, mongo_db, idle_timeout_s=0.5)
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port)
        assert c.exchange(wifi_doc("one")) == {"ack": "one", "ok": True}
        stop = threading.Event()

        def blanks() -> None:
            try:
                while not stop.is_set():
                    c.send(b"\n")
                    stop.wait(0.05)
            except OSError:
                pass

        t = threading.Thread(target=blanks)
        t.start()
        try:
            assert c.closed_by_server()
        finally:
            stop.set()
            t.join()
        assert k.stats.cut_idle == 1


def test_tls_handshakes_count_from_accept_and_are_capped(
    mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    cert, key = make_cert(tmp_path)
    cfg = konsens_config(mongo_server, mongo_db, tls_cert=str(cert), tls_key=str(key),
                         max_connections=2, line_timeout_s=60.0)  # fmt: skip
    with KonsensInThread(cfg) as k:
        silent = [socket.create_connection(("127.0.0.1", k.port)) for _ in range(20)]
        try:
            wait_for(lambda: k.stats.refused_limit == 18, what="18 connections refused")
            assert k.stats.active == 2 and k.stats.handshaking == 2
            for s in silent[2:]:  # closed at once, not after line_timeout_s
                s.settimeout(WAIT_S)
                assert s.recv(1) == b""
        finally:
            for s in silent:
                s.close()
        wait_for(lambda: k.stats.active == 0, what="the two handshakes to end")
        c = LineClient(k.port, client_context(cert))
        assert c.exchange(wifi_doc("tls")) == {"ack": "tls", "ok": True}

    cfg = konsens_config(mongo_server, mongo_db, tls_cert=str(cert), tls_key=str(key),
                         max_handshakes=2, line_timeout_s=60.0, auth_grace_s=60.0)  # fmt: skip
    with KonsensInThread(cfg) as k:
        silent = [socket.create_connection(("127.0.0.1", k.port)) for _ in range(5)]
        try:
            wait_for(lambda: k.stats.refused_handshakes == 3, what="3 handshakes refused")
            assert k.stats.handshaking == 2
        finally:
            for s in silent:
                s.close()


def test_tls_handshake_within_the_grace_period(
    mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    cert, key = make_cert(tmp_path)
    cfg = konsens_config(mongo_server, mongo_db, tls_cert=str(cert), tls_key=str(key),
                         auth_grace_s=0.3, line_timeout_s=60.0)  # fmt: skip
    with KonsensInThread(cfg) as k:
        s = socket.create_connection(("127.0.0.1", k.port), WAIT_S)
        try:
            assert s.recv(1) == b""  # never said ClientHello: closed after the grace
        finally:
            s.close()
        wait_for(lambda: k.stats.cut_handshake == 1, what="the handshake counted as cut")


# --------------------------------------------------------------------------- hold-off


def from_addr(port: int, host: str) -> socket.socket:
    """A TCP connection to KONSENS from the loopback address ``host`` (Linux routes all of
    127/8 to lo: each address stands for another host)."""
    return socket.create_connection(("127.0.0.1", port), WAIT_S, source_address=(host, 0))


def flood(port: int, host: str, n: int = 32) -> list[bytes]:
    """``n`` bad lines from ``host`` (a flood cut at the defaults): its acks up to EOF."""
    with from_addr(port, host) as s, s.makefile("rb") as f:
        s.sendall(b"{\n" * n)
        return list(iter(f.readline, b""))


def refused_at_accept(port: int, host: str) -> bool:
    """A new connection from ``host`` that sends a valid line is closed without reading it
    (True: at most one ``busy`` ack, then EOF or a reset as the line was unread), or the
    line is stored (False)."""
    with from_addr(port, host) as s, s.makefile("rb") as f:
        try:
            s.sendall(as_line(wifi_doc(f"probe-{host}", node="probe")))
            first = f.readline()
            if first and json.loads(first)["ok"]:
                return False
            assert not first or b"held off" in first, first
            assert f.readline() == b""
        except ConnectionResetError:  # closed with our line unread
            pass
        return True


def test_a_flood_cut_address_is_refused_at_accept_during_its_holdoff(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, holdoff_s=0.5, holdoff_max_s=2.0)
    with KonsensInThread(cfg) as k:
        good = LineClient(k.port)  # 127.0.0.1: another host than the flooder
        assert len(flood(k.port, "127.0.0.2")) == 32 and k.stats.cut_flood == 1
        assert k.stats.holdoffs == 1
        assert refused_at_accept(k.port, "127.0.0.2")
        assert k.stats.refused_holdoff == 1 and k.stats.connections == 2  # never served
        assert good.exchange(wifi_doc("g1")) == {"ack": "g1", "ok": True}  # open: served
        assert LineClient(k.port).exchange(wifi_doc("g2")) == {"ack": "g2", "ok": True}  # new
        wait_for(lambda: not refused_at_accept(k.port, "127.0.0.2"), what="the hold-off to end")
        assert len(flood(k.port, "127.0.0.2")) == 32  # served again, and cut again
        assert k.stats.holdoffs == 2 and refused_at_accept(k.port, "127.0.0.2")


def test_holdoff_zero_never_refuses(mongo_server: MongoServer, mongo_db: str) -> None:
    cfg = konsens_config(mongo_server, mongo_db)
    assert cfg.first_holdoff_s == 0  # the default on loopback: every client shares 127.0.0.1
    with KonsensInThread(cfg) as k:
        for _ in range(3):
            assert len(flood(k.port, "127.0.0.2")) == 32
        assert k.stats.cut_flood == 3 and k.stats.holdoffs == k.stats.refused_holdoff == 0


def test_the_holdoff_is_on_by_default_when_listening_on_the_network() -> None:
    from haskond.errors import ConfigError
    from sensdug.config import KonsensConfig

    assert KonsensConfig(listen="0.0.0.0:7447").first_holdoff_s == 1.0
    assert KonsensConfig(listen="[::]:7447").first_holdoff_s == 1.0
    assert KonsensConfig(listen="konsens.lan:7447").first_holdoff_s == 1.0
    assert KonsensConfig(listen="127.0.0.1:7447").first_holdoff_s == 0.0
    assert KonsensConfig(listen="localhost:7447").first_holdoff_s == 0.0
    assert KonsensConfig(listen="0.0.0.0:7447", holdoff_s=0.0).first_holdoff_s == 0.0
    with pytest.raises(ConfigError, match="holdoff_max_s: must be >= holdoff_s"):
        KonsensConfig(listen="0.0.0.0:7447", holdoff_max_s=0.5)


def test_a_failed_tls_handshake_holds_its_address_off_before_tls(
    mongo_server: MongoServer, mongo_db: str, tmp_path: Path
) -> None:
    cert, key = make_cert(tmp_path)
    cfg = konsens_config(mongo_server, mongo_db, tls_cert=str(cert), tls_key=str(key),
                         holdoff_s=60.0, holdoff_max_s=60.0)  # fmt: skip
    with KonsensInThread(cfg) as k:
        with from_addr(k.port, "127.0.0.3") as s:
            s.sendall(b"not a ClientHello\r\n\r\n")
            with contextlib.suppress(ConnectionResetError):
                while s.recv(4096):  # a TLS alert, then closed
                    pass
        wait_for(lambda: k.stats.cut_handshake == 1, what="the failed handshake")
        with from_addr(k.port, "127.0.0.3") as s:
            assert s.recv(1) == b""  # closed at accept: no handshake, no busy line under TLS
        assert k.stats.refused_holdoff == 1 and k.stats.cut_handshake == 1
        c = LineClient(k.port, client_context(cert))  # another address: a full handshake
        assert c.exchange(wifi_doc("tls")) == {"ack": "tls", "ok": True}


def test_holdoff_doubles_per_repeat_up_to_its_maximum_and_forgets() -> None:
    h = HoldOff(first_s=1.0, max_s=8.0, max_peers=16)  # times: the caller's, in s
    assert h.held("a", 0.0) == 0.0
    assert h.strike("a", 0.0) == 1.0 and h.held("a", 0.5) == 0.5 and h.held("b", 0.5) == 0
    assert h.strike("a", 0.5) == 0.0  # while held off: unchanged
    assert [h.strike("a", t) for t in (2.0, 5.0, 10.0, 19.0, 28.0)] == [2.0, 4.0, 8.0, 8.0, 8.0]
    assert h.held("a", 36.0) == 0.0
    assert h.strike("b", 30.0) == 1.0  # "a" (until 36) is in front of "b": kept for now
    assert h.strike("a", 44.0) == 1.0  # behaved for max_s after its hold-off: anew
    assert h.held("b", 100.0) == 0.0 and len(h) == 0  # both forgotten
    for t in (0.0, 2.0, 5.0, 10.0):  # "x" up to 8 s (until 18), then "a" once behind it
        h.strike("x", 200 + t)
    assert h.strike("a", 211.0) == 1.0
    assert h.strike("a", 220.5) == 1.0  # over 8 s after its hold-off, though still listed
    assert HoldOff(0.0, 60.0, 16).strike("a", 0.0) == 0.0  # off


def test_the_holdoff_table_is_bounded(mongo_server: MongoServer, mongo_db: str) -> None:
    cfg = konsens_config(mongo_server, mongo_db, holdoff_s=60.0, holdoff_max_s=60.0,
                         holdoff_peers=4)  # fmt: skip
    with KonsensInThread(cfg) as k:
        assert k.server is not None
        hosts = [f"127.0.0.{i}" for i in range(2, 12)]
        for host in hosts:
            assert len(flood(k.port, host)) == 32
            assert len(k.server.holdoff) <= 4
        assert k.stats.holdoffs == 10
        assert all(refused_at_accept(k.port, h) for h in hosts[-4:])  # the newest 4 held
        assert not refused_at_accept(k.port, hosts[0])  # the oldest forgotten: served


# --------------------------------------------------------------------------- payloads


def _tok(d: dict[str, Any]) -> dict[str, Any]:
    return {**d, "token": "s3cret"}


POS = {"x": 1.0, "y": 2.0, "floor": 0, "map": "lab"}
HOSTILE: list[tuple[str, bytes, str | None]] = [
    # (name, the raw line, the code answered; None: stored)
    ("huge t", as_line(_tok(wifi_doc("h1", t=HUGE))), "invalid"),
    ("huge rss", as_line(_tok(wifi_doc("h2", readings=[
        {"mac": "aa:bb:cc:dd:ee:ff", "rss": -HUGE, "freq": 2412, "ssid": ""}]))), "invalid"),
    ("huge pos.x", as_line(_tok(wifi_doc("h3", pos={**POS, "x": HUGE}))), "invalid"),
    ("huge pos.y", as_line(_tok(wifi_doc("h4", pos={**POS, "y": -HUGE}))), "invalid"),
    ("huge freq", as_line(_tok(wifi_doc("h5", readings=[
        {"mac": "aa:bb:cc:dd:ee:ff", "rss": -50, "freq": HUGE, "ssid": ""}]))), "invalid"),
    ("huge floor", as_line(_tok(wifi_doc("h6", pos={**POS, "floor": HUGE}))), "invalid"),
    ("huge v", as_line(_tok(wifi_doc("h7", v=HUGE))), "invalid"),
    ("5000 digits", b'{"msg_id":"h8","t":' + b"9" * 5000 + b"}\n", "invalid"),
    ("surrogate token", as_line(wifi_doc("s1", token="\udc80")), "invalid"),
    ("surrogate ssid", as_line(_tok(wifi_doc("s2", readings=[
        {"mac": "aa:bb:cc:dd:ee:ff", "rss": -50, "freq": 2412, "ssid": "\udc80"}]))), "invalid"),
    ("surrogate msg_id", as_line(_tok(wifi_doc("\udc80"))), "invalid"),
    ("surrogate map", as_line(_tok(wifi_doc("s3", pos={**POS, "map": "\ud800x"}))), "invalid"),
    ("surrogate key", as_line(_tok({**wifi_doc("s4"), "\udfff": 1})), "invalid"),
    ("deep nesting", b'{"msg_id":"d1","v":' + b"[" * 900 + b"]" * 900 + b"}\n", "invalid"),
    ("deeper nesting", b"[" * 60_000 + b"\n", "invalid"),
    ("valid surrogate pair", as_line(_tok(wifi_doc("p1", readings=[
        {"mac": "aa:bb:cc:dd:ee:ff", "rss": -50, "freq": 2412, "ssid": "\U0001f600"}]))), None),
    ("an hour ahead", as_line(_tok(wifi_doc("f1", t=time.time() + 3600))), None),
]  # fmt: skip


def test_hostile_payloads_get_an_answer_and_the_connection_stays(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, tokens={"n1": "s3cret"})
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port)
        for i, (name, raw, code) in enumerate(HOSTILE):
            c.send(raw)
            a = c.ack()
            assert a is not None, f"{name}: the connection was dropped"
            assert (a["ok"], a.get("error")) == ((True, None) if code is None else (False, code)), (
                name,
                a,
            )
            assert c.exchange(_tok(wifi_doc(f"good{i}"))) == {"ack": f"good{i}", "ok": True}, name
        assert k.stats.connections == 1
        stored = {d["msg_id"] for d in docs(mongo_server, mongo_db)}
        assert stored == {f"good{i}" for i in range(len(HOSTILE))} | {"p1", "f1"}


def test_a_poisoner_cannot_fail_other_nodes_writes(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db)
    with KonsensInThread(cfg) as k:
        stop = threading.Event()
        poisoned: list[dict[str, Any]] = []

        def poisoner() -> None:
            p = LineClient(k.port)
            r = {"mac": "aa:bb:cc:dd:ee:ff", "rss": -50, "freq": 2412, "ssid": "\udc80"}
            bad = wifi_doc("poison", node="evil", readings=[r])
            while not stop.is_set():  # resends forever, as a node that is told to
                try:
                    a = p.exchange(bad)
                except OSError:
                    a = None
                if a is None:  # cut off as a flood: it comes back
                    p = LineClient(k.port)
                else:
                    poisoned.append(a)

        t = threading.Thread(target=poisoner)
        t.start()
        try:
            victim = LineClient(k.port)
            victim.send(*(as_line(wifi_doc(f"v{i}", node="victim")) for i in range(200)))
            acks = victim.acks(200)
        finally:
            stop.set()
            t.join()
        assert [a["ack"] if a and a["ok"] else a for a in acks] == [f"v{i}" for i in range(200)]
        assert poisoned and all(a["error"] == "invalid" for a in poisoned)
        assert len(docs(mongo_server, mongo_db, node="victim")) == 200


def test_a_document_bson_cannot_hold_fails_alone(mongo_server: MongoServer, mongo_db: str) -> None:
    # what validation refuses at the door, the store must still contain: a bad document
    # (built without decode_line) must not take its batch with it
    store = Store(mongo_server.uri, mongo_db)
    try:
        good = [to_document(decode_line(as_line(wifi_doc(f"g{i}"))), 1.0) for i in range(3)]
        bad = {**good[0], "_id": "n1/bad", "msg_id": "bad", "readings": [{"ssid": "\udc80"}]}
        big = {**good[0], "_id": "n1/big", "msg_id": "big", "n_readings": 2**70}
        res = store.insert("wifi", [good[0], bad, good[1], big, good[2]])
        assert (res.inserted, res.duplicates, res.failed, res.unstorable) == (3, 0, (), (1, 3))
        res = store.insert("wifi", [bad, good[0]])  # a resend: the good one is a duplicate
        assert (res.inserted, res.duplicates, res.unstorable) == (0, 1, (0,))
    finally:
        store.close()
    assert sorted(d["msg_id"] for d in docs(mongo_server, mongo_db)) == ["g0", "g1", "g2"]


# --------------------------------------------------------------------------- identity, clocks


def test_one_node_cannot_shadow_another_nodes_msg_id(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, tokens={"A": "token-a", "B": "token-b"})
    with KonsensInThread(cfg) as k:
        a, b = LineClient(k.port), LineClient(k.port)
        fake = wifi_doc("B-0001", node="A", n=1, token="token-a")
        real = wifi_doc("B-0001", node="B", n=3, token="token-b")
        assert a.exchange(fake) == {"ack": "B-0001", "ok": True}
        assert b.exchange(real) == {"ack": "B-0001", "ok": True}
        assert b.exchange(real) == {"ack": "B-0001", "ok": True}  # a resend: stored once
        assert k.stats.stored == 2 and k.stats.duplicates == 1
    (mine,) = docs(mongo_server, mongo_db, node="B")
    assert mine["_id"] == document_id("B", "B-0001") == "B/B-0001"
    assert mine["msg_id"] == "B-0001" and mine["n_readings"] == 3
    assert len(docs(mongo_server, mongo_db)) == 2


def test_map_building_counts_each_nodes_scans_with_the_same_msg_ids(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    # what haskond.mapbuild and sensdug.apstore read from KONSENS's documents (the string
    # _id in their $group keys, on nx-27017 too) still counts one scan per stored message
    with KonsensInThread(konsens_config(mongo_server, mongo_db)) as k:
        c = LineClient(k.port)
        for node in ("robot1", "robot2"):
            for i in range(3):
                d = wifi_doc(f"scan-{i}", node=node, n=2, pos={**POS, "x": 1.0})
                assert c.exchange(d) == {"ack": f"scan-{i}", "ok": True}
    built = build_radio_map(mongo_server.uri, mongo_db)
    assert built.radio_map.n_landmarks == 1 and built.radio_map.n_aps == 2
    assert built.stats.scans == 6 and built.stats.readings == 12
    assert built.radio_map.count is not None and built.radio_map.count.tolist() == [[6, 6]]
    obs = load_observations(mongo_server.uri, mongo_db)
    assert [o.readings.tolist() for o in obs] == [[6], [6]]


def test_a_server_clock_behind_the_nodes_loses_no_scan(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    # KONSENS booted before NTP: 10 minutes behind the nodes
    behind_s = 600.0
    cfg = konsens_config(mongo_server, mongo_db)
    with KonsensInThread(cfg, clock=lambda: time.time() - behind_s) as k:
        c = LineClient(k.port)
        for i in range(5):
            assert c.exchange(wifi_doc(f"scan{i}", t=time.time())) == {
                "ack": f"scan{i}",
                "ok": True,
            }
        assert c.exchange(wifi_doc("in-sync", t=time.time() - behind_s)) == {
            "ack": "in-sync",
            "ok": True,
        }
        assert k.stats.clock_skew == 5
    stored = {d["msg_id"]: d for d in docs(mongo_server, mongo_db)}
    assert len(stored) == 6 and "clock_skew_s" not in stored["in-sync"]
    for i in range(5):
        d = stored[f"scan{i}"]
        assert d["clock_skew_s"] == pytest.approx(d["t"] - d["received_t"])
        assert d["clock_skew_s"] > cfg.max_future_s


# --------------------------------------------------------------------------- memory, durability


def _deep_size(o: Any, seen: set[int] | None = None) -> int:
    """Bytes of ``o`` and everything it holds (each object once)."""
    seen = set() if seen is None else seen
    if id(o) in seen:
        return 0
    seen.add(id(o))
    n = sys.getsizeof(o)
    if isinstance(o, dict):
        n += sum(_deep_size(k, seen) + _deep_size(v, seen) for k, v in o.items())
    elif isinstance(o, list | tuple):
        n += sum(_deep_size(v, seen) for v in o)
    return n


@pytest.mark.parametrize(
    ("n", "ssid", "tech", "pos"),
    [(0, "", "bt", False), (1, "lab", "wifi", True), (30, "lab", "wifi", True),
     (1000, "", "wifi", True), (1000, "lab", "wifi", True), (1000, "", "bt", True),
     (200, "s" * 256, "wifi", True)],
)  # fmt: skip
def test_pending_bytes_bounds_a_documents_memory(n: int, ssid: str, tech: str, pos: bool) -> None:
    extra = {"freq": 2412, "ssid": ssid} if tech == "wifi" else {}
    readings = [
        {"mac": f"aa:bb:cc:dd:{i // 256:02x}:{i % 256:02x}", "rss": -40.5 - i % 60, **extra}
        for i in range(n)
    ]
    d = wifi_doc("x" * 128, node="n" * 64, tech=tech, readings=readings)
    if pos:
        d["pos"] = {**POS, "map": "m" * 128}
    raw = as_line(d)
    m = decode_line(raw)
    assert _deep_size(to_document(m, time.time())) <= pending_bytes(m, len(raw))


def test_pending_work_is_bounded_in_bytes(mongo_server: MongoServer, mongo_db: str) -> None:
    assert KonsensConfig().max_pending_bytes <= 256 * 2**20  # a Raspberry Pi-class collector
    cfg = konsens_config(mongo_server, mongo_db, max_pending_bytes=25_000, writers=1)
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port)
        lines = [as_line(wifi_doc(f"b{i}", n=30)) for i in range(3)]  # ~14 KB pending each
        c.send(b"".join(lines))  # one segment: one read
        acks = c.acks(3)
        assert [a["ok"] or a["error"] for a in acks] == [True, "busy", "busy"]  # type: ignore[index]
        wait_for(lambda: k.server is not None and k.server.pending_bytes == 0,
                 what="the pending bytes to be released")  # fmt: skip
        assert c.exchange(wifi_doc("b1", n=30)) == {"ack": "b1", "ok": True}


class GatedStore(Store):
    """The real :class:`Store`, whose inserts wait until ``gate`` is set (a slow MongoDB:
    the batch is in flight while a test does something to its connections)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.gate = threading.Event()
        self.waiting = threading.Event()

    def insert(self, tech: str, docs: Any) -> Any:
        self.waiting.set()
        self.gate.wait(WAIT_S)
        return super().insert(tech, docs)


def test_a_connection_reset_before_its_acks_releases_its_pending_bytes(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    lines = [as_line(wifi_doc(f"r{i}", node="rst", n=30)) for i in range(8)]
    cost = sum(pending_bytes(decode_line(x), len(x)) for x in lines)
    # room for one client's 8 lines and a little: bytes leaked by a reset one lock it up
    cfg = konsens_config(mongo_server, mongo_db, max_pending_bytes=cost + cost // 2, writers=1)
    store = GatedStore(cfg.mongo, cfg.db, timeout_s=cfg.db_timeout_s)
    with KonsensInThread(cfg, store=store) as k:
        assert k.server is not None
        s = socket.create_connection(("127.0.0.1", k.port), WAIT_S)
        s.sendall(b"".join(lines))
        wait_for(lambda: k.stats.lines == 8 and store.waiting.is_set(), what="a batch in flight")
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()  # RST: the acks in flight have no reader any more
        wait_for(lambda: k.stats.active == 0, what="the reset connection to end")
        store.gate.set()
        wait_for(lambda: k.server is not None and k.server.pending_bytes == 0,
                 what="the reset connection's pending bytes to be released")  # fmt: skip
        c = LineClient(k.port)
        c.send(b"".join(as_line(wifi_doc(f"g{i}", node="good", n=30)) for i in range(8)))
        assert all(a is not None and a["ok"] for a in c.acks(8))  # not "busy"


def test_freed_memory_is_given_back_after_activity_only(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, release_memory_s=0.05)
    with KonsensInThread(cfg) as k:
        for i in range(3):
            c = LineClient(k.port)
            assert c.exchange(wifi_doc(f"x{i}")) == {"ack": f"x{i}", "ok": True}
            c.close()
        wait_for(lambda: k.stats.active == 0 and k.stats.memory_releases >= 1,
                 what="the heap to be trimmed after the connections ended")  # fmt: skip
        time.sleep(0.5)  # ten periods without a connection or a batch ending
        idle = k.stats.memory_releases
        time.sleep(0.5)
        assert k.stats.memory_releases == idle  # nothing ended: nothing to give back
    with KonsensInThread(konsens_config(mongo_server, mongo_db, release_memory_s=0)) as k:
        assert LineClient(k.port).exchange(wifi_doc("y")) == {"ack": "y", "ok": True}
        time.sleep(0.2)
        assert k.stats.memory_releases == 0  # off


def test_an_idle_writer_does_not_hold_its_last_batch(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, writers=1, max_inflight_per_connection=500)
    store = GatedStore(cfg.mongo, cfg.db, timeout_s=cfg.db_timeout_s)
    tracemalloc.start()
    try:
        with KonsensInThread(cfg, store=store) as k:
            c = LineClient(k.port)
            gc.collect()
            before = tracemalloc.get_traced_memory()[0]
            c.send(b"".join(as_line(wifi_doc(f"h{i}", n=30)) for i in range(500)))
            wait_for(lambda: k.stats.lines == 500, what="500 lines queued behind the gate")
            store.gate.set()  # the writer's last batch: about 499 documents (~7 MB)
            assert all(a is not None and a["ok"] for a in c.acks(500))
            wait_for(lambda: k.server is not None and k.server.pending_bytes == 0,
                     what="every job answered")  # fmt: skip
            gc.collect()
            grown = tracemalloc.get_traced_memory()[0] - before
            assert grown < 2_000_000, f"{grown} B still held after the batch was answered"
    finally:
        tracemalloc.stop()


def test_writes_are_journaled_by_default(mongo_server: MongoServer, mongo_db: str) -> None:
    store = Store(mongo_server.uri, mongo_db)
    try:
        assert store.write_concern.document == {"j": True}
        res = store.insert("wifi", [to_document(decode_line(as_line(wifi_doc("j1"))), 1.0)])
        assert res.inserted == 1  # the wire server accepts j: true
    finally:
        store.close()
    sep = "&" if "?" in mongo_server.uri else "/?"
    for query, concern in (("journal=false", {"j": False}), ("w=0", {"w": 0})):
        other = Store(mongo_server.uri + sep + query, mongo_db)
        try:
            assert other.write_concern.document == concern
        finally:
            other.close()


# --------------------------------------------------------------------------- CLI


def test_serve_on_a_port_in_use_says_so_in_one_line() -> None:
    port = free_port()
    with socket.create_server(("127.0.0.1", port)) as taken:
        taken.listen()
        r = subprocess.run(
            [*KONSENS, "serve", "--listen", f"127.0.0.1:{port}", "--mongo",
             "mongodb://127.0.0.1:9/?serverSelectionTimeoutMS=100"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert r.returncode == 1
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert lines == [f"konsens: cannot listen on 127.0.0.1:{port}: Address already in use"], (
        r.stderr
    )


def test_hostile_benchmark_runs_small() -> None:
    root = Path(__file__).resolve().parent.parent
    r = subprocess.run(
        [sys.executable, str(root / "bench" / "konsens_hostile.py"), "--agents", "1",
         "--messages", "10", "--hostile", "4", "--settle-s", "0.2", "--release-s", "0",
         "--rounds", "2", "--plain", "--json"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "MONGODB_URI": ""},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["hostile"] == 4 and out["alone_messages_per_s"] > 0 and out["ratio"] > 0
    assert all(n >= 1 for n in out["hostile_connections"].values())
    assert set(out["hostile_connections_in_window"]) == set(out["hostile_connections"])
    assert out["holdoff_s"] == 1.0 and out["rss_mb_after"] > 0 and out["rss_mb_after_alone"] > 0
    assert (
        len(out["rss_mb_after_rounds"]) == 2
        and out["rss_mb_after_rounds"][0] == out["rss_mb_after"]
    )
    assert out["slots_back_to_baseline"] is True
