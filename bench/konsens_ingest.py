"""KONSENS ingest rate: M concurrent agents x K messages of 30 WiFi readings each.

Runs a real ``konsens serve`` (its own process) against a MongoDB server: ``--mongo URI``,
else an nx-27017 started for the run (tests/realparts_mongo.py). Each agent is a thread
with its own TCP connection that sends its pre-encoded lines in windows of ``--window``
and reads one ack per line, as sensdug does. Measured: from the first line to the last
ack, messages/s and readings/s that MongoDB acknowledged (and the stored count is
checked). The ceiling is pymongo's own ``insert_many`` (batches of ``--batch``, the same
documents as KONSENS stores, with KONSENS's journaled write concern ``j: true``) against
the same server in the same run; the unjournaled ceiling is reported beside it.

    python bench/konsens_ingest.py [--agents 8] [--messages 500] [--json]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `python bench/...` works
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import os
import socket
import subprocess
import threading
import time
import uuid
from typing import Any

from bench.common import ROOT, emit, machine, parser
from sensdug.protocol import NodeMessage, Reading, encode_line
from sensdug.store import COLLECTIONS, to_document

READINGS = 30


def make_messages(agent: int, k: int, t0: float) -> list[NodeMessage]:
    """``k`` messages of node ``s<agent>`` with :data:`READINGS` readings each."""
    out = []
    for j in range(k):
        readings = tuple(
            Reading(
                f"02:00:00:{agent:02x}:{r:02x}:{j % 256:02x}", -40.0 - (r + j) % 60, 2412, f"ap{r}"
            )
            for r in range(READINGS)
        )
        out.append(NodeMessage(f"s{agent}-{j}-{uuid.uuid4().hex[:8]}", f"s{agent}", "wifi",
                               t0 + j, readings))  # fmt: skip
    return out


def ceiling(uri: str, db: str, n: int, batch: int, journal: bool = True) -> float:
    """Documents per second of raw ``insert_many(ordered=False)`` of ``n`` documents
    (journaled, as KONSENS writes, unless ``journal`` is False)."""
    import pymongo

    docs = [to_document(m, time.time()) for m in make_messages(99, n, time.time() - 3600)]
    with pymongo.MongoClient(uri, journal=journal) as c:
        col = c[db][COLLECTIONS["wifi"]]
        col.insert_one({"_id": "warm-up"})
        t = time.perf_counter()
        for i in range(0, n, batch):
            col.insert_many(docs[i : i + batch], ordered=False)
        dt = time.perf_counter() - t
        c.drop_database(db)
    return n / dt


def run_agent(port: int, lines: list[bytes], window: int, errors: list[str]) -> None:
    with socket.create_connection(("127.0.0.1", port), 30) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        f = s.makefile("rb")
        i = 0
        while i < len(lines):
            chunk = lines[i : i + window]
            s.sendall(b"".join(chunk))
            for _ in chunk:
                ack = f.readline()
                if b'"ok":true' not in ack:
                    errors.append(ack.decode(errors="replace"))
            i += len(chunk)


def start_konsens(uri: str, db: str) -> tuple[subprocess.Popen[str], int]:
    cmd = [sys.executable, "-c", "from sensdug.cli import konsens_main as m; raise SystemExit(m())",
           "--log-level", "warning", "serve", "--listen", "127.0.0.1:0", "--mongo", uri,
           "--db", db]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout is not None
    first = proc.stdout.readline()
    if not first.startswith("konsens: listening on"):
        proc.kill()
        raise SystemExit(f"konsens did not start: {first!r}")
    return proc, int(first.rsplit(":", 1)[1])


def ingest(uri: str, db: str, agents: int, k: int, window: int) -> dict[str, Any]:
    import pymongo

    proc, port = start_konsens(uri, db)
    try:
        t0 = time.time() - 3600
        lines = [[encode_line(m) for m in make_messages(a, k, t0)] for a in range(agents)]
        errors: list[str] = []
        threads = [threading.Thread(target=run_agent, args=(port, ls, window, errors))
                   for ls in lines]  # fmt: skip
        t = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        dt = time.perf_counter() - t
    finally:
        proc.terminate()
        proc.wait(30)
    with pymongo.MongoClient(uri) as c:
        stored = c[db][COLLECTIONS["wifi"]].count_documents({})
        c.drop_database(db)
    if errors or stored != agents * k:
        raise SystemExit(f"not all stored: {stored} of {agents * k}; errors: {errors[:3]}")
    return {"seconds": dt, "messages": agents * k}


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=8)
    p.add_argument("--messages", type=int, default=500, help="messages per agent (K)")
    p.add_argument("--window", type=int, default=64, help="lines sent ahead of their acks")
    p.add_argument("--batch", type=int, default=1000, help="insert_many batch of the ceiling")
    p.add_argument("--mongo", help="MongoDB URI (default: start nx-27017 for the run)")
    args = p.parse_args()
    from realparts_mongo import MongoServer

    server = MongoServer(args.mongo, use_env=False) if args.mongo else MongoServer(use_env=False)
    with server:
        n = args.agents * args.messages
        ceil_docs = ceiling(server.uri, f"bench_ceiling_{uuid.uuid4().hex[:8]}", n, args.batch)
        loose = ceiling(server.uri, f"bench_ceiling_{uuid.uuid4().hex[:8]}", n, args.batch, False)
        r = ingest(server.uri, f"bench_ingest_{uuid.uuid4().hex[:8]}", args.agents,
                   args.messages, args.window)  # fmt: skip
    mps = r["messages"] / r["seconds"]
    result = {
        "agents": args.agents,
        "messages_per_agent": args.messages,
        "readings_per_message": READINGS,
        "messages_per_s": round(mps, 1),
        "readings_per_s": round(mps * READINGS, 1),
        "ceiling_readings_per_s": round(ceil_docs * READINGS, 1),
        "ratio_to_ceiling": round(mps / ceil_docs, 3),
        "ceiling_unjournaled_readings_per_s": round(loose * READINGS, 1),
        "server": "nx-27017" if not args.mongo else "MONGODB",
        "machine": machine(),
    }
    text = (
        f"{args.agents} agents x {args.messages} messages x {READINGS} readings via KONSENS: "
        f"{mps:,.0f} messages/s = {mps * READINGS:,.0f} readings/s stored\n"
        f"raw pymongo insert_many ceiling (batches of {args.batch}, j: true): {ceil_docs:,.0f} "
        f"docs/s = {ceil_docs * READINGS:,.0f} readings/s (unjournaled: {loose * READINGS:,.0f})"
        f"\nratio to ceiling: {mps / ceil_docs:.3f} (target >= 0.5)"
    )
    emit(result, args.json, text)


if __name__ == "__main__":
    main()
