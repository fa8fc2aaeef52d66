"""KONSENS under hostile clients: good traffic with and without 50 of them running.

Runs a real ``konsens serve`` (its own process, TLS on with a self-signed certificate made
by ``openssl``, unless ``--plain``; ``holdoff_s`` from ``--holdoff-s``, 1 s) against a
MongoDB server (``--mongo URI``, else an nx-27017 started for the run). Good clients are
agent threads as in bench/konsens_ingest.py: each sends K messages of 30 WiFi readings in
windows of 64 lines and reads one ack per line; measured are messages/s from the first
line to the last ack and the p99 of the per-message ack latency (a window's send to that
message's ack), and the CPU time the KONSENS process used meanwhile (from /proc).

The good run is done twice: alone, then while ``--hostile`` clients run (in a process of
their own, at ``--hostile-nice``, 0 by default), measured once the non-readers' one burst
each is over (a non-reader's sends made no progress for 3 s: KONSENS stopped reading it)
and ``--settle-s`` later. Four kinds take turns: *non-readers* (a 4 KiB receive buffer,
pipelining valid lines and never reading an ack), *slowloris* (one byte of a line every
0.5 s), *poisoners* (a window of lines with a lone surrogate ``"\\udc80"`` every 0.1 s,
resent forever), and *handshake-only* (connect and say nothing: no ClientHello under TLS,
no line in plain). Each reconnects at once when KONSENS closes it, and 0.2 s after a
connection refused at accept. Reported per kind: connections made in all, made while the
good clients were measured, and open when that began.

Addresses: the good clients connect from 127.0.0.1, hostile client i from 127.0.0.(2+i)
(Linux routes all of 127/8 to lo), as attackers in a building come from other hosts than
the sensor nodes: KONSENS' hold-off is per address. An attacker behind the same NAT as a
node would hold that node off too; the node's outbox keeps its scans and resends them
after the hold-off, so nothing is lost. On this machine the hostile process shares the
two cores with KONSENS, nx-27017 and the good clients (in the field it is another host).

After they leave, the connections the KONSENS process holds on its port (its slots,
counted from /proc) must come back to the count before; its RSS is reported before,
during, as the last of them closed, and after a last good run and ``--release-s`` (11 s:
KONSENS gives freed heap back every ``release_memory_s``, 10 s). Every client and every
wait is bounded (``--max-s``).

    python bench/konsens_hostile.py [--agents 4] [--messages 300] [--hostile 50] [--json]

Targets: good messages/s with hostile clients >= 0.8 of without; slots back to the
baseline after they leave; no RSS growth beyond noise.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `python bench/...` works
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import argparse
import contextlib
import json
import os
import socket
import ssl
import subprocess
import tempfile
import threading
import time
import uuid
from typing import Any

from bench.common import ROOT, emit, machine, parser
from bench.konsens_ingest import READINGS, make_messages
from sensdug.protocol import encode_line

KINDS = ("non-reader", "slowloris", "poisoner", "handshake-only")
WINDOW = 64
STUCK_S = 3.0  # a non-reader whose sends made no progress this long is stuck, s


def proc_conns(pid: int, port: int) -> int:
    """Connections process ``pid`` holds on its listening ``port`` (its slots: TCP
    sockets of the process, from /proc, with that local port, not listening)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    n = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError):
            for row in Path(table).read_text().splitlines()[1:]:
                f = row.split()
                listening = f[3] == "0A"
                if int(f[1].rsplit(":", 1)[1], 16) == port and f[9] in inodes and not listening:
                    n += 1
    return n


def proc_rss_mb(pid: int) -> float:
    """Resident memory of process ``pid``, MB."""
    for row in Path(f"/proc/{pid}/status").read_text().splitlines():
        if row.startswith("VmRSS:"):
            return int(row.split()[1]) / 1024
    return float("nan")


def proc_cpu_s(pid: int) -> float:
    """CPU time (user + system) process ``pid`` used so far, s (its threads included)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start_konsens(uri: str, db: str, conf: Path) -> tuple[subprocess.Popen[str], int]:
    cmd = [sys.executable, "-c", "from sensdug.cli import konsens_main as m; raise SystemExit(m())",
           "--log-level", "error", "serve", "--config", str(conf), "--listen", "127.0.0.1:0",
           "--mongo", uri, "--db", db]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout is not None
    first = proc.stdout.readline()
    if not first.startswith("konsens: listening on"):
        proc.kill()
        raise SystemExit(f"konsens did not start: {first!r}")
    return proc, int(first.rsplit(":", 1)[1])


class Link:
    """How clients reach KONSENS: plain TCP, or TLS trusting ``cert``."""

    def __init__(self, port: int, cert: Path | None) -> None:
        self.port = port
        self.ctx = ssl.create_default_context(cafile=str(cert)) if cert else None

    def raw(self, rcvbuf: int | None = None, source: str | None = None) -> socket.socket:
        s = socket.socket()
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        if source:
            s.bind((source, 0))
        s.settimeout(10)
        s.connect(("127.0.0.1", self.port))
        return s

    def open(self, rcvbuf: int | None = None, source: str | None = None) -> socket.socket:
        s = self.raw(rcvbuf, source)
        if self.ctx is not None:
            s = self.ctx.wrap_socket(s, server_hostname="localhost")
        return s


def good_agent(link: Link, lines: list[bytes], latencies: list[float], errors: list[str]) -> None:
    """Send ``lines`` in windows as sensdug does: a resend-later answer (busy,
    db_unavailable) is resent after 0.1 s on the same connection; latency is counted from
    a line's first send to its ``ok``."""
    with link.open() as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        f = s.makefile("rb")
        for i in range(0, len(lines), WINDOW):
            todo = lines[i : i + WINDOW]
            t = time.perf_counter()
            while todo:
                s.sendall(b"".join(todo))
                later = []
                for line in todo:
                    ack = f.readline()
                    if b'"ok":true' in ack:
                        latencies.append(time.perf_counter() - t)
                    elif b'"busy"' in ack or b'"db_unavailable"' in ack:
                        later.append(line)
                    else:
                        errors.append(ack.decode(errors="replace"))
                todo = later
                if todo:
                    time.sleep(0.1)


def good_run(link: Link, agents: int, k: int) -> dict[str, float]:
    t0 = time.time() - 60
    lines = [[encode_line(m) for m in make_messages(a, k, t0)] for a in range(agents)]  # new ids
    latencies: list[float] = []
    errors: list[str] = []
    threads = [threading.Thread(target=good_agent, args=(link, ls, latencies, errors))
               for ls in lines]  # fmt: skip
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    dt = time.perf_counter() - t
    if errors or len(latencies) != agents * k:
        raise SystemExit(f"good clients not served: {len(latencies)} acks; {errors[:3]}")
    latencies.sort()
    return {
        "messages_per_s": agents * k / dt,
        "ack_p99_ms": 1000 * latencies[int(0.99 * (len(latencies) - 1))],
    }


def hostile_source(i: int) -> str:
    """The loopback address hostile client ``i`` connects from: 127.0.0.2 on (its own
    host; Linux routes all of 127/8 to lo), the good clients' is 127.0.0.1."""
    return f"127.0.{(i + 2) // 256}.{(i + 2) % 256}"


class Tally:
    """Per kind: connections made (TCP connects, also those KONSENS refuses at accept)
    and open now (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.made = dict.fromkeys(KINDS, 0)
        self.open = dict.fromkeys(KINDS, 0)

    def add(self, name: str, made: int, open_: int) -> None:
        with self._lock:
            self.made[name] += made
            self.open[name] += open_

    def snapshot(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {"made": dict(self.made), "open": dict(self.open)}


def hostile(
    kind: int, link: Link, stop: threading.Event, tally: Tally, stuck: threading.Event,
    source: str | None = None,
) -> None:  # fmt: skip
    """One hostile client of ``KINDS[kind]`` from ``source`` until ``stop``, reconnecting
    when closed; a non-reader sets ``stuck`` once KONSENS stopped reading it (the others
    at once)."""
    name = KINDS[kind]
    node = f"evil{kind}"
    if name != "non-reader":
        stuck.set()
    valid = encode_line(make_messages(90 + kind, 1, time.time() - 60)[0])
    reading = {"mac": "aa:bb:cc:dd:ee:ff", "rss": -50, "freq": 2412, "ssid": "\udc80"}
    poison = json.dumps({"v": 1, "msg_id": "poison", "node": node, "tech": "wifi",
                         "t": time.time(), "readings": [reading]}).encode() + b"\n"  # fmt: skip
    while not stop.is_set():
        try:
            s = link.raw(source=source) if name == "handshake-only" else link.open(4096, source)
        except OSError:  # refused (at accept, before TLS: a reset or an EOF in the handshake)
            tally.add(name, 1, 0)
            stop.wait(0.2)
            continue
        tally.add(name, 1, 1)
        s.settimeout(0.5)
        try:
            if name == "non-reader":
                burst, progress = valid * 200, time.monotonic()
                # stuck: KONSENS read nothing more for STUCK_S (its buffers hold little:
                # it stopped reading this socket, not merely slow on a loaded machine)
                while time.monotonic() - progress < STUCK_S and not stop.is_set():
                    try:
                        s.send(burst)
                        progress = time.monotonic()
                    except TimeoutError:
                        pass
                stuck.set()
                stop.wait(3600)  # hold it, never reading, until the run ends
            elif name == "slowloris":
                while not stop.is_set():
                    s.sendall(b"{")
                    stop.wait(0.5)
            elif name == "poisoner":
                f = s.makefile("rb")
                while not stop.is_set():
                    s.sendall(poison * WINDOW)
                    for _ in range(WINDOW):
                        if not f.readline():
                            raise ConnectionError("cut off")
                    stop.wait(0.1)
            else:  # handshake-only: hold the connection until the server closes it
                held = 0
                while not stop.is_set():
                    try:
                        if s.recv(1) == b"":
                            break
                    except TimeoutError:
                        held += 1
                        continue
                if not held:  # closed at once (refused at accept): as a failed connect
                    stop.wait(0.2)
        except (OSError, ssl.SSLError):
            pass
        finally:
            s.close()
            tally.add(name, 0, -1)


def log(text: str) -> None:
    """Progress on stderr (stdout is the result)."""
    print(f"konsens_hostile: {text}", file=sys.stderr, flush=True)


def wait_until(cond: Any, max_s: float) -> bool:
    deadline = time.monotonic() + max_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return False


def attack_round(
    args: Any, link: Link, proc: subprocess.Popen[str], port: int, cert: Path | None, fds0: int
) -> dict[str, Any]:
    """One attack on the running KONSENS ``proc``: the hostile clients in a process of
    their own (in this one they would share the good clients' interpreter: GIL, TLS work),
    a good run while they run, then, after they left, another good run and
    ``--release-s``; what each figure of :func:`run` needs."""
    t_bad = time.perf_counter()
    nice = ["nice", "-n", str(args.hostile_nice)] if args.hostile_nice else []
    child = subprocess.Popen(
        [*nice, sys.executable, str(Path(__file__).resolve()), "--hostile-child",
         str(port), "--hostile", str(args.hostile), "--max-s", str(args.max_s),
         *(["--cert", str(cert)] if cert else [])],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert child.stdin is not None and child.stdout is not None
    try:
        # the non-readers' bursts (answered until back-pressure stops them) are over
        all_stuck = child.stdout.readline().strip() == "stuck"
        burst_s = time.perf_counter() - t_bad
        log(f"non-readers stuck: {all_stuck} after {burst_s:.1f} s")
        time.sleep(args.settle_s)  # and what they queued is written; the rest hold on
        fds_during = proc_conns(proc.pid, port)
        child.stdin.write("mark\n")
        child.stdin.flush()
        at_start = json.loads(child.stdout.readline() or "{}")
        cpu, cpu_bad = proc_cpu_s(proc.pid), proc_cpu_s(child.pid)
        try:
            under = good_run(link, args.agents, args.messages)
        finally:
            rss_during = proc_rss_mb(proc.pid)
            under["konsens_cpu_s"] = proc_cpu_s(proc.pid) - cpu
            under["hostile_cpu_s"] = proc_cpu_s(child.pid) - cpu_bad
            child.stdin.write("stop\n")
            child.stdin.flush()
        log(f"under attack: {under}")
        at_stop = json.loads(child.stdout.readline() or "{}")
        child.wait(args.max_s + 10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(30)
    back = wait_until(lambda: proc_conns(proc.pid, port) <= fds0, args.max_s)
    fds1, rss_gone = proc_conns(proc.pid, port), proc_rss_mb(proc.pid)
    again = good_run(link, args.agents, args.messages)
    time.sleep(args.release_s)  # KONSENS gives freed heap back (release_memory_s)
    rss1 = proc_rss_mb(proc.pid)
    return {
        "under": under, "again": again, "all_stuck": all_stuck, "burst_s": burst_s,
        "at_start": at_start, "at_stop": at_stop, "fds_during": fds_during, "back": back,
        "fds1": fds1, "rss_during": rss_during, "rss_gone": rss_gone, "rss_after": rss1,
    }  # fmt: skip


def run(args: Any, uri: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="konsens-hostile-") as tmp:
        conf = Path(tmp) / "konsens.toml"
        cert = None
        conf_text = f"[konsens]\nholdoff_s = {args.holdoff_s}\n"
        if not args.plain:
            from realparts_konsens import make_cert

            cert, key = make_cert(Path(tmp))
            conf_text += f'tls_cert = "{cert}"\ntls_key = "{key}"\n'
        conf.write_text(conf_text)
        db = f"bench_hostile_{uuid.uuid4().hex[:8]}"
        proc, port = start_konsens(uri, db, conf)
        link = Link(port, cert)
        try:
            good_run(link, args.agents, max(10, args.messages // 5))  # warm-up
            time.sleep(0.5)
            fds0, rss0 = proc_conns(proc.pid, port), proc_rss_mb(proc.pid)
            cpu = proc_cpu_s(proc.pid)
            alone = good_run(link, args.agents, args.messages)
            alone["konsens_cpu_s"] = proc_cpu_s(proc.pid) - cpu
            log(f"alone: {alone}")
            # what the same good traffic leaves behind, without an attack: the baseline of
            # "no memory growth after they leave" (rss_mb_after is measured the same way)
            time.sleep(args.release_s)
            rss_alone = proc_rss_mb(proc.pid)
            # more rounds: is what stays after an attack a plateau or a growth?
            rounds = [attack_round(args, link, proc, port, cert, fds0) for _ in range(args.rounds)]
        finally:
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(30)
            import pymongo

            with pymongo.MongoClient(uri) as c:
                c.drop_database(db)
    first = rounds[0]
    under, again, at_start, at_stop = (first[k] for k in ("under", "again", "at_start", "at_stop"))
    return {
        "agents": args.agents,
        "messages_per_agent": args.messages,
        "readings_per_message": READINGS,
        "hostile": args.hostile,
        "tls": not args.plain,
        "alone_messages_per_s": round(alone["messages_per_s"], 1),
        "alone_ack_p99_ms": round(alone["ack_p99_ms"], 1),
        "hostile_messages_per_s": round(under["messages_per_s"], 1),
        "hostile_ack_p99_ms": round(under["ack_p99_ms"], 1),
        "ratio": round(under["messages_per_s"] / alone["messages_per_s"], 3),
        # the same against the good run right after they left (seconds later, where
        # "alone" is a burst's length earlier: on a shared machine the load drifts)
        "ratio_to_after": round(under["messages_per_s"] / again["messages_per_s"], 3),
        "alone_konsens_cpu_s": round(alone["konsens_cpu_s"], 2),  # during the good run
        "hostile_konsens_cpu_s": round(under["konsens_cpu_s"], 2),
        "hostile_process_cpu_s": round(under["hostile_cpu_s"], 2),
        "after_messages_per_s": round(again["messages_per_s"], 1),
        "hostile_connections": at_stop["made"],  # from their start to the stop
        "hostile_connections_in_window": {  # while the good clients were measured
            k: at_stop["made"][k] - at_start["made"][k] for k in KINDS
        },
        "hostile_open_at_window_start": at_start["open"],
        "holdoff_s": args.holdoff_s,
        "hostile_nice": args.hostile_nice,
        "non_readers_stuck": first["all_stuck"],
        "non_reader_burst_s": round(first["burst_s"], 2),
        "settle_s": args.settle_s,
        "slots_before": fds0,
        "slots_during": first["fds_during"],
        "slots_after": first["fds1"],
        "slots_back_to_baseline": first["back"],
        "rss_mb_before": round(rss0, 1),
        "rss_mb_after_alone": round(rss_alone, 1),
        "rss_mb_during": round(first["rss_during"], 1),
        "rss_mb_when_gone": round(first["rss_gone"], 1),  # as the last of them closed
        "rss_mb_after": round(first["rss_after"], 1),  # then a good run and --release-s later
        "rss_mb_after_rounds": [
            round(r["rss_after"], 1) for r in rounds
        ],  # the same after each round
    }


def hostile_child(port: int, cert: str | None, n: int, max_s: float) -> None:
    """The hostile clients in this process, for ``run``: prints ``stuck`` (or ``not
    stuck`` after ``max_s``) once every non-reader is stuck, then runs them; at each line
    on stdin prints the :class:`Tally` as one JSON line, and after ``stop`` ends them."""
    link = Link(port, Path(cert) if cert else None)
    stop = threading.Event()
    tally = Tally()
    stuck = [threading.Event() for _ in range(n)]
    bad = [threading.Thread(target=hostile, daemon=True,
                            args=(i % len(KINDS), link, stop, tally, stuck[i], hostile_source(i)))
           for i in range(n)]  # fmt: skip
    for th in bad:
        th.start()
    ok = wait_until(lambda: all(e.is_set() for e in stuck), max_s)
    print("stuck" if ok else "not stuck", flush=True)
    while (line := sys.stdin.readline().strip()) != "stop":
        if not line:
            break
        print(json.dumps(tally.snapshot()), flush=True)
    at_stop = tally.snapshot()
    stop.set()
    deadline = time.monotonic() + max_s  # one bound for all of them
    for th in bad:
        th.join(max(0.0, deadline - time.monotonic()))
    print(json.dumps(at_stop), flush=True)


def main() -> None:
    if "--hostile-child" in sys.argv:
        c = argparse.ArgumentParser()
        c.add_argument("--hostile-child", type=int, required=True)
        c.add_argument("--hostile", type=int, required=True)
        c.add_argument("--max-s", type=float, required=True)
        c.add_argument("--cert")
        a = c.parse_args()
        hostile_child(a.hostile_child, a.cert, a.hostile, a.max_s)
        return
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=4, help="good clients")
    p.add_argument(
        "--messages",
        type=int,
        default=1500,
        help="messages per good client (1500: about 5 s a phase)",
    )
    p.add_argument("--hostile", type=int, default=50, help="hostile clients (4 kinds in turn)")
    p.add_argument("--settle-s", type=float, default=2.0,
                   help="after the non-readers are stuck, before measuring, s")  # fmt: skip
    p.add_argument("--max-s", type=float, default=60.0, help="bound of every wait, s")
    p.add_argument("--plain", action="store_true", help="plain TCP instead of TLS")
    p.add_argument("--holdoff-s", type=float, default=1.0,
                   help="KONSENS holdoff_s (0: off, the loopback default)")  # fmt: skip
    p.add_argument("--rounds", type=int, default=1,
                   help="attacks one after the other on the same KONSENS (default 1; the "
                   "figures are the first's, RSS is reported after each)")  # fmt: skip
    p.add_argument("--release-s", type=float, default=11.0,
                   help="after they left and a good run, before the last RSS, s")  # fmt: skip
    p.add_argument("--hostile-nice", type=int, default=0,
                   help="nice of the hostile clients' process (0: as the rest)")  # fmt: skip
    p.add_argument("--mongo", help="MongoDB URI (default: start nx-27017 for the run)")
    args = p.parse_args()
    if args.rounds < 1:
        p.error(f"--rounds must be >= 1, not {args.rounds}")
    from realparts_mongo import MongoServer

    server = MongoServer(args.mongo, use_env=False) if args.mongo else MongoServer(use_env=False)
    with server:
        r = run(args, server.uri)
    r["server"] = "nx-27017" if not args.mongo else "MONGODB"
    r["machine"] = machine()
    text = (
        f"{args.agents} good clients x {args.messages} messages "
        f"({'plain TCP' if args.plain else 'TLS'})"
        f"\nalone:            {r['alone_messages_per_s']:,.0f} messages/s, ack p99 "
        f"{r['alone_ack_p99_ms']:.1f} ms\nwith {args.hostile} hostile: "
        f"{r['hostile_messages_per_s']:,.0f} messages/s, ack p99 {r['hostile_ack_p99_ms']:.1f} ms"
        f"\nratio {r['ratio']:.3f} (target >= 0.8); after they left: "
        f"{r['after_messages_per_s']:,.0f} messages/s (ratio to it {r['ratio_to_after']:.3f})"
        f"\nKONSENS CPU during the good run alone / under attack: {r['alone_konsens_cpu_s']}"
        f" / {r['hostile_konsens_cpu_s']} s; hostile process {r['hostile_process_cpu_s']} s"
        f"\nhostile connections made: "
        f"{r['hostile_connections']}, of them in the measured window: "
        f"{r['hostile_connections_in_window']}; open at its start: "
        f"{r['hostile_open_at_window_start']}\n"
        f"holdoff_s {r['holdoff_s']}, hostile process nice {r['hostile_nice']}"
        f"\nconnections held before / during / after: "
        f"{r['slots_before']} / {r['slots_during']} / {r['slots_after']} (back to baseline: "
        f"{r['slots_back_to_baseline']})"
        f"\nRSS MB before / after the good run alone / during / as they left / after: "
        f"{r['rss_mb_before']} / {r['rss_mb_after_alone']} / {r['rss_mb_during']} / "
        f"{r['rss_mb_when_gone']} / {r['rss_mb_after']}"
    )
    emit(r, args.json, text)


if __name__ == "__main__":
    main()
