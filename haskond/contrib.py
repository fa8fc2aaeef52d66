"""Contributions: the robot's own scans to KONSENS, tagged with its pose (``[konsens]``).

[IO] a room of the daemon (``docs/daemon.md``, "Contributions"), as HASKON does in the
paper. The core loop hands each scan record to :meth:`Contributions.offer`: a policy
check (``konsens.send``, ``konsens.min_interval_s``) and an append to a bounded hand-off,
never a wait (a full hand-off drops its oldest record, counted). A writer thread turns
records into KONSENS messages (:func:`contribution_message`, pure) and puts them into the
durable :class:`~haskond.outbox.Outbox` (its fsync is not the loop's); the sender thread
(:class:`~haskond.konsensclient.KonsensSender`, SensDug's too) sends them and handles the
acks. A KONSENS outage loses nothing (the outbox keeps the lines until their ``ok`` ack,
bounded by ``konsens.outbox_max_bytes``, oldest dropped and counted), and a slow or
silent KONSENS only delays the sender thread.
"""

from __future__ import annotations

import logging
import math
import random
import threading
import uuid
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from haskond.config import Config, parse_host_port
from haskond.core import PoseRecord
from haskond.konsensclient import KonsensSender, SenderSettings, SenderStats, client_ssl
from haskond.konsenswire import NodeMessage, Position, ProtocolError, message_from_scan, to_line
from haskond.mqtt import read_secret
from haskond.outbox import Outbox, OutboxError
from haskond.pose import Pose

__all__ = ["OUTBOX_FILE", "ContribStats", "Contributions", "contribution_message", "position_of"]

log = logging.getLogger(__name__)

OUTBOX_FILE = "contrib-outbox.sqlite3"
"""In the state directory: the lines not yet acknowledged by KONSENS."""
HANDOFF_SIZE = 256
"""Scan records waiting for the writer thread (minutes of scans); beyond, the oldest go."""
STOP_WAIT_S = 2.0
"""On stop: how long the sender may finish its exchange (the rest stays queued)."""
MAX_COV_M2 = 1e12  # KONSENS's bound on pos.cov entries (docs/konsens-protocol.md)


@dataclass(slots=True)
class ContribStats(SenderStats):
    """Counters of :class:`Contributions`: the sender's (:class:`SenderStats`) and these."""

    offered: int = 0  # scan records the core loop handed over
    skipped_unconverged: int = 0  # not sent: konsens.send = "converged", pose not converged
    skipped_interval: int = 0  # not sent: within konsens.min_interval_s of the last one
    handoff_dropped: int = 0  # oldest records dropped: the writer thread fell behind
    put: int = 0  # messages put into the outbox
    not_queued: int = 0  # messages the outbox could not take (disk full, SQLite failure)
    unsendable: int = 0  # records that make no valid message (no readings, non-finite pose)


def position_of(pose: Pose, floor: int, map_id: str) -> Position | None:
    """The KONSENS ``pos`` of an estimate: x, y and the x–y block of its covariance
    ``(var_x, cov_xy, var_y)`` in m², made positive semidefinite against round-off
    (variances >= 0, |cov_xy| <= sqrt(var_x var_y)). None when it is not finite."""
    c = pose.cov
    vx, cxy, vy = float(c[0, 0]), float(c[0, 1]), float(c[1, 1])
    values = (pose.x, pose.y, vx, cxy, vy)
    if not all(math.isfinite(v) for v in values):
        return None
    vx, vy = min(max(vx, 0.0), MAX_COV_M2), min(max(vy, 0.0), MAX_COV_M2)
    bound = math.sqrt(vx * vy)
    cxy = min(max(cxy, -bound), bound)
    return Position(float(pose.x), float(pose.y), floor, map_id, (vx, cxy, vy))


def contribution_message(
    rec: PoseRecord,
    *,
    node: str,
    msg_id: str,
    wall_minus_mono_s: float,
    floor: int,
    map_id: str,
    token: str | None,
) -> NodeMessage | None:
    """The KONSENS message of one scan record: its fresh readings, ``t`` the Unix time
    of the measurement (``rec.t_meas_s`` + ``wall_minus_mono_s``), ``pos`` the estimate
    at that time with its covariance (:func:`position_of`). None when the record is no
    scan's or the estimate is not finite. Pure."""
    if rec.scan is None or rec.meas_pose is None or rec.t_meas_s is None:
        return None
    pos = position_of(rec.meas_pose, floor, map_id)
    if pos is None:
        return None
    msg, _ = message_from_scan(
        rec.scan, node, msg_id, pos, token, t_s=rec.t_meas_s + wall_minus_mono_s
    )
    return msg if msg.readings else None


class Contributions:
    """The contribution room for ``cfg`` (``cfg.konsens.enabled``): the outbox in
    ``cfg.state.dir``, the writer and sender threads. ``wall_minus_mono_s`` converts the
    records' monotonic times to Unix seconds. Raises ConfigError (a token file that cannot
    be read, a bad address) or OutboxError (the outbox cannot be opened)."""

    def __init__(
        self, cfg: Config, wall_minus_mono_s: float, *, rng: random.Random | None = None
    ) -> None:
        k = cfg.konsens
        self.cfg = cfg
        self.node = cfg.robot.id
        self.map_id = cfg.map.map_id or "default"
        self.floor = cfg.map.floor if cfg.map.floor is not None else 0
        self.wall_minus_mono_s = wall_minus_mono_s
        self.token = (
            read_secret(k.token_file, "konsens.token_file") if k.token_file else k.token
        ) or None
        host, port = parse_host_port(k.address, "konsens.address")
        self.stats = ContribStats()
        self.outbox = Outbox(Path(cfg.state.dir) / OUTBOX_FILE, k.outbox_max_bytes)
        self.stop_event = threading.Event()
        settings = SenderSettings(
            host,
            port,
            ssl_context=client_ssl(k.ca_file or None) if k.tls else None,
            server_name=k.server_name,
            window=k.window,
            connect_timeout_s=k.connect_timeout_s,
            ack_timeout_s=k.ack_timeout_s,
            backoff_s=k.backoff_s,
            backoff_max_s=k.backoff_max_s,
        )
        self.sender = KonsensSender(
            self.outbox, settings, stats=self.stats, stop_event=self.stop_event, rng=rng,
            name="haskond-contrib-send",
        )  # fmt: skip
        self._handoff: deque[PoseRecord] = deque(maxlen=HANDOFF_SIZE)
        self._wake = threading.Event()
        self._writer: threading.Thread | None = None
        self._run_id = uuid.uuid4().hex[:12]  # msg_ids unique across restarts
        self._seq = 0
        self._last_sent_t: float | None = None

    # -- the loop's side (never blocks) -------------------------------------------------------

    def offer(self, rec: PoseRecord) -> None:
        """A record of the core loop: queued for sending when it is a scan's and the policy
        takes it. Appends to the hand-off only; a full one drops its oldest (counted)."""
        if rec.scan is None or rec.t_meas_s is None:
            return
        st = self.stats
        st.offered += 1
        k = self.cfg.konsens
        if k.send == "converged" and not rec.pose.converged:
            st.skipped_unconverged += 1
            return
        last = self._last_sent_t
        if k.min_interval_s > 0 and last is not None and rec.t_meas_s - last < k.min_interval_s:
            st.skipped_interval += 1
            return
        self._last_sent_t = rec.t_meas_s
        if len(self._handoff) == HANDOFF_SIZE:
            st.handoff_dropped += 1
        self._handoff.append(rec)
        self._wake.set()

    def snapshot(self) -> dict[str, Any]:
        """The ``konsens`` object of the status message (``docs/daemon.md``)."""
        box = self.outbox
        return {
            "state": "ok" if self.sender.connected else "down",
            "send": self.cfg.konsens.send,
            "queued": len(box),
            "dropped": box.stats.dropped_total,
            "disk_full": box.disk_full,
            **asdict(self.stats),
        }

    # -- threads -----------------------------------------------------------------------------

    def start(self) -> None:
        """Start the writer and the sender threads."""
        self.sender.start()
        if self._writer is None:
            self._writer = threading.Thread(
                target=self._write_loop, name="haskond-contrib-write", daemon=True
            )
            self._writer.start()
        if len(self.outbox):
            log.info("contributions: %d messages still queued for KONSENS", len(self.outbox))

    def stop(self) -> None:
        """Put what the hand-off holds into the outbox, then stop both threads; lines not
        yet acknowledged stay in the outbox for the next run."""
        self.stop_event.set()
        self._wake.set()
        if self._writer is not None:
            self._writer.join(STOP_WAIT_S)
        if not self.sender.join(STOP_WAIT_S):
            log.info("contributions: stopping without the acks still awaited; they stay queued")

    def _write_loop(self) -> None:
        try:
            while True:
                stopping = self.stop_event.is_set()
                self._drain_handoff()
                if stopping:
                    return
                self._wake.wait(1.0)
                self._wake.clear()
        finally:
            self.outbox.close()  # this thread's SQLite connection

    def _drain_handoff(self) -> None:
        while self._handoff:
            try:
                rec = self._handoff.popleft()
            except IndexError:
                return
            self._put(rec)

    def _put(self, rec: PoseRecord) -> None:
        st = self.stats
        self._seq += 1
        msg_id = f"{self.node}-{self._run_id}-{self._seq}"
        msg = contribution_message(
            rec,
            node=self.node,
            msg_id=msg_id,
            wall_minus_mono_s=self.wall_minus_mono_s,
            floor=self.floor,
            map_id=self.map_id,
            token=self.token,
        )
        if msg is None:
            st.unsendable += 1
            return
        try:
            line = to_line(msg)
            queued = self.outbox.put(msg_id, line)
        except ProtocolError as err:
            st.unsendable += 1
            log.warning("contribution not queued: %s", err)
            return
        except OutboxError as err:
            st.outbox_errors += 1
            log.error("contribution not queued: %s", err)
            queued = False
        if not queued:
            st.not_queued += 1
            return
        st.put += 1
        self.sender.wake()
