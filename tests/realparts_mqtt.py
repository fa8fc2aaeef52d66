"""Real-part fixtures for MQTT tests: a Mosquitto per test and a collecting subscriber.

Import the fixtures into a test module (``from realparts_mqtt import mosquitto, Subscriber``).
The broker is the real ``mosquitto`` binary on a free loopback port (bench/livesim.py);
tests are skipped, with that reason, only when it is not installed.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.livesim import Mosquitto, mosquitto_path

DEADLINE_S = 20.0

needs_mosquitto = pytest.mark.skipif(
    mosquitto_path() is None, reason="mosquitto not installed (apt-get install mosquitto)"
)


@pytest.fixture
def mosquitto(tmp_path: Path) -> Iterator[Mosquitto]:
    """A running Mosquitto on 127.0.0.1:<free port>, stopped after the test."""
    if mosquitto_path() is None:
        pytest.skip("mosquitto not installed (apt-get install mosquitto)")
    broker = Mosquitto(tmp_path / "broker").start()
    try:
        yield broker
    finally:
        broker.stop()


def wait_for(pred: Callable[[], Any], what: str, timeout_s: float = DEADLINE_S) -> Any:
    """Poll ``pred`` until it returns something truthy and return that; fail naming ``what``
    after ``timeout_s`` (a safety net: tests wait on behaviour, not on time)."""
    end = time.monotonic() + timeout_s
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


class Subscriber:
    """A paho client that subscribes (again after every reconnect) and keeps every message.

    ``messages`` is a list of ``(arrival monotonic s, topic, payload bytes, retain)``.
    """

    def __init__(self, port: int, topics: list[str]) -> None:
        self.topics = topics
        self.messages: list[tuple[float, str, bytes, bool]] = []
        self.connects = 0
        self._lock = threading.Lock()
        c = paho.Client(CallbackAPIVersion.VERSION2, client_id="", protocol=paho.MQTTv311)
        c.reconnect_delay_set(0.1, 0.5)
        c.on_connect = self._on_connect
        c.on_message = self._on_message
        c.connect_async("127.0.0.1", port, keepalive=10)
        c.loop_start()
        self.client = c

    def _on_connect(self, client: Any, userdata: Any, flags: Any, rc: Any, props: Any) -> None:
        if not rc.is_failure:
            self.connects += 1
            for t in self.topics:
                client.subscribe(t, 1)

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        with self._lock:
            self.messages.append((time.monotonic(), msg.topic, bytes(msg.payload), msg.retain))

    def json_of(self, suffix: str) -> list[dict[str, Any]]:
        """Decoded payloads of the topics ending in ``suffix`` (in arrival order)."""
        with self._lock:
            return [json.loads(p) for _, t, p, _ in self.messages if t.endswith(suffix)]

    def wait_for(self, pred: Callable[[], Any], what: str, timeout_s: float = DEADLINE_S) -> Any:
        """:func:`wait_for` (a method for convenience)."""
        return wait_for(pred, what, timeout_s)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
