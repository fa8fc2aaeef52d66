"""``haskond run``: the live daemon. It wires its parts and runs the core loop.

[IO] The parts (``docs/daemon.md``), each in its own module:

* :class:`~haskond.inputs.Inputs`: the DSK reader and the scanner threads, feeding the queue;
* :class:`~haskond.publisher.Publisher`: poses at their rate, the retained status, particles
  over MQTT, and the hand-off of ``initialpose`` messages from paho's thread to the queue;
* :class:`~haskond.statestore.StateWriter`: the persisted pose in the state directory;
* :class:`~haskond.mapsource.MapLoader`: map loads (SIGHUP, retry) off the loop;
* :mod:`haskond.health`: the counters, the localisation state, the health fields;
* :class:`~haskond.recorder.RotatingRecorder`: the session log of the consumed events;
* :class:`~haskond.contrib.Contributions` (``[konsens]``): the robot's scans, tagged with
  its pose, to KONSENS through the durable outbox (the loop only hands records over).

The core loop (the caller's thread, :meth:`Daemon.run`) takes items in order, records the
events (``--record``), feeds them to :class:`~haskond.core.Localizer`, publishes poses, and
every :data:`TICK_S` does its housekeeping (status, persistence, watchdog, reload). The
queue is bounded: a full queue drops the newest item and counts it. Signal handlers only
set flags.
"""

from __future__ import annotations

import datetime
import hashlib
import logging
import queue
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import FrameType
from typing import Any

from haskond import __version__
from haskond.config import Config, changed_keys, parse_config
from haskond.contrib import Contributions
from haskond.core import Localizer, PoseRecord
from haskond.errors import ConfigError, SessionLogError
from haskond.events import DskBytes, Event, MapSwap, PoseReset
from haskond.health import DaemonStats, LocalizationState, LogLimiter, health, status_line
from haskond.inputs import Inputs
from haskond.mapsource import MapResult, MapSource, load_map, map_source
from haskond.messages import (
    Health,
    InitialPose,
    MessageError,
    SavedPose,
    parse_initial_pose,
    restart_belief,
)
from haskond.mqtt import Inbound
from haskond.publisher import Publisher
from haskond.radiomap import RadioMap
from haskond.recorder import RotatingRecorder
from haskond.service import Notifier, limit_arenas, release_memory
from haskond.sessionlog import RUN_WRITER
from haskond.statestore import (
    STATE_FILE,
    StateWriter,
    read_applied_initialpose,
    read_saved,
    write_applied_initialpose,
    write_atomic,
)

__all__ = [
    "Daemon",
    "DaemonStats",
    "RotatingRecorder",
    "load_map",
    "read_saved",
    "write_atomic",
]

log = logging.getLogger(__name__)

QUEUE_SIZE = 4096
"""Items (DSK chunks, scans, initial poses); at 50 Hz frames that is over a minute."""
TICK_S = 0.1
"""The loop's housekeeping period (status, persistence, watchdog, reload)."""
STATUS_LINE_S = 1.0


REJECT_LOG_S = 10.0
"""Rejected inbound messages are logged at most once in this period (the rest counted)."""


@dataclass(frozen=True, slots=True)
class _InitialPoseMsg:
    payload: bytes
    retained: bool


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
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=QUEUE_SIZE)
        self._stop = threading.Event()
        self._reload = threading.Event()
        self.offset_s = 0.0  # wall minus monotonic, taken once
        self.localizer: Localizer | None = None
        self._saved_rss_offset: float | None = None  # read with the saved pose at the start
        self.maps = MapSource(Path(cfg.state.dir), clock=clock, wall_clock=wall_clock)
        self._reload_pending = False  # a SIGHUP's load runs: READY=1 follows its result
        self.inputs = Inputs(cfg, self.queue, self._put, self.stats)
        self.publisher = Publisher(
            cfg, stats=self.stats, clock=clock, offset_s=0.0, on_inbound=self._on_mqtt_message
        )
        self.recorder: RotatingRecorder | None = None
        self.contrib: Contributions | None = None
        self.started_from = "global"
        self.localization = LocalizationState()
        self._last_odom_t: float | None = None
        self._last_scan_t: float | None = None
        self._last_converged: PoseRecord | None = None
        self._persisted: PoseRecord | None = None  # the record last handed to the writer
        self.state_writer = StateWriter(self.stats)
        self._next_persist = 0.0
        self._next_status_line = 0.0
        self._next_watchdog = 0.0
        self._incoming_map: tuple[str, RadioMap] | None = None  # (hash, map) while swapping
        self._watchdog_s = self.notifier.watchdog_period_s()
        self._reject_log = LogLimiter(REJECT_LOG_S)
        self._applied_initialpose = read_applied_initialpose(Path(cfg.state.dir))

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

    def _on_mqtt_message(self, msg: Inbound) -> None:
        """paho's thread: hand the message to the loop (nothing else; never raises)."""
        if msg.topic == self.publisher.topics.initialpose:
            self._put(_InitialPoseMsg(msg.payload, msg.retained))

    # -- start-up ----------------------------------------------------------------------------

    def _start(self) -> None:
        cfg = self.cfg
        limit_arenas()
        self.offset_s = self._wall() - self._clock()
        self.publisher.offset_s = self.offset_s
        radio_map = self.maps.first(cfg)  # no map, no cache: the start ends (nothing to do)
        log.info(
            "radio map %s: %d landmarks, %d APs, hash %s",
            map_source(cfg),
            radio_map.n_landmarks,
            radio_map.n_aps,
            self.maps.map_hash,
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
        saved_offset = self._saved_rss_offset
        if saved_offset is not None and self.localizer.filter.options.rss_offset == "estimate":
            self.localizer.filter.set_rss_offset(saved_offset)  # the receiver's: kept
        if cfg.konsens.enabled:
            self.contrib = Contributions(cfg, self.offset_s)
            self.contrib.start()
        release_memory()
        if cfg.record.file:
            self.recorder = self._open_recorder()
        if restart is not None:  # after the recorder: the restart is the log's first record
            self._apply_reset(restart)
        self.publisher.start()
        self.inputs.start()

    def _open_recorder(self) -> RotatingRecorder:
        """The ``--record`` log; ConfigError naming ``record.file`` when it cannot be opened."""
        cfg = self.cfg
        try:
            return RotatingRecorder(
                cfg.record.file,
                cfg.robot.geometry,
                self._record_meta(),
                max_bytes=cfg.record.max_bytes,
                keep=cfg.record.keep,
                created=lambda: datetime.datetime.fromtimestamp(
                    self._wall(), datetime.UTC
                ).isoformat(timespec="seconds"),
            )
        except OSError as err:
            raise ConfigError(
                f"record.file: cannot write {cfg.record.file}: {err.strerror or err}"
            ) from None

    def _record_meta(self) -> dict[str, Any]:
        cfg = self.cfg
        return {
            "writer": f"{RUN_WRITER} {__version__}",
            "robot_id": cfg.robot.id,
            "clock": "monotonic",
            "wall_minus_monotonic_s": self.offset_s,
            "serial": cfg.serial.port,
            "iface": cfg.wifi.iface,
            "map_hash": self.maps.map_hash,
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
        # the receiver's offset does not depend on the map or the pose's age
        self._saved_rss_offset = None if saved is None else saved.rss_offset_db
        initial, why = restart_belief(
            saved,
            robot=self.cfg.robot.id,
            map_hash=self.maps.map_hash,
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
            self._apply_initial_pose(item)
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
        if not records and isinstance(event, DskBytes) and self.publisher.odometry_due(event.t_s):
            # between filter poses: the last estimate moved on by the pending odometry
            pose = loc.pose_now()
            if pose is not None:
                self.stats.odometry_poses += 1
                self.publisher.publish_pose(pose, event.t_s, 0, "odometry", self._health())

    def _health(self, now: float | None = None) -> Health:
        loc = self.localizer
        assert loc is not None
        return health(
            self.localization.localization,
            self._clock() if now is None else now,
            last_scan_t=self._last_scan_t,
            last_odom_t=self._last_odom_t,
            localizer_stats=loc.stats,
            link_dropped=self.inputs.dropped_chunks,
        )

    def _on_record(self, rec: PoseRecord) -> None:
        self.stats.poses += 1
        self.localization.on_pose(rec.pose.converged)
        if rec.pose.converged:
            self._last_converged = rec
        self.publisher.filter_pose(rec.pose, rec.t_s, rec.matched_aps, self._health)
        if self.contrib is not None:
            self.contrib.offer(rec)

    def _apply_initial_pose(self, msg: _InitialPoseMsg) -> None:
        """An ``initialpose`` message: applied, or a counted rejection with its reason in
        the log. Whatever the payload, nothing raises out of here (one message must never
        stop the robot)."""
        try:
            self._initial_pose(msg)
        except MessageError as err:
            self._reject_initial_pose(str(err))
        except Exception as err:  # a bug this payload found: rejected, the daemon goes on
            log.debug("initial pose failed", exc_info=True)
            self._reject_initial_pose(f"{type(err).__name__}: {err}")

    def _initial_pose(self, msg: _InitialPoseMsg) -> None:
        loc = self.localizer
        assert loc is not None
        p: InitialPose = parse_initial_pose(msg.payload, loc.map.bounds)
        sha = hashlib.sha256(msg.payload).hexdigest()
        if msg.retained and sha == self._applied_initialpose:
            # the broker's stored copy of a command already carried out: not again
            self.stats.initialposes_retained_skipped += 1
            log.info("retained initial pose %s… was applied before: ignored", sha[:12])
            return
        self.stats.initialposes += 1
        self.localization.reset()
        log.warning(
            "initial pose set: (%.2f, %.2f, %.2f)%s",
            p.x,
            p.y,
            p.theta,
            " (retained)" if msg.retained else "",
        )
        self._apply_reset(PoseReset(self._reset_time(), p.x, p.y, p.theta, p.cov, "initialpose"))
        self._applied_initialpose = sha
        write_applied_initialpose(Path(self.cfg.state.dir), sha, self._wall())

    def _reject_initial_pose(self, reason: str) -> None:
        self.stats.initialposes_rejected += 1
        left_out = self._reject_log.allow(self._clock())
        if left_out is not None:
            more = f" ({left_out} more rejected since the last report)" if left_out else ""
            log.warning("initial pose rejected: %s%s", reason, more)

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
        self.publisher.rebase()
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
        if self.maps.refresh(now, self.cfg.map.refresh_s):
            self.stats.map_refreshes += 1
        result = self.maps.take(now)
        if result is not None:
            self._apply_map(result)
        self.maps.start_wanted(self.cfg)
        pub = self.publisher
        if pub.status_due(now):
            pub.publish_status(now, self._health(now), self._inputs(), self._status_extra(now))
        pub.flush_pending(now)
        if pub.particles_due(now):
            loc = self.localizer
            assert loc is not None
            pub.publish_particles(now, loc.filter.particles, loc.filter.weights)
        if now >= self._next_persist:
            self._next_persist = now + self.cfg.state.persist_interval_s
            self._persist()
        if now >= self._next_status_line:
            self._next_status_line = now + STATUS_LINE_S
            self.notifier.status(self._status_line())

    def _inputs(self) -> dict[str, str]:
        return {
            **self.inputs.states(),
            "map": self.maps.state,
            "mqtt": "ok" if self.publisher.connected else "down",
        }

    def _status_extra(self, now: float) -> dict[str, Any]:
        loc = self.localizer
        assert loc is not None
        link = self.inputs.link_snapshot()
        mq = self.publisher.snapshot()
        return {
            "version": __version__,
            **self.maps.status(),
            "n_particles": loc.filter.n,
            "ess": loc.filter.ess,
            "rss_offset_db": loc.filter.rss_offset_db,
            "pose_rate_hz": self.publisher.rate.hz(now),
            "started_from": self.started_from,
            "konsens": None if self.contrib is None else self.contrib.snapshot(),
            "counters": {
                **asdict(self.stats),
                "serial_reconnects": link.reconnects if link else 0,
                "serial_disconnects": link.disconnects if link else 0,
                "mqtt_connects": mq.connects if mq else 0,
                "scan_errors": dict(loc.core_stats.scan_errors),
            },
        }

    def _status_line(self) -> str:
        now = self._clock()
        h = self._health(now) if self.localizer is not None else None
        return status_line(h, self._inputs(), self.publisher.rate.hz(now))

    def _saved_pose(self) -> SavedPose | None:
        """The last converged pose as persisted (None: none since the start or a swap)."""
        rec = self._last_converged
        if rec is None:
            return None
        return SavedPose(
            self.cfg.robot.id,
            self.maps.map_hash,
            rec.t_s + self.offset_s,
            rec.pose.x,
            rec.pose.y,
            rec.pose.theta,
            tuple(float(v) for v in rec.pose.cov.reshape(-1)),
            self._rss_offset_to_save(),
        )

    def _rss_offset_to_save(self) -> float | None:
        """The filter's receiver RSS offset (dB) to persist with the pose; None when the
        estimate is off (the state file then stays as before the offset existed)."""
        loc = self.localizer
        if loc is None or loc.filter.options.rss_offset != "estimate":
            return None
        return float(loc.filter.rss_offset_db)

    def _persist(self) -> None:
        """Hand the last converged pose, if new, to the state writer (the fsync is not the
        loop's)."""
        rec = self._last_converged
        saved = self._saved_pose()
        if saved is None or rec is self._persisted:
            return
        self._persisted = rec
        self.state_writer.submit(Path(self.cfg.state.dir), saved)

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
            self.publisher.cfg = self.cfg
            logging.getLogger("haskond").setLevel(new.log.level.upper())
        self._reload_pending = True
        self.maps.request_reload()  # with the config just read, after any load under way

    def _apply_map(self, result: MapResult) -> None:
        """Swap in a loaded map (the pose kept), or keep the old one and retry later."""
        loc = self.localizer
        assert loc is not None
        ok, detail = False, f"map reload from {map_source(self.cfg)} failed: {result.error}"
        try:
            if result.radio_map is None:
                self.stats.map_reload_failures += 1
                self.maps.failed(self.cfg, result.error)
            else:
                detail = self._map_loaded(loc, result.radio_map)
                ok = True
        except Exception as err:
            detail = f"map swap failed: {type(err).__name__}: {err}"
            raise
        finally:
            self.maps.answer(ok, detail)  # when the load was a SIGHUP's (reload.json)
            if self._reload_pending and not self.maps.load_wanted:
                self._reload_pending = False
                self.notifier.ready(self._status_line())  # ends the RELOADING=1

    def _map_loaded(self, loc: Localizer, radio_map: RadioMap) -> str:
        """Swap ``radio_map`` in (when its content changed); returns what happened."""
        new_hash = self.maps.loaded(self.cfg, radio_map)
        if new_hash is None:
            return f"map unchanged (hash {self.maps.map_hash})"
        # through the core like a replayed swap: the logged event, resolved to this map
        self._incoming_map = (new_hash, radio_map)
        try:
            swap = MapSwap(self._reset_time(), new_hash, map_source(self.cfg))
            records = loc.handle(self._log_event(swap))
        finally:
            self._incoming_map = None
        self.maps.swapped(new_hash, (radio_map.n_landmarks, radio_map.n_aps))
        del radio_map
        release_memory()
        self.stats.map_reloads += 1
        self._last_converged = None  # a pose on the old map must not be saved as on the new
        self._rebase(records)
        detail = (
            f"radio map reloaded: {self.maps.size[0]} landmarks, {self.maps.size[1]} APs, "
            f"hash {new_hash}, pose kept"
        )
        log.warning("%s", detail)
        return detail

    def _map_swapped_in(self, swap: MapSwap) -> RadioMap | None:
        """The core's resolver: the map :meth:`_map_loaded` is swapping in, by its hash."""
        incoming = self._incoming_map
        return incoming[1] if incoming is not None and incoming[0] == swap.map_hash else None

    # -- shutdown ---------------------------------------------------------------------------

    def _shutdown(self, *, publish: bool) -> None:
        self.inputs.stop()
        if self.localizer is not None:
            saved = self._saved_pose()  # again: the writer's last job may have failed
            final = None if saved is None else (Path(self.cfg.state.dir), saved)
            if not self.state_writer.close(final):
                log.warning("the pose is still being written (slow storage); not waiting")
        self.publisher.stop(self._wall() if publish else None)
        if self.contrib is not None:
            self.contrib.stop()
        if self.recorder is not None:
            self.recorder.close()
        log.info(
            "haskond stopped: %d events, %d poses, %d published",
            self.stats.events,
            self.stats.poses,
            self.stats.published,
        )
