"""KONSENS over real TCP against a real MongoDB wire server (tests/realparts_mongo.py).

Every test talks to the server through sockets and checks what reached MongoDB with
pymongo. Waits have generous safety-net timeouts; nothing asserts on elapsed time.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from realparts_konsens import (
    LineClient,
    as_line,
    client_context,
    konsens_config,
    make_cert,
    wait_for,
    wifi_doc,
)
from realparts_mongo import MongoServer
from realparts_notify import NotifySocket

from haskond.errors import ConfigError
from sensdug.config import parse_konsens_config
from sensdug.konsens import KonsensInThread
from sensdug.store import COLLECTIONS

WIFI, BT = COLLECTIONS["wifi"], COLLECTIONS["bt"]
KONSENS = [sys.executable, "-c", "from sensdug.cli import konsens_main as m; raise SystemExit(m())"]


def docs(server: MongoServer, db: str, coll: str = WIFI) -> list[dict[str, Any]]:
    with server.client() as c:
        return list(c[db][coll].find())


# --------------------------------------------------------------------------- the fixture


def test_mongo_fixture_restarts_on_the_same_port_with_the_data(
    own_mongo_server: MongoServer,
) -> None:
    with own_mongo_server.client(serverSelectionTimeoutMS=300) as c:
        c.db.x.insert_one({"_id": 1})
        uri = own_mongo_server.uri
        own_mongo_server.stop()
        assert not own_mongo_server.running
        with pytest.raises(Exception, match=r"refused|Timeout|timed out"):
            c.db.x.find_one()
        own_mongo_server.start()
        assert own_mongo_server.uri == uri
        assert c.db.x.find_one() == {"_id": 1}


# --------------------------------------------------------------------------- storing


def test_message_stored_as_the_schema_says(
    konsens: KonsensInThread,
    mongo_server: MongoServer,
    mongo_db: str,
) -> None:
    c = LineClient(konsens.port)
    d = wifi_doc("n1-1", n=2, pos={"x": 2.4, "y": 3.6, "floor": 1, "map": "lab"}, token="x")
    d["readings"][0]["mac"] = "AA:BB:CC:DD:00:00"
    before = time.time()
    assert c.exchange(d) == {"ack": "n1-1", "ok": True}
    (doc,) = docs(mongo_server, mongo_db)
    received = doc.pop("received_t")
    assert before <= received <= time.time()
    assert doc == {
        "_id": "n1/n1-1", "msg_id": "n1-1", "v": 1, "node": "n1", "tech": "wifi", "t": d["t"],
        "pos": {"x": 2.4, "y": 3.6, "floor": 1, "map": "lab"}, "n_readings": 2,
        "readings": [
            {"mac": "aa:bb:cc:dd:00:00", "rss": -40.0, "freq": 2412, "ssid": "lab"},
            {"mac": "aa:bb:cc:dd:00:01", "rss": -41.0, "freq": 2412, "ssid": "lab"},
        ],
    }  # fmt: skip
    with mongo_server.client() as m:
        keys = [
            tuple(k for k, _ in ix["key"]) for ix in m[mongo_db][WIFI].index_information().values()
        ]
    assert ("node", "t") in keys and ("t",) in keys
    assert ("pos.map", "pos.floor", "pos.x", "pos.y") in keys


def test_bt_goes_to_its_collection_without_freq_or_ssid(
    konsens: KonsensInThread,
    mongo_server: MongoServer,
    mongo_db: str,
) -> None:
    c = LineClient(konsens.port)
    d = {**wifi_doc("bt-1"), "tech": "bt", "readings": [{"mac": "aa:bb:cc:dd:ee:02", "rss": -70}]}
    assert c.exchange(d) == {"ack": "bt-1", "ok": True}
    (doc,) = docs(mongo_server, mongo_db, BT)
    assert doc["readings"] == [{"mac": "aa:bb:cc:dd:ee:02", "rss": -70.0}] and "pos" not in doc
    assert docs(mongo_server, mongo_db, WIFI) == []


def test_pipelined_lines_are_answered_in_order_and_duplicates_stored_once(
    konsens: KonsensInThread,
    mongo_server: MongoServer,
    mongo_db: str,
) -> None:
    c = LineClient(konsens.port)
    ids = [f"m{i}" for i in range(300)] + ["m5", "m5", "m299"]  # resends, one in the same batch
    c.send(*(as_line(wifi_doc(i, n=30)) for i in ids))
    assert [a["ack"] if a and a["ok"] else a for a in c.acks(len(ids))] == ids
    stored = docs(mongo_server, mongo_db)
    assert sorted(d["msg_id"] for d in stored) == sorted(set(ids))
    assert konsens.stats.stored == 300 and konsens.stats.duplicates == 3
    # and again on a new connection, after everything was written
    c2 = LineClient(konsens.port)
    assert c2.exchange(wifi_doc("m0")) == {"ack": "m0", "ok": True}
    assert len(docs(mongo_server, mongo_db)) == 300


# --------------------------------------------------------------------------- bad input


def test_bad_lines_get_errors_and_the_connection_stays_usable(
    konsens: KonsensInThread,
) -> None:
    c = LineClient(konsens.port)
    big = b'{"msg_id": "big", "pad": "' + b"x" * 70_000 + b'"}\n'
    hot = [{"mac": "aa:bb:cc:dd:ee:ff", "rss": 9, "freq": 2412, "ssid": ""}]
    c.send(
        b"not json\n",
        as_line(wifi_doc("bad-rss", readings=hot)),
        big,
        b"\n",
        b"\xff\xfe\n",
        as_line({**wifi_doc("v2"), "v": 2}),
        as_line(wifi_doc("fine")),
    )
    acks = c.acks(6)  # the blank line is not answered
    assert [(a["ack"], a["ok"], a.get("error")) for a in acks] == [  # type: ignore[index]
        (None, False, "invalid"),
        ("bad-rss", False, "invalid"),
        (None, False, "too_large"),
        (None, False, "invalid"),
        ("v2", False, "invalid"),
        ("fine", True, None),
    ]
    assert "rss" in acks[1]["detail"] and "version" in acks[4]["detail"]  # type: ignore[index]
    assert konsens.stats.errors == {"invalid": 4, "too_large": 1}


def test_error_flood_is_cut_off_others_unaffected(mongo_server: MongoServer, mongo_db: str) -> None:
    cfg = konsens_config(mongo_server, mongo_db, flood_window=10, flood_errors=5)
    with KonsensInThread(cfg) as k:
        good = LineClient(k.port)
        bad = LineClient(k.port)
        bad.send(*([b"garbage\n"] * 50))
        acks = []
        while (a := bad.ack()) is not None:
            acks.append(a)
        assert len(acks) == 5 and all(a["error"] == "invalid" for a in acks)
        assert k.stats.cut_flood == 1
        # errors mixed with good lines stay under the threshold
        mixed = [as_line(wifi_doc(f"g{i}")) if i % 3 else b"junk\n" for i in range(30)]
        good.send(*mixed)
        assert sum(1 for a in good.acks(30) if a and a["ok"]) == 20
        assert good.exchange(wifi_doc("after")) == {"ack": "after", "ok": True}


def test_slowloris_is_cut_off_others_unaffected(mongo_server: MongoServer, mongo_db: str) -> None:
    cfg = konsens_config(mongo_server, mongo_db, line_timeout_s=0.5)
    with KonsensInThread(cfg) as k:
        slow = LineClient(k.port)
        other = LineClient(k.port)
        stop = threading.Event()

        def drip() -> None:  # one byte at a time, never a newline
            try:
                while not stop.is_set():
                    slow.send(b"{")
                    stop.wait(0.05)
            except OSError:
                pass

        t = threading.Thread(target=drip)
        t.start()
        try:
            for i in range(5):
                assert other.exchange(wifi_doc(f"o{i}")) == {"ack": f"o{i}", "ok": True}
            assert slow.closed_by_server()
        finally:
            stop.set()
            t.join()
        assert k.stats.cut_slow == 1
        # a connection that just idles between lines is not cut by the line timeout
        time.sleep(0.7)
        assert other.exchange(wifi_doc("o-late")) == {"ack": "o-late", "ok": True}


def test_a_steady_stream_split_mid_line_is_not_slowloris(
    mongo_server: MongoServer, mongo_db: str
) -> None:
    cfg = konsens_config(mongo_server, mongo_db, line_timeout_s=0.5)
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port)
        stream = b"".join(as_line(wifi_doc(f"s{i}", n=2)) for i in range(60))
        # 100-byte pieces, 5 ms apart: nearly every read ends mid-line, for over 0.5 s
        for i in range(0, len(stream), 100):
            c.send(stream[i : i + 100])
            time.sleep(0.005)
        assert [a["ack"] if a and a["ok"] else a for a in c.acks(60)] == [
            f"s{i}" for i in range(60)
        ]
        assert k.stats.cut_slow == 0


def test_connection_limit(mongo_server: MongoServer, mongo_db: str) -> None:
    with KonsensInThread(konsens_config(mongo_server, mongo_db, max_connections=2)) as k:
        a, b = LineClient(k.port), LineClient(k.port)
        assert a.exchange(wifi_doc("a")) == {"ack": "a", "ok": True}
        assert b.exchange(wifi_doc("b")) == {"ack": "b", "ok": True}
        c = LineClient(k.port)
        assert c.ack() == {"ack": None, "ok": False, "error": "busy",
                           "detail": "connection limit reached"}  # fmt: skip
        assert c.closed_by_server()
        a.close()
        wait_for(lambda: k.stats.active == 1, what="the closed connection to be counted")
        d = LineClient(k.port)
        assert d.exchange(wifi_doc("d")) == {"ack": "d", "ok": True}
        assert k.stats.refused_limit == 1


def test_half_open_and_vanishing_clients(
    konsens: KonsensInThread,
    mongo_server: MongoServer,
    mongo_db: str,
) -> None:
    # write side shut after a good line and half a line: the good line is answered, then EOF
    c = LineClient(konsens.port)
    c.send(as_line(wifi_doc("h1")), b'{"msg_id": "h2", "v"')
    c.sock.shutdown(socket.SHUT_WR)
    assert c.ack() == {"ack": "h1", "ok": True}
    assert c.ack() is None
    # clients that send and vanish without reading their acks
    for i in range(20):
        with socket.create_connection(("127.0.0.1", konsens.port)) as s:
            s.sendall(as_line(wifi_doc(f"gone{i}")) * 3)
    ok = LineClient(konsens.port)
    assert ok.exchange(wifi_doc("still-here")) == {"ack": "still-here", "ok": True}
    wait_for(lambda: len(docs(mongo_server, mongo_db)) == 22, what="the vanished clients' lines")


junk = st.one_of(
    st.binary(max_size=300),
    st.text(max_size=200).map(str.encode),
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
        lambda children: (
            st.lists(children, max_size=5)
            | st.dictionaries(
                st.sampled_from(
                    ["v", "msg_id", "node", "tech", "t", "pos", "readings", "mac", "rss", "x"]
                ),
                children,
                max_size=8,
            )
        ),
        max_leaves=30,
    ).map(lambda o: __import__("json").dumps(o).encode()),
    st.builds(lambda n: b"x" * n, st.integers(60_000, 70_000)),
)


def test_fuzz_never_crashes_and_a_good_client_is_served(
    konsens: KonsensInThread,
    mongo_server: MongoServer,
    mongo_db: str,
) -> None:
    good_acks: list[dict[str, Any] | None] = []
    stop = threading.Event()

    def good_client() -> None:
        c = LineClient(konsens.port)
        i = 0
        while not stop.is_set():
            good_acks.append(c.exchange(wifi_doc(f"good{i}")))
            i += 1

    t = threading.Thread(target=good_client)
    t.start()
    state: dict[str, LineClient] = {}

    @settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.lists(junk, min_size=1, max_size=8), st.booleans())
    def feed(lines: list[bytes], hang_up: bool) -> None:
        c = state.get("c") or LineClient(konsens.port)
        state["c"] = c
        payload = b"".join(x.replace(b"\n", b" ") + b"\n" for x in lines)
        a: dict[str, Any] | None = {}
        try:
            c.send(payload)
            for _ in [x for x in lines if x.replace(b"\n", b" ").strip()]:  # blank: no reply
                a = c.ack()
                if a is None:  # cut off (flood): a new connection for the next example
                    break
                assert a["ok"] is False or a["ack"]
        except OSError:
            a = None
        if a is None or hang_up:
            c.close()
            state.pop("c")

    try:
        feed()
    finally:
        stop.set()
        t.join()
    assert good_acks and all(a is not None and a["ok"] for a in good_acks)
    assert len(docs(mongo_server, mongo_db)) >= len(good_acks)
    assert LineClient(konsens.port).exchange(wifi_doc("last")) == {"ack": "last", "ok": True}


# --------------------------------------------------------------------------- auth and TLS


def test_token_auth(mongo_server: MongoServer, mongo_db: str) -> None:
    cfg = konsens_config(mongo_server, mongo_db, tokens={"n1": "s3cret", "n2": "other"})
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port)
        for d in (wifi_doc("a"), wifi_doc("b", token="wrong"), wifi_doc("c", token="other"),
                  wifi_doc("d", node="n3", token="s3cret")):  # fmt: skip
            a = c.exchange(d)
            assert a is not None and (a["ok"], a["error"]) == (False, "unauthorized"), d
        assert c.exchange(wifi_doc("e", token="s3cret")) == {"ack": "e", "ok": True}
        (doc,) = docs(mongo_server, mongo_db)
        assert doc["msg_id"] == "e" and "token" not in doc


def test_tls(mongo_server: MongoServer, mongo_db: str, tmp_path: Path) -> None:
    cert, key = make_cert(tmp_path)
    cfg = konsens_config(mongo_server, mongo_db, tls_cert=str(cert), tls_key=str(key))
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port, client_context(cert))
        assert c.exchange(wifi_doc("tls-1")) == {"ack": "tls-1", "ok": True}
        plain = LineClient(k.port, timeout_s=5)
        plain.send(as_line(wifi_doc("plain")))
        assert plain.closed_by_server()  # a TLS server does not speak plain JSON
        assert [d["msg_id"] for d in docs(mongo_server, mongo_db)] == ["tls-1"]


# --------------------------------------------------------------------------- MongoDB outage


def test_mongodb_down_then_back_recovers_by_itself(own_mongo_server: MongoServer) -> None:
    cfg = konsens_config(own_mongo_server, "rfkon", db_timeout_s=0.5, db_retry_s=0.1,
                         max_pending=50)  # fmt: skip
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port)
        assert c.exchange(wifi_doc("before")) == {"ack": "before", "ok": True}
        own_mongo_server.stop()
        seen = set()
        i = 0
        while "db_unavailable" not in seen:  # the first write after the stop finds it down
            a = c.exchange(wifi_doc(f"down{i}"))
            assert a is not None
            seen.add("ok" if a["ok"] else a["error"])
            i += 1
        assert k.stats.db_outages == 1
        own_mongo_server.start()
        wait_for(lambda: (c.exchange(wifi_doc("after")) or {}).get("ok") is True,
                 what="KONSENS to find MongoDB again")  # fmt: skip
        assert k.stats.db_outages == 1
    stored = {d["msg_id"] for d in docs(own_mongo_server, "rfkon")}
    assert {"before", "after"} <= stored


def test_mongodb_down_at_start(own_mongo_server: MongoServer) -> None:
    own_mongo_server.stop()
    cfg = konsens_config(own_mongo_server, "rfkon", db_timeout_s=0.3, db_retry_s=0.1)
    k = KonsensInThread(cfg).start(wait_db_s=None)
    try:
        c = LineClient(k.port)
        a = c.exchange(wifi_doc("early"))
        assert a is not None and a["error"] == "db_unavailable"
        own_mongo_server.start()
        wait_for(lambda: (c.exchange(wifi_doc("later")) or {}).get("ok") is True,
                 what="KONSENS to find MongoDB")  # fmt: skip
    finally:
        k.stop()


def test_busy_when_the_pending_batch_is_full(mongo_server: MongoServer, mongo_db: str) -> None:
    cfg = konsens_config(mongo_server, mongo_db, max_pending=1, writers=1)
    with KonsensInThread(cfg) as k:
        c = LineClient(k.port)
        ids = [f"p{i}" for i in range(3)]
        c.send(b"".join(as_line(wifi_doc(i, n=1)) for i in ids))  # one segment: one read
        acks = c.acks(3)
        assert [a["ack"] for a in acks] == ids  # type: ignore[index]
        assert [a["ok"] or a["error"] for a in acks] == [True, "busy", "busy"]  # type: ignore[index]
        assert [d["msg_id"] for d in docs(mongo_server, mongo_db)] == ["p0"]
        assert c.exchange(wifi_doc("p1")) == {"ack": "p1", "ok": True}  # a resend later works


# --------------------------------------------------------------------------- CLI and config


def test_konsens_serve_cli(mongo_server: MongoServer, mongo_db: str, tmp_path: Path) -> None:
    conf = tmp_path / "konsens.toml"
    conf.write_text('[konsens]\nlisten = "127.0.0.1:9"\nmax_connections = 8\n')
    notify = NotifySocket(tmp_path / "notify.sock")  # systemd's, bound by the test
    env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), WATCHDOG_USEC="400000")
    proc = subprocess.Popen(
        [*KONSENS,
         "serve", "--config", str(conf), "--listen", "127.0.0.1:0", "--mongo", mongo_server.uri,
         "--db", mongo_db],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("konsens: listening on 127.0.0.1:"), first
        port = int(first.rsplit(":", 1)[1])
        wait_for(lambda: "READY=1" in notify.fields(), what="READY=1")
        assert f"STATUS=listening on port {port}" in notify.fields()
        c = LineClient(port)
        assert c.exchange(wifi_doc("cli-1")) == {"ack": "cli-1", "ok": True}
        c.close()
        wait_for(lambda: "WATCHDOG=1" in notify.fields(), what="WATCHDOG=1")
        wait_for(
            lambda: any(f.startswith("STATUS=conns ") and "stored 1" in f for f in notify.fields()),
            what="STATUS with the stored count",
        )
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        notify.close()
    assert proc.returncode == 0, err
    assert notify.fields()[-1] == "STOPPING=1"
    assert "KONSENS stopped" in err
    assert [d["msg_id"] for d in docs(mongo_server, mongo_db)] == ["cli-1"]


def test_konsens_cli_config_errors_name_the_key(tmp_path: Path) -> None:
    conf = tmp_path / "k.toml"
    conf.write_text("[konsens]\nmax_conections = 3\n")
    r = subprocess.run(
        [*KONSENS,
         "serve", "--config", str(conf)],
        capture_output=True, text=True, timeout=60, env={**os.environ},
    )  # fmt: skip
    assert r.returncode == 2 and "konsens.max_conections: unknown key" in r.stderr


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[konsens]\nlisten = 7447\n", "konsens.listen: 7447 is not a string"),
        ('[konsens]\nlisten = "nohost"\n', "konsens.listen: expected HOST:PORT"),
        ("[konsens]\nmax_connections = 0\n", "konsens.max_connections: must be >= 1"),
        ("[konsens]\nline_timeout_s = -1\n", "konsens.line_timeout_s: must be > 0"),
        ('[konsens]\ntls_cert = "c.pem"\n', "give both or neither"),
        ("[konsens.tokens]\nn1 = 5\n", "konsens.tokens.n1: must be a non-empty string"),
        ("[other]\n", "[other]: unknown section; allowed: konsens"),
        ("[konsens\n", "not valid TOML"),
    ],
)
def test_config_errors(text: str, words: str) -> None:
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace(".", r"\.")):
        parse_konsens_config(text)


def test_config_defaults_file_and_flags() -> None:
    assert parse_konsens_config().listen == "127.0.0.1:7447"
    assert parse_konsens_config().mongo == "mongodb://127.0.0.1:27017"
    assert parse_konsens_config().db == "rfkon" and not parse_konsens_config().tokens
    cfg = parse_konsens_config(
        '[konsens]\ndb = "maps"\nlisten = "0.0.0.0:7000"\n[konsens.tokens]\nn1 = "t"\n',
        {"listen": "127.0.0.1:7001", "mongo": None},
    )
    assert (cfg.db, cfg.listen, dict(cfg.tokens)) == ("maps", "127.0.0.1:7001", {"n1": "t"})
    assert cfg.mongo == "mongodb://127.0.0.1:27017"


def test_ingest_benchmark_runs_small() -> None:
    root = Path(__file__).resolve().parent.parent
    r = subprocess.run(
        [sys.executable, str(root / "bench" / "konsens_ingest.py"), "--agents", "2",
         "--messages", "20", "--json"],
        capture_output=True, text=True, timeout=120, env={**os.environ, "MONGODB_URI": ""},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = __import__("json").loads(r.stdout)
    assert out["agents"] == 2 and out["messages_per_s"] > 0 and out["ceiling_readings_per_s"] > 0
    assert out["readings_per_s"] == pytest.approx(out["messages_per_s"] * 30, rel=1e-3)
    assert out["ratio_to_ceiling"] > 0
