"""MQTT over paho-mqtt 2.x: the daemon's publisher link and the ``haskond listen`` consumer.

[IO] One :class:`MqttLink` per process: ``connect_async`` + ``loop_start`` (paho's network
thread reconnects by itself with ``reconnect_delay_set`` backoff, also when the broker is
down at start), a retained last will, TLS and username/password. paho callbacks only hand
off (set a flag, count, call ``on_message`` which must only enqueue); the owner's loop calls
:meth:`MqttLink.service` to (re)subscribe after each connect and to learn that the retained
status must be published again. Nothing queues without bound: :meth:`MqttLink.publish`
refuses while disconnected (the caller keeps only its newest message) and paho's own queue
of unacknowledged messages is capped.

Topics (``docs/mqtt.md``): ``rfkon/<robot>/pose``, ``/status`` (retained), ``/particles``,
``/initialpose`` (in).
"""

from __future__ import annotations

import logging
import ssl
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

# paho imports dnspython, when installed (pymongo brings it), only for ``connect_srv``,
# which haskond does not use: hidden during paho's import, that is about 3 MB of RSS and
# 30 ms of start-up less on the robot (bench/live_load.py). A later ``import dns`` (pymongo's
# mongodb+srv URIs) works as usual; if something imported it first, nothing is hidden.
_HIDE_DNS = "dns" not in sys.modules
if _HIDE_DNS:
    sys.modules["dns"] = None  # type: ignore[assignment]
try:
    import paho.mqtt.client as paho
finally:
    if _HIDE_DNS:
        del sys.modules["dns"]
from paho.mqtt.enums import CallbackAPIVersion  # noqa: E402

from haskond.config import MqttEndpoint, check_robot_id  # noqa: E402
from haskond.errors import ConfigError  # noqa: E402

log = logging.getLogger(__name__)

LOG_DOWN_AFTER_S = 2.0
"""A broker unreachable this long is logged (once per outage)."""
MAX_QUEUED = 64
"""paho's cap on QoS > 0 messages in flight or waiting (a slow broker cannot grow memory)."""
CALLBACK_ERROR_LOG_S = 60.0
"""A failing callback is logged with its traceback at most once in this period."""


@dataclass(frozen=True, slots=True)
class Inbound:
    """A message that arrived on a subscription. ``retained``: the broker sent it from its
    store because we (re)subscribed, not because someone published it just now."""

    topic: str
    payload: bytes
    retained: bool


@dataclass(frozen=True, slots=True)
class Topics:
    """The topics of one robot (``robot`` may be ``+`` for a listener of all robots)."""

    pose: str
    status: str
    particles: str
    initialpose: str

    @classmethod
    def of(cls, robot: str) -> Topics:
        """``rfkon/<robot>/...``; ConfigError for a robot id that is not one topic level."""
        base = f"rfkon/{check_robot_id(robot, 'robot', allow_all=True)}"
        return cls(f"{base}/pose", f"{base}/status", f"{base}/particles", f"{base}/initialpose")


@dataclass(slots=True)
class MqttStats:
    """Counters of a link (written by paho's thread and the owner; read a snapshot)."""

    connects: int = 0
    disconnects: int = 0
    refused: int = 0  # CONNACK failures (bad credentials, not authorised, ...)
    published: int = 0
    not_connected: int = 0  # publish() calls refused while disconnected
    publish_errors: int = 0  # paho refused (queue full, connection lost meanwhile)
    received: int = 0  # messages handed to on_message
    callback_errors: int = 0  # exceptions caught in a paho callback (never raised into paho)


def read_secret(path: str, key: str = "mqtt.password_file") -> str:
    """The first line of a secret file (a password or token; never logged). ConfigError
    naming ``key`` if unreadable."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{key}: cannot read {path}: {err.strerror}") from None
    return text.splitlines()[0] if text else ""


@dataclass(frozen=True, slots=True)
class Will:
    """A retained last will."""

    topic: str
    payload: str
    qos: int = 1


class MqttLink:
    """A paho client that connects in the background and keeps reconnecting.

    ``subscriptions``: topic filters (re)subscribed after every connect, their messages
    given to ``on_message(topic, payload)`` or ``on_inbound(Inbound)`` (which also says
    whether the message was retained) in paho's thread (hand off only). Nothing raises out
    of a paho callback: an exception is counted (``callback_errors``) and logged, at most
    once a minute. Call :meth:`start`, then :meth:`service` regularly from the owning loop.
    """

    def __init__(
        self,
        endpoint: MqttEndpoint,
        *,
        client_id: str,
        keepalive_s: int = 30,
        password: str | None = None,
        ca_file: str = "",
        cert_file: str = "",
        key_file: str = "",
        tls_insecure: bool = False,
        reconnect_min_s: float = 0.5,
        reconnect_max_s: float = 30.0,
        will: Will | None = None,
        subscriptions: tuple[tuple[str, int], ...] = (),
        on_message: Callable[[str, bytes], None] | None = None,
        on_inbound: Callable[[Inbound], None] | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.stats = MqttStats()
        self._subscriptions = subscriptions
        self._on_message_cb = on_message
        self._on_inbound_cb = on_inbound
        self._next_error_log = 0.0
        self._connected = threading.Event()
        self._lock = threading.Lock()
        self._generation = 0  # connects seen by paho's thread
        self._served = 0  # connects the owner has serviced
        self._refused_logged = False
        self._lost_logged = False
        self._down_since: float | None = None
        c = paho.Client(
            CallbackAPIVersion.VERSION2,
            client_id=client_id,
            protocol=paho.MQTTv311,
            clean_session=True,
        )
        c.enable_logger(logging.getLogger("haskond.mqtt.paho"))
        # paho logs every failed reconnect at ERROR; this module says it once instead
        logging.getLogger("haskond.mqtt.paho").setLevel(logging.CRITICAL)
        c.reconnect_delay_set(min_delay=reconnect_min_s, max_delay=reconnect_max_s)  # type: ignore[arg-type]
        c.max_queued_messages_set(MAX_QUEUED)
        c.max_inflight_messages_set(min(20, MAX_QUEUED))
        if endpoint.username:
            c.username_pw_set(endpoint.username, password)
        if endpoint.tls:
            try:
                c.tls_set(
                    ca_certs=ca_file or None,
                    certfile=cert_file or None,
                    keyfile=key_file or None,
                    cert_reqs=ssl.CERT_REQUIRED,
                )
            except (OSError, ssl.SSLError, ValueError) as err:
                raise ConfigError(f"mqtt: TLS setup failed: {err}") from None
            c.tls_insecure_set(tls_insecure)
        elif ca_file or cert_file:
            raise ConfigError("mqtt.ca_file / mqtt.cert_file need an mqtts:// URL")
        if will is not None:
            c.will_set(will.topic, will.payload, qos=will.qos, retain=True)
        c.on_connect = self._guarded(self._on_connect)
        c.on_disconnect = self._guarded(self._on_disconnect)
        c.on_message = self._guarded(self._on_message)
        self.client = c
        self._keepalive_s = keepalive_s
        self._started = False

    # -- paho's thread: hand off only -----------------------------------------------------

    def _guarded(self, callback: Callable[..., None]) -> Callable[..., None]:
        """``callback`` that never raises into paho (an exception there ends paho's network
        thread: no more reconnects, no more messages)."""

        def guarded(*args: object) -> None:
            try:
                callback(*args)
            except Exception:
                self.stats.callback_errors += 1
                now = time.monotonic()
                if now >= self._next_error_log:
                    self._next_error_log = now + CALLBACK_ERROR_LOG_S
                    log.exception(
                        "MQTT %s failed (%d so far; ignored)",
                        callback.__name__.lstrip("_"),
                        self.stats.callback_errors,
                    )

        return guarded

    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:  # type: ignore[no-untyped-def]
        if reason_code.is_failure:
            self.stats.refused += 1
            if not self._refused_logged:
                self._refused_logged = True
                log.warning(
                    "MQTT broker %s:%d refused the connection: %s",
                    self.endpoint.host,
                    self.endpoint.port,
                    reason_code,
                )
            return
        with self._lock:
            self._generation += 1
        self.stats.connects += 1
        self._refused_logged = False
        self._connected.set()

    def _on_disconnect(self, client, userdata, flags, reason_code, properties) -> None:  # type: ignore[no-untyped-def]
        was = self._connected.is_set()
        self._connected.clear()
        if was:
            self.stats.disconnects += 1

    def _on_message(self, client, userdata, message) -> None:  # type: ignore[no-untyped-def]
        self.stats.received += 1
        payload = bytes(message.payload)
        if self._on_message_cb is not None:
            self._on_message_cb(message.topic, payload)
        if self._on_inbound_cb is not None:
            self._on_inbound_cb(Inbound(message.topic, payload, bool(message.retain)))

    # -- owner ------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """Whether the broker connection is up right now."""
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until connected (or ``timeout_s``); for tools and tests."""
        return self._connected.wait(timeout_s)

    def snapshot(self) -> MqttStats:
        """A copy of the counters."""
        return replace(self.stats)

    def start(self) -> MqttLink:
        """Connect in the background (returns at once; a down broker is retried)."""
        ep = self.endpoint
        log.info(
            "MQTT: connecting to %s://%s:%d%s",
            "mqtts" if ep.tls else "mqtt",
            ep.host,
            ep.port,
            f" as {ep.username}" if ep.username else "",
        )
        try:
            self.client.connect_async(ep.host, ep.port, keepalive=self._keepalive_s)
        except (OSError, ValueError) as err:  # bad host text; the loop retries DNS itself
            log.warning("MQTT connect to %s:%d failed: %s", ep.host, ep.port, err)
        self.client.loop_start()
        self._started = True
        return self

    def service(self) -> bool:
        """Owner's loop: after a (re)connect, subscribe again and return True once (the
        owner then publishes its retained status); also logs a lost connection once."""
        with self._lock:
            new = self._generation != self._served
            self._served = self._generation
        if not self.connected:
            now = time.monotonic()
            if self._down_since is None:
                self._down_since = now
            if not self._lost_logged and now - self._down_since >= LOG_DOWN_AFTER_S:
                self._lost_logged = True
                log.warning(
                    "MQTT broker %s:%d %s; reconnecting with backoff",
                    self.endpoint.host,
                    self.endpoint.port,
                    "connection lost" if self.stats.disconnects else "not reachable (yet)",
                )
            return False
        self._down_since = None
        if new:
            if self._lost_logged:
                log.warning("MQTT connection to %s:%d back", self.endpoint.host, self.endpoint.port)
            self._lost_logged = False
            for topic, qos in self._subscriptions:
                self.client.subscribe(topic, qos)
        return new

    def publish(self, topic: str, payload: str, qos: int = 0, retain: bool = False) -> bool:
        """Publish if connected; False (counted) otherwise. Never blocks."""
        if not self.connected:
            self.stats.not_connected += 1
            return False
        info = self.client.publish(topic, payload, qos=qos, retain=retain)
        if info.rc != paho.MQTT_ERR_SUCCESS:
            self.stats.publish_errors += 1
            return False
        self.stats.published += 1
        return True

    def stop(self, final: tuple[str, str] | None = None, timeout_s: float = 1.0) -> bool:
        """Publish ``final`` = ``(topic, payload)`` retained at QoS 1 (waiting up to
        ``timeout_s`` for the broker's ack), disconnect, stop the network thread.
        Returns whether ``final`` was acknowledged."""
        acked = False
        if final is not None and self.connected:
            info = self.client.publish(final[0], final[1], qos=1, retain=True)
            try:
                info.wait_for_publish(timeout_s)
                acked = info.is_published()
            except (RuntimeError, ValueError) as err:
                log.debug("final publish failed: %s", err)
        if self._started:
            self.client.disconnect()
            self.client.loop_stop()
        self._connected.clear()
        return acked
