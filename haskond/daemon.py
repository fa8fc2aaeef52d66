"""``haskond run``: the live daemon. Threads and a queue around the pure core.

[IO] Threads (``docs/daemon.md``):

* the DSK reader (:class:`~haskond.serialio.SerialReader`) puts ``DskBytes`` on the queue;
* the scanner thread runs ``iw`` (:meth:`~haskond.scanner.Scanner.capture`) every
  ``wifi.scan_interval_s`` and puts the raw ``IwText`` on the queue;
* paho's network thread hands ``initialpose`` messages to the queue;
* a map loader thread per reload (SIGHUP, retry) loads the map off the loop;
* the core loop (the caller's thread, :meth:`Daemon.run`) takes items in order, records the
  events (``--record``), feeds them to :class:`~haskond.core.Localizer`, publishes poses,
  keeps the retained status, persists the pose, reloads on SIGHUP and pings the watchdog.

The queue is bounded: a full queue drops the newest item and counts it. Signal handlers only
set flags; the loop wakes at least every :data:`TICK_S`.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import datetime
import logging
import math
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import FrameType
from typing import IO, Any

from haskond import __version__
from haskond.config import Config, changed_keys, parse_config
from haskond.configspec import redact_uri
from haskond.core import Localizer, PoseRecord
from haskond.errors import ConfigError, HaskondError, RadioMapError, ScanError, SessionLogError
from haskond.events import DskBytes, Event, MapSwap, PoseReset
from haskond.messages import (
    Health,
    InitialPose,
    Localization,
    MessageError,
    SavedPose,
    decode_saved,
    dumps,
    encode_saved,
    parse_initial_pose,
    particles_message,
    pose_message,
    restart_belief,
    status_offline,
    status_online,
)
from haskond.mqtt import MqttLink, Topics, Will, read_secret
from haskond.odometry import RobotGeometry
from haskond.pose import Pose
from haskond.radiomap import RadioMap
from haskond.serialio import SerialReader
from haskond.service import Notifier
from haskond.sessionlog import RUN_WRITER, SessionWriter
from haskond.wifi import ScanNotPermitted, raise_for_run

log = logging.getLogger(__name__)

QUEUE_SIZE = 4096
"""Items (DSK chunks, scans, initial poses); at 50 Hz frames that is over a minute."""
TICK_S = 0.1
SERIAL_COALESCE_S = 0.04
"""The serial reader gathers bytes for this long after the first one (two DSK frames at 50
Hz): half as many events for the core, each stamped when its last byte was read."""
"""The loop's housekeeping period (status, persistence, watchdog, reload)."""
STATE_FILE = "pose.json"
STATUS_LINE_S = 1.0


# --------------------------------------------------------------------------- map source


def load_map(cfg: Config) -> RadioMap:
    """The configured radio map: ``map.file`` (JSON) or KONSENS' MongoDB (lazy import)."""
    m = cfg.map
    if m.file:
        return RadioMap.load(m.file)
    from haskond.mapstore import load_radio_map  # type: ignore[import-not-found]

    radio_map: RadioMap = load_radio_map(
        m.mongo_uri, m.mongo_db, floor=m.floor, map_id=m.map_id or None, min_samples=m.min_samples
    )
    return radio_map


def map_source(cfg: Config) -> str:
    """The configured map source for logs: the file, or the MongoDB URI without password."""
    if cfg.map.file:
        return cfg.map.file
    return f"{redact_uri(cfg.map.mongo_uri)} {cfg.map.mongo_db}"


def limit_arenas(n: int = 2) -> bool:
    """Cap glibc's malloc arenas (``M_ARENA_MAX``) before threads start: each thread that
    allocates would otherwise get its own arena and the RSS creeps up. False where
    unavailable."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-8, n))  # M_ARENA_MAX
    except (OSError, AttributeError):
        return False


def release_memory() -> bool:
    """Give freed heap back to the OS (glibc ``malloc_trim``); False where unavailable.

    Building the measurement model allocates and frees tens of MB of temporaries; glibc
    keeps that heap mapped, so without a trim the daemon's RSS stays ~25 MB above what it
    uses (measured with bench/live_load.py). Called after start-up and after a map swap.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.malloc_trim(0))
    except (OSError, AttributeError):
        return False


# --------------------------------------------------------------------------- state file


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text``: temp file in the same directory, fsync, rename, fsync
    the directory. A crash leaves the old or the new file, never a torn one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def read_saved(path: Path) -> SavedPose | None:
    """The persisted pose, or None when absent or unreadable (logged)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as err:
        log.warning("cannot read the saved pose %s: %s", path, err)
        return None
    try:
        return decode_saved(text)
    except MessageError as err:
        log.warning("ignoring the saved pose %s: %s", path, err)
        return None


# --------------------------------------------------------------------------- recording


class RotatingRecorder:
    """Session log of the consumed events, rotated by size: ``FILE``, ``FILE.1`` ... ``FILE.keep``.

    Each file is a complete session log (its own header, the same ``meta`` plus ``part``).
    :meth:`write` returns the event as written (a timestamp may be raised to keep the log
    monotonic): the core consumes exactly that, so a replay gives the same poses.
    """

    def __init__(
        self,
        path: str | Path,
        geometry: RobotGeometry,
        meta: Mapping[str, Any],
        *,
        max_bytes: int,
        keep: int,
        created: Callable[[], str],
    ) -> None:
        self.path = Path(path)
        self.geometry = geometry
        self.meta = dict(meta)
        self.max_bytes = max_bytes
        self.keep = keep
        self._created = created
        self.part = 0
        self.rotations = 0
        self._f: IO[str] | None = None
        self._writer: SessionWriter | None = None
        self._open()

    def _open(self) -> None:
        self._f = open(self.path, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
        self._writer = SessionWriter(
            self._f, self.geometry, self._created(), {**self.meta, "part": self.part}
        )

    def write(self, event: Event) -> Event:
        """Append ``event``; rotate when the file has reached ``max_bytes``."""
        assert self._writer is not None and self._f is not None
        written = self._writer.write(event)
        if self._f.tell() >= self.max_bytes:
            self.rotate()
        return written

    def rotate(self) -> None:
        """Close the current file, shift the old ones up by one, start a new file."""
        self.close()
        for k in range(self.keep - 1, 0, -1):
            src = self.path.with_name(f"{self.path.name}.{k}")
            if src.exists():
                os.replace(src, self.path.with_name(f"{self.path.name}.{k + 1}"))
        os.replace(self.path, self.path.with_name(f"{self.path.name}.1"))
        self.part += 1
        self.rotations += 1
        self._open()

    def close(self) -> None:
        """Close the current file (idempotent)."""
        if self._f is not None:
            self._f.close()
        self._f = None
        self._writer = None


# --------------------------------------------------------------------------- daemon


@dataclass(frozen=True, slots=True)
class _InitialPoseMsg:
    payload: bytes


@dataclass(slots=True)
class DaemonStats:
    """Counters of the core loop (shown in the status message)."""

    events: int = 0
    queue_dropped: int = 0  # scans / initial poses lost to a full queue
    poses: int = 0  # records the core produced
    published: int = 0  # pose messages published
    rate_limited: int = 0  # records not published: within 1/pose_rate_hz of the last one
    odometry_poses: int = 0  # extrapolated poses published between filter poses
    offline_replaced: int = 0  # pose messages replaced while the broker was unreachable
    initialposes: int = 0
    initialposes_rejected: int = 0
    map_reloads: int = 0  # maps swapped in
    map_reload_failures: int = 0
    reload_requests: int = 0
    persisted: int = 0
    persist_failures: int = 0
    unrecorded_events: int = 0  # events the session log format could not hold
    scan_thread_errors: int = 0
    particles_published: int = 0
    watchdog_pings: int = 0


class _ScanThread:
    """Runs ``iw`` every interval; hands the raw ``IwText`` to ``put``. Knows its state."""

    def __init__(self, cfg: Config, put: Callable[[Event], bool], stats: DaemonStats) -> None:
        from haskond.scanner import Scanner  # lazy: only with an interface

        self._make = lambda mode: Scanner(
            cfg.wifi.iface, mode=mode, iw=cfg.wifi.iw, timeout_s=cfg.wifi.timeout_s
        )
        self.scanner = self._make(cfg.wifi.mode)
        self.interval_s = cfg.wifi.scan_interval_s
        self._put = put
        self._stats = stats
        self.state = "starting"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"scanner {cfg.wifi.iface}")
        self._thread.daemon = True

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float) -> None:
        self._stop.set()
        self._thread.join(timeout_s)

    def _set_state(self, state: str, detail: str) -> None:
        if state != self.state:
            if state == "ok" and self.state == "starting":
                log.info("WiFi scans on %s work", self.scanner.iface)
            elif state == "ok":
                log.warning("WiFi scans on %s work again", self.scanner.iface)
            else:
                log.warning("WiFi scan on %s failing (%s): %s", self.scanner.iface, state, detail)
        self.state = state

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                run = self.scanner.capture()
            except ScanError as err:
                self._set_state(type(err).__name__, str(err))
            except Exception as err:  # a bug in a thread must not go silent
                self._stats.scan_thread_errors += 1
                log.exception("scanner thread error")
                self._set_state("error", str(err))
            else:
                self._put(run)
                try:
                    raise_for_run(run)
                    self._set_state("ok", "")
                except ScanNotPermitted as err:
                    self._set_state("not_permitted", str(err))
                    if self.scanner.mode == "trigger":
                        log.warning(
                            "iw may not trigger scans on %s (needs CAP_NET_ADMIN); using "
                            "'scan dump' (cached results) from now on",
                            self.scanner.iface,
                        )
                        self.scanner = self._make("dump")
                except ScanError as err:
                    self._set_state(type(err).__name__, str(err))
            now = time.monotonic()
            next_t = max(next_t + self.interval_s, now)
            self._stop.wait(next_t - now)


@dataclass(frozen=True, slots=True)
class _MapResult:
    """A finished map load: the map, or the error that kept it out."""

    radio_map: RadioMap | None
    error: Exception | None


class _MapLoader:
    """Loads the radio map off the core loop: a MongoDB source may take its server-selection
    timeout (5 s) to fail, and the loop must keep localising meanwhile.

    One load at a time: :meth:`request` starts one (False while one runs); the loop collects
    the result with :meth:`take`. A load stuck in pymongo at shutdown is left to die with
    the process (daemon thread).
    """

    def __init__(self, load: Callable[[Config], RadioMap] = load_map) -> None:
        self._load = load
        self._lock = threading.Lock()
        self._busy = False
        self._result: _MapResult | None = None

    @property
    def busy(self) -> bool:
        """True while a load runs or its result waits to be taken."""
        with self._lock:
            return self._busy

    def request(self, cfg: Config) -> bool:
        """Start loading ``cfg``'s map in a new thread; False when a load is under way."""
        with self._lock:
            if self._busy:
                return False
            self._busy = True
        threading.Thread(target=self._run, args=(cfg,), name="map loader", daemon=True).start()
        return True

    def take(self) -> _MapResult | None:
        """The finished load's result (once), or None."""
        with self._lock:
            result, self._result = self._result, None
            if result is not None:
                self._busy = False
            return result

    def _run(self, cfg: Config) -> None:
        try:
            result = _MapResult(self._load(cfg), None)
        except (HaskondError, RadioMapError, OSError, ImportError) as err:
            result = _MapResult(None, err)
        except Exception as err:  # a bug here must not leave the loader busy forever
            log.exception("map loader error")
            result = _MapResult(None, err)
        with self._lock:
            self._result = result


class StateWriter:
    """Writes the persisted pose in its own thread (newest wins), then trims the heap.

    The core loop only hands over a :class:`SavedPose`: an fsync on a slow SD card must not
    delay the poses.
    """

    def __init__(self, stats: DaemonStats) -> None:
        self._stats = stats
        self._lock = threading.Lock()
        self._job: tuple[Path, SavedPose] | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def submit(self, state_dir: Path, saved: SavedPose, *, wait: bool = False) -> None:
        """Queue ``saved`` for ``state_dir`` (replacing an unwritten one); ``wait``: write now."""
        if wait:
            self._write(state_dir, saved)
            return
        with self._lock:
            self._job = (state_dir, saved)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="state-writer", daemon=True)
            self._thread.start()
        self._wake.set()

    def stop(self) -> None:
        """Stop the thread (an unwritten job is dropped: the caller writes the final one)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(0.5)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                job, self._job = self._job, None
            if job is not None and not self._stop.is_set():
                self._write(*job)
                release_memory()

    def _write(self, state_dir: Path, saved: SavedPose) -> None:
        try:
            state_dir.mkdir(parents=True, exist_ok=True)
            write_atomic(state_dir / STATE_FILE, encode_saved(saved))
        except OSError as err:
            self._stats.persist_failures += 1
            if self._stats.persist_failures == 1:
                log.warning("cannot persist the pose in %s: %s", state_dir, err)
            return
        self._stats.persisted += 1


class Daemon:
    """The live daemon for one :class:`~haskond.config.Config`.

    ``config_path``/``env``/``overrides``: how the config was made, so SIGHUP can re-read
    it. ``clock``/``wall_clock`` are monotonic and Unix seconds. :meth:`run` returns the
    exit status.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        config_path: str | None = None,
        env: Mapping[str, str] | None = None,
        overrides: Mapping[str, Any] | None = None,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.cfg = cfg
        self._config_path = config_path
        self._env = dict(env or {})
        self._overrides = dict(overrides or {})
        self.notifier = notifier or Notifier()
        self._clock = clock
        self._wall = wall_clock
        self.stats = DaemonStats()
        self.topics = Topics.of(cfg.robot.id)
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=QUEUE_SIZE)
        self._stop = threading.Event()
        self._reload = threading.Event()
        self.offset_s = 0.0  # wall minus monotonic, taken once
        self.localizer: Localizer | None = None
        self.map_hash = ""
        self.map_state = "ok"
        self.map_size = (0, 0)  # landmarks, APs of the map in use
        self._map_retry_at: float | None = None
        self._map_loader = _MapLoader()
        self._reload_pending = False  # a SIGHUP's load runs: READY=1 follows its result
        self._load_wanted = False  # a (re)load to start as soon as none is under way
        self.reader: SerialReader | None = None
        self.scan_thread: _ScanThread | None = None
        self.link: MqttLink | None = None
        self.recorder: RotatingRecorder | None = None
        self.started_from = "global"
        self._localization: Localization = "global"
        self._ever_converged = False
        self._last_odom_t: float | None = None
        self._last_scan_t: float | None = None
        self._last_pub_t = -math.inf  # any pose message
        self._last_filter_pub_t = -math.inf  # a filter pose (odometry ones fill in between)
        self._pending_pose: str | None = None
        self._last_converged: PoseRecord | None = None
        self._persisted: PoseRecord | None = None  # the record last handed to the writer
        self.state_writer = StateWriter(self.stats)
        self._next_persist = 0.0
        self._next_status = 0.0
        self._next_status_line = 0.0
        self._next_watchdog = 0.0
        self._next_particles = 0.0
        self._published_times: collections.deque[float] = collections.deque()
        self._incoming_map: tuple[str, RadioMap] | None = None  # (hash, map) while swapping
        self._seq = 0
        self._watchdog_s = self.notifier.watchdog_period_s()

    # -- control -----------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Stop the loop (signal-safe: sets a flag)."""
        self._stop.set()

    def request_reload(self) -> None:
        """Reload the map and the reloadable keys at the next tick (signal-safe)."""
        self._reload.set()

    def _install_signals(self) -> Callable[[], None]:
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def on_stop(signum: int, frame: FrameType | None) -> None:
            self._stop.set()

        def on_hup(signum: int, frame: FrameType | None) -> None:
            self._reload.set()

        old = {
            signal.SIGTERM: signal.signal(signal.SIGTERM, on_stop),
            signal.SIGINT: signal.signal(signal.SIGINT, on_stop),
            signal.SIGHUP: signal.signal(signal.SIGHUP, on_hup),
        }

        def restore() -> None:
            for sig, handler in old.items():
                signal.signal(sig, handler)

        return restore

    def _put(self, item: Any) -> bool:
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            self.stats.queue_dropped += 1
            if self.stats.queue_dropped == 1 or self.stats.queue_dropped % 1000 == 0:
                log.warning("event queue full: %d items dropped", self.stats.queue_dropped)
            return False
        return True

    def _on_mqtt_message(self, topic: str, payload: bytes) -> None:
        if topic == self.topics.initialpose:
            self._put(_InitialPoseMsg(payload))

    # -- start-up ----------------------------------------------------------------------------

    def _start(self) -> None:
        cfg = self.cfg
        limit_arenas()
        self.offset_s = self._wall() - self._clock()
        radio_map = load_map(cfg)  # errors end the start-up: nothing to localise against
        self.map_hash = radio_map.content_hash()
        self.map_size = (radio_map.n_landmarks, radio_map.n_aps)
        log.info(
            "radio map %s: %d landmarks, %d APs, hash %s",
            map_source(cfg),
            radio_map.n_landmarks,
            radio_map.n_aps,
            self.map_hash,
        )
        self.localizer = Localizer(
            radio_map,
            cfg.robot.geometry,
            n_particles=cfg.filter.particles,
            seed=cfg.filter.seed,
            filter_options=cfg.filter.filter_options(),
            max_scan_age_ms=cfg.wifi.max_scan_age_ms or None,
            publish=cfg.filter.publish,
            lag_compensation=cfg.filter.lag_compensation,
            skip_stale=cfg.filter.skip_stale,
            map_resolver=self._map_swapped_in,
        )
        restart = self._restart_belief()
        release_memory()
        if cfg.record.file:
            self.recorder = RotatingRecorder(
                cfg.record.file,
                cfg.robot.geometry,
                self._record_meta(),
                max_bytes=cfg.record.max_bytes,
                keep=cfg.record.keep,
                created=lambda: datetime.datetime.fromtimestamp(
                    self._wall(), datetime.UTC
                ).isoformat(timespec="seconds"),
            )
        if restart is not None:  # after the recorder: the restart is the log's first record
            self._apply_reset(restart)
        self._start_mqtt()
        self.reader = SerialReader(
            cfg.serial.port,
            queue=self.queue,
            baudrate=cfg.serial.baud,
            silence_timeout_s=cfg.serial.silence_timeout_s,
            coalesce_s=SERIAL_COALESCE_S,
        )
        self.reader.start()
        if cfg.wifi.iface:
            self.scan_thread = _ScanThread(cfg, self._put, self.stats)
            self.scan_thread.start()

    def _record_meta(self) -> dict[str, Any]:
        cfg = self.cfg
        return {
            "writer": f"{RUN_WRITER} {__version__}",
            "robot_id": cfg.robot.id,
            "clock": "monotonic",
            "wall_minus_monotonic_s": self.offset_s,
            "serial": cfg.serial.port,
            "iface": cfg.wifi.iface,
            "map_hash": self.map_hash,
            "particles": cfg.filter.particles,
            "seed": cfg.filter.seed,
            "filter_options": {k: v for k, v in cfg.filter.filter_options().items()},
            "publish": cfg.filter.publish,
            "lag_compensation": cfg.filter.lag_compensation,
            "skip_stale": cfg.filter.skip_stale,
            "max_scan_age_ms": cfg.wifi.max_scan_age_ms or None,
            "started_from": self.started_from,
        }

    def _restart_belief(self) -> PoseReset | None:
        """Where a restart starts: the saved pose as a reset to apply (None: global
        localisation); sets ``started_from``."""
        saved = read_saved(Path(self.cfg.state.dir) / STATE_FILE)
        initial, why = restart_belief(
            saved,
            robot=self.cfg.robot.id,
            map_hash=self.map_hash,
            now_wall_s=self._wall(),
            max_age_s=self.cfg.state.max_age_s,
        )
        if initial is None:
            log.info("starting with global localisation (%s)", why)
            self.started_from = f"global ({why})"
            return None
        self.started_from = f"saved pose ({why})"
        log.info(
            "starting around the saved pose (%.2f, %.2f, %.2f) (%s)",
            initial.x,
            initial.y,
            initial.theta,
            why,
        )
        t_s = self._reset_time()
        return PoseReset(t_s, initial.x, initial.y, initial.theta, initial.cov, "saved")

    def _start_mqtt(self) -> None:
        mq = self.cfg.mqtt
        password = read_secret(mq.password_file) if mq.password_file else None
        will = Will(
            self.topics.status,
            dumps(status_offline(robot=self.cfg.robot.id, reason="connection lost")),
        )
        self.link = MqttLink(
            mq.endpoint,
            client_id=mq.client_id or f"haskond-{self.cfg.robot.id}",
            keepalive_s=mq.keepalive_s,
            password=password,
            ca_file=mq.ca_file,
            cert_file=mq.cert_file,
            key_file=mq.key_file,
            tls_insecure=mq.tls_insecure,
            reconnect_min_s=mq.reconnect_min_s,
            reconnect_max_s=mq.reconnect_max_s,
            will=will,
            subscriptions=((self.topics.initialpose, 1),),
            on_message=self._on_mqtt_message,
        ).start()

    # -- the loop ---------------------------------------------------------------------------

    def run(self) -> int:
        """Start everything, loop until SIGTERM/SIGINT (or :meth:`request_stop`), stop.

        Returns 0 after a clean stop; raises HaskondError/OSError when start-up fails
        (the map cannot be loaded, the record file cannot be opened, bad TLS files).
        """
        restore = self._install_signals()
        try:
            try:
                self._start()
            except BaseException:
                self._shutdown(publish=False)
                raise
            self.notifier.ready(self._status_line())
            log.info(
                "haskond running: robot %s, serial %s, wifi %s, MQTT %s:%d",
                self.cfg.robot.id,
                self.cfg.serial.port,
                self.cfg.wifi.iface or "off",
                self.cfg.mqtt.endpoint.host,
                self.cfg.mqtt.endpoint.port,
            )
            self._loop()
            self.notifier.stopping()
            self._shutdown(publish=True)
        finally:
            restore()
        return 0

    def _loop(self) -> None:
        q = self.queue
        next_tick = 0.0
        while not self._stop.is_set():
            try:
                item = q.get(timeout=TICK_S)
            except queue.Empty:
                item = None
            if item is not None:
                self._consume(item)
            now = self._clock()
            if now >= next_tick:
                next_tick = now + TICK_S
                self._tick(now)

    def _consume(self, item: Any) -> None:
        loc = self.localizer
        assert loc is not None
        if isinstance(item, _InitialPoseMsg):
            self._apply_initial_pose(item.payload)
            return
        event: Event = self._log_event(item)
        self.stats.events += 1
        records = loc.handle(event)
        if isinstance(event, DskBytes):
            self._last_odom_t = event.t_s
        for rec in records:
            if rec.matched_aps > 0:
                self._last_scan_t = rec.t_s
            self._on_record(rec)
        if (
            not records
            and isinstance(event, DskBytes)
            and self.cfg.mqtt.odometry_poses
            and event.t_s - self._last_pub_t >= 1.0 / self.cfg.mqtt.pose_rate_hz
        ):
            # between filter poses: the last estimate moved on by the pending odometry
            pose = loc.pose_now()
            if pose is not None:
                self.stats.odometry_poses += 1
                self._publish_pose(pose, event.t_s, 0, "odometry")

    def _health(self, now: float) -> Health:
        loc = self.localizer
        assert loc is not None
        st = loc.stats
        dsk = st["dsk"]
        link_dropped = self.reader.stats.dropped_chunks if self.reader is not None else 0
        return Health(
            localization=self._localization,
            scan_age_s=None if self._last_scan_t is None else now - self._last_scan_t,
            odom_age_s=None if self._last_odom_t is None else now - self._last_odom_t,
            dropped_frames=int(dsk["frames_missed"]) + int(dsk["bad_checksum"]) + link_dropped,
            failed_scans=int(st["core"]["scan_failures"]),
        )

    def _on_record(self, rec: PoseRecord) -> None:
        self.stats.poses += 1
        pose = rec.pose
        if pose.converged:
            self._ever_converged = True
            self._localization = "converged"
            self._last_converged = rec
        else:
            self._localization = "lost" if self._ever_converged else "global"
        if rec.t_s - self._last_filter_pub_t < 1.0 / self.cfg.mqtt.pose_rate_hz:
            self.stats.rate_limited += 1
            return
        self._last_filter_pub_t = rec.t_s
        self._publish_pose(pose, rec.t_s, rec.matched_aps, "filter")

    def _publish_pose(self, pose: Pose, t_s: float, matched_aps: int, source: Any) -> None:
        self._last_pub_t = t_s
        self._seq += 1
        msg = pose_message(
            pose,
            robot=self.cfg.robot.id,
            stamp=t_s + self.offset_s,
            health=self._health(self._clock()),
            seq=self._seq,
            matched_aps=matched_aps,
            source=source,
        )
        payload = dumps(msg)
        link = self.link  # None while starting: the pose waits for the connection
        if link is not None and link.publish(self.topics.pose, payload, qos=self.cfg.mqtt.qos):
            self.stats.published += 1
            self._published_times.append(self._clock())
            self._pending_pose = None
        else:
            if self._pending_pose is not None:
                self.stats.offline_replaced += 1
            self._pending_pose = payload  # the newest pose wins

    def _apply_initial_pose(self, payload: bytes) -> None:
        loc = self.localizer
        assert loc is not None
        try:
            p: InitialPose = parse_initial_pose(payload, loc.map.bounds)
        except MessageError as err:
            self.stats.initialposes_rejected += 1
            log.warning("initial pose rejected: %s", err)
            return
        self.stats.initialposes += 1
        self._ever_converged = False
        self._localization = "global"
        log.warning("initial pose set: (%.2f, %.2f, %.2f)", p.x, p.y, p.theta)
        self._apply_reset(PoseReset(self._reset_time(), p.x, p.y, p.theta, p.cov, "initialpose"))

    def _reset_time(self) -> float:
        """The time a reset of the belief is taken to hold at: the latest odometry."""
        return self._last_odom_t if self._last_odom_t is not None else self._clock()

    def _log_event(self, event: Event) -> Event:
        """Write ``event`` to the session log when recording; returns it as written (its
        time raised if the log would go backwards). A write error stops the recording."""
        if self.recorder is not None:
            try:
                event = self.recorder.write(event)
            except OSError as err:
                log.error("recording stopped: %s", err)
                self.recorder.close()
                self.recorder = None
            except SessionLogError as err:  # an event the log format cannot hold: skipped
                self.stats.unrecorded_events += 1
                log.error("event not recorded: %s", err)
        return event

    def _apply_reset(self, event: PoseReset) -> None:
        """A new belief around a pose, logged as an event so a replay applies it too."""
        loc = self.localizer
        assert loc is not None
        self._rebase(loc.handle(self._log_event(event)))

    def _rebase(self, records: list[PoseRecord]) -> None:
        """After a reset of the filter: its estimate becomes the base of odometry poses
        (the old one must not be extrapolated) and is published at once."""
        self._last_filter_pub_t = -math.inf
        for rec in records:
            self._on_record(rec)

    # -- housekeeping -----------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        if self._watchdog_s is not None and now >= self._next_watchdog:
            self._next_watchdog = now + self._watchdog_s
            if self.notifier.watchdog():
                self.stats.watchdog_pings += 1
        if self._reload.is_set():
            self._reload.clear()
            self._do_reload()
        elif self._map_retry_at is not None and now >= self._map_retry_at:
            self._map_retry_at = None
            self._load_wanted = True
        result = self._map_loader.take()
        if result is not None:
            self._apply_map(result)
        if self._load_wanted and self._map_loader.request(self.cfg):
            self._load_wanted = False  # else one is under way: asked again at the next tick
        link = self.link
        assert link is not None
        if link.service() or (link.connected and now >= self._next_status):
            self._publish_status(now)
        if self._pending_pose is not None and link.connected:
            if link.publish(self.topics.pose, self._pending_pose, qos=self.cfg.mqtt.qos):
                self.stats.published += 1
                self._published_times.append(now)
            self._pending_pose = None
        if self.cfg.mqtt.particles and now >= self._next_particles and link.connected:
            self._next_particles = now + 1.0 / self.cfg.mqtt.particles_rate_hz
            self._publish_particles(now)
        if now >= self._next_persist:
            self._next_persist = now + self.cfg.state.persist_interval_s
            self._persist()
        if now >= self._next_status_line:
            self._next_status_line = now + STATUS_LINE_S
            self.notifier.status(self._status_line())

    def _inputs(self) -> dict[str, str]:
        serial_state = "ok" if self.reader is not None and self.reader.connected else "down"
        wifi = "off" if self.scan_thread is None else self.scan_thread.state
        return {
            "serial": serial_state,
            "wifi": wifi,
            "map": self.map_state,
            "mqtt": "ok" if self.link is not None and self.link.connected else "down",
        }

    def _pose_rate_hz(self, now: float) -> float:
        window_s = 10.0
        times = self._published_times
        while times and times[0] < now - window_s:
            times.popleft()
        return round(len(times) / window_s, 2)

    def _status_extra(self, now: float) -> dict[str, Any]:
        loc = self.localizer
        assert loc is not None
        link = self.reader.snapshot() if self.reader is not None else None
        mq = self.link.snapshot() if self.link is not None else None
        return {
            "version": __version__,
            "map_hash": self.map_hash,
            "map_landmarks": self.map_size[0],
            "map_aps": self.map_size[1],
            "n_particles": loc.filter.n,
            "ess": loc.filter.ess,
            "pose_rate_hz": self._pose_rate_hz(now),
            "started_from": self.started_from,
            "counters": {
                **asdict(self.stats),
                "serial_reconnects": link.reconnects if link else 0,
                "serial_disconnects": link.disconnects if link else 0,
                "mqtt_connects": mq.connects if mq else 0,
                "scan_errors": dict(loc.core_stats.scan_errors),
            },
        }

    def _publish_status(self, now: float) -> None:
        self._next_status = now + self.cfg.mqtt.status_interval_s
        msg = status_online(
            robot=self.cfg.robot.id,
            stamp=now + self.offset_s,
            health=self._health(now),
            inputs=self._inputs(),
            extra=self._status_extra(now),
        )
        assert self.link is not None
        self.link.publish(self.topics.status, dumps(msg), qos=1, retain=True)

    def _publish_particles(self, now: float) -> None:
        loc = self.localizer
        assert loc is not None and self.link is not None
        msg = particles_message(
            loc.filter.particles,
            loc.filter.weights,
            robot=self.cfg.robot.id,
            stamp=now + self.offset_s,
            max_count=self.cfg.mqtt.particles_max,
        )
        if self.link.publish(self.topics.particles, dumps(msg), qos=0):
            self.stats.particles_published += 1

    def _status_line(self) -> str:
        now = self._clock()
        h = self._health(now) if self.localizer is not None else None
        inputs = self._inputs()
        if h is None:
            return "starting"
        scan = "none" if h.scan_age_s is None else f"{h.scan_age_s:.1f} s ago"
        down = [k for k, v in inputs.items() if v not in ("ok", "off")]
        return (
            f"{h.localization}; {self._pose_rate_hz(now):.1f} poses/s; scan {scan}; "
            f"{h.dropped_frames} dropped frames; {h.failed_scans} failed scans"
            + (f"; down: {', '.join(down)}" if down else "")
        )

    def _persist(self, *, wait: bool = False) -> None:
        """Hand the last converged pose to the state writer (the fsync is not the loop's);
        ``wait``: write it in this thread (at shutdown)."""
        rec = self._last_converged
        if rec is None or rec is self._persisted:
            return
        saved = SavedPose(
            self.cfg.robot.id,
            self.map_hash,
            rec.t_s + self.offset_s,
            rec.pose.x,
            rec.pose.y,
            rec.pose.theta,
            tuple(float(v) for v in rec.pose.cov.reshape(-1)),
        )
        self._persisted = rec
        self.state_writer.submit(Path(self.cfg.state.dir), saved, wait=wait)

    # -- reload -----------------------------------------------------------------------------

    def _do_reload(self) -> None:
        self.stats.reload_requests += 1
        self.notifier.reloading()
        log.warning("SIGHUP: reloading")
        if self._config_path is not None:
            try:
                text = Path(self._config_path).read_text(encoding="utf-8")
                new = parse_config(text, self._env, self._overrides, name=self._config_path)
            except (OSError, ConfigError) as err:
                log.error("reload: config not applied: %s", err)
                new = self.cfg
            reload, restart = changed_keys(self.cfg, new)
            if restart:
                log.warning("reload: these keys need a restart: %s", ", ".join(restart))
            if reload:
                log.warning("reload: applying %s", ", ".join(reload))
            self.cfg = replace(
                self.cfg,
                map=new.map,
                mqtt=replace(
                    self.cfg.mqtt,
                    pose_rate_hz=new.mqtt.pose_rate_hz,
                    odometry_poses=new.mqtt.odometry_poses,
                    status_interval_s=new.mqtt.status_interval_s,
                    particles=new.mqtt.particles,
                    particles_rate_hz=new.mqtt.particles_rate_hz,
                    particles_max=new.mqtt.particles_max,
                ),
                state=replace(
                    self.cfg.state,
                    persist_interval_s=new.state.persist_interval_s,
                    max_age_s=new.state.max_age_s,
                ),
                log=new.log,
            )
            logging.getLogger("haskond").setLevel(new.log.level.upper())
        self._reload_pending = True
        self._map_retry_at = None
        self._load_wanted = True  # with the config just read, after any load under way

    def _apply_map(self, result: _MapResult) -> None:
        """Swap in a loaded map (the pose kept), or keep the old one and retry later."""
        loc = self.localizer
        assert loc is not None
        try:
            if result.radio_map is None:
                self._map_failed(result.error)
            else:
                self._map_loaded(loc, result.radio_map)
        finally:
            if self._reload_pending and not self._load_wanted:
                self._reload_pending = False
                self.notifier.ready(self._status_line())  # ends the RELOADING=1

    def _map_failed(self, err: Exception | None) -> None:
        self.stats.map_reload_failures += 1
        self._map_retry_at = self._clock() + self.cfg.map.reload_retry_s
        if self.map_state == "ok":
            log.error(
                "map reload from %s failed (keeping the current map, retrying every %g s): %s",
                map_source(self.cfg),
                self.cfg.map.reload_retry_s,
                err,
            )
        self.map_state = "reload_failed"

    def _map_loaded(self, loc: Localizer, radio_map: RadioMap) -> None:
        if self.map_state != "ok":
            log.warning("map reload works again")
        self.map_state = "ok"
        new_hash = radio_map.content_hash()
        if new_hash == self.map_hash:
            log.info("map unchanged (hash %s)", new_hash)
            return
        # through the core like a replayed swap: the logged event, resolved to this map
        self._incoming_map = (new_hash, radio_map)
        try:
            swap = MapSwap(self._reset_time(), new_hash, map_source(self.cfg))
            records = loc.handle(self._log_event(swap))
        finally:
            self._incoming_map = None
        self.map_size = (radio_map.n_landmarks, radio_map.n_aps)
        del radio_map
        release_memory()
        self.map_hash = new_hash
        self.stats.map_reloads += 1
        self._last_converged = None  # a pose on the old map must not be saved as on the new
        self._rebase(records)
        log.warning(
            "radio map reloaded: %d landmarks, %d APs, hash %s, pose kept",
            *self.map_size,
            new_hash,
        )

    def _map_swapped_in(self, swap: MapSwap) -> RadioMap | None:
        """The core's resolver: the map :meth:`_map_loaded` is swapping in, by its hash."""
        incoming = self._incoming_map
        return incoming[1] if incoming is not None and incoming[0] == swap.map_hash else None

    # -- shutdown ---------------------------------------------------------------------------

    def _shutdown(self, *, publish: bool) -> None:
        if self.reader is not None:
            self.reader.stop(timeout_s=0.5)
        if self.scan_thread is not None:
            self.scan_thread.stop(timeout_s=0.3)  # a running iw may outlive us; it is harmless
        if self.localizer is not None:
            self.state_writer.stop()
            self._persisted = None  # the writer may have dropped its last job: write it here
            self._persist(wait=True)
        if self.link is not None:
            final = None
            if publish:
                final = (
                    self.topics.status,
                    dumps(
                        status_offline(
                            robot=self.cfg.robot.id, reason="stopped", stamp=self._wall()
                        )
                    ),
                )
            self.link.stop(final, timeout_s=0.8)
        if self.recorder is not None:
            self.recorder.close()
        log.info(
            "haskond stopped: %d events, %d poses, %d published",
            self.stats.events,
            self.stats.poses,
            self.stats.published,
        )
