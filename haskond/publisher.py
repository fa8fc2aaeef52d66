"""The daemon's MQTT side: poses at their rate, the retained status, particles, and the
hand-off of inbound messages (``docs/mqtt.md``).

[IO] One :class:`Publisher` per daemon owns the :class:`~haskond.mqtt.MqttLink`: it keeps
the newest unsent pose while the broker is away (never a queue), rate-limits filter poses by
measurement time, knows when the retained status is due (every ``mqtt.status_interval_s``
and after every (re)connect) and publishes ``offline`` at a clean stop.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from haskond.config import Config
from haskond.health import DaemonStats, PoseRate
from haskond.messages import (
    Health,
    dumps,
    particles_message,
    pose_message,
    status_offline,
    status_online,
)
from haskond.mqtt import Inbound, MqttLink, MqttStats, Topics, Will, read_secret
from haskond.pose import Pose

log = logging.getLogger(__name__)


class Publisher:
    """Poses, status and particles of one robot over one :class:`MqttLink`.

    ``offset_s``: wall minus monotonic seconds (``stamp`` = event time + offset).
    ``on_inbound(Inbound)``: inbound messages, called in paho's thread (hand off only;
    an exception is caught and counted by the link). :attr:`cfg` is replaced on reload
    (its ``mqtt`` rate keys apply at once).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        stats: DaemonStats,
        clock: Callable[[], float],
        offset_s: float,
        on_inbound: Callable[[Inbound], None],
    ) -> None:
        self.cfg = cfg
        self.topics = Topics.of(cfg.robot.id)
        self._stats = stats
        self._clock = clock
        self.offset_s = offset_s
        self._on_inbound = on_inbound
        self.link: MqttLink | None = None
        self.rate = PoseRate()
        self._seq = 0
        self._pending_pose: str | None = None
        self._last_pub_t = -math.inf  # any pose message, by measurement time
        self._last_filter_pub_t = -math.inf  # a filter pose (odometry ones fill in between)
        self._next_status = 0.0
        self._next_particles = 0.0

    def start(self) -> None:
        """Connect in the background (a down broker is retried; bad TLS files raise
        ConfigError), with the retained ``offline`` last will."""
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
            on_inbound=self._on_inbound,
        ).start()

    @property
    def connected(self) -> bool:
        """Whether the broker connection is up."""
        return self.link is not None and self.link.connected

    def snapshot(self) -> MqttStats | None:
        """The link's counters (None before the start)."""
        return self.link.snapshot() if self.link is not None else None

    # -- poses ------------------------------------------------------------------------------

    def filter_pose(
        self, pose: Pose, t_s: float, matched_aps: int, health: Callable[[], Health]
    ) -> bool:
        """Publish a filter pose unless within ``1 / mqtt.pose_rate_hz`` of the last one
        (measurement time); False (counted ``rate_limited``) when held back. ``health`` is
        asked only for a pose that goes out."""
        if t_s - self._last_filter_pub_t < 1.0 / self.cfg.mqtt.pose_rate_hz:
            self._stats.rate_limited += 1
            return False
        self._last_filter_pub_t = t_s
        self.publish_pose(pose, t_s, matched_aps, "filter", health())
        return True

    def odometry_due(self, t_s: float) -> bool:
        """Whether an odometry pose at ``t_s`` is wanted (on, and the rate allows one)."""
        return (
            self.cfg.mqtt.odometry_poses
            and t_s - self._last_pub_t >= 1.0 / self.cfg.mqtt.pose_rate_hz
        )

    def rebase(self) -> None:
        """After a reset of the filter: its next pose goes out whatever the rate."""
        self._last_filter_pub_t = -math.inf

    def publish_pose(
        self, pose: Pose, t_s: float, matched_aps: int, source: Any, health: Health
    ) -> None:
        """One pose message; while disconnected it waits (the newest pose wins)."""
        self._last_pub_t = t_s
        self._seq += 1
        msg = pose_message(
            pose,
            robot=self.cfg.robot.id,
            stamp=t_s + self.offset_s,
            health=health,
            seq=self._seq,
            matched_aps=matched_aps,
            source=source,
        )
        try:
            payload = dumps(msg)
        except ValueError as err:  # NaN/inf from the filter: a bug, but not a crash
            self._stats.unpublishable_poses += 1
            if self._stats.unpublishable_poses == 1:
                log.error("pose not publishable (dropped, counted from now on): %s", err)
            return
        link = self.link  # None while starting: the pose waits for the connection
        if link is not None and link.publish(self.topics.pose, payload, qos=self.cfg.mqtt.qos):
            self._stats.published += 1
            self.rate.add(self._clock())
            self._pending_pose = None
        else:
            if self._pending_pose is not None:
                self._stats.offline_replaced += 1
            self._pending_pose = payload  # the newest pose wins

    # -- housekeeping -----------------------------------------------------------------------

    def status_due(self, now: float) -> bool:
        """Services the link (resubscribe after a connect); True when the retained status
        is to be published: after each (re)connect and every ``mqtt.status_interval_s``."""
        link = self.link
        assert link is not None
        return link.service() or (link.connected and now >= self._next_status)

    def flush_pending(self, now: float) -> None:
        """Send the pose that waited for the connection, if it is up."""
        link = self.link
        if self._pending_pose is not None and link is not None and link.connected:
            if link.publish(self.topics.pose, self._pending_pose, qos=self.cfg.mqtt.qos):
                self._stats.published += 1
                self.rate.add(now)
            self._pending_pose = None

    def publish_status(
        self, now: float, health: Health, inputs: Mapping[str, str], extra: Mapping[str, Any]
    ) -> None:
        """The retained ``online`` status (QoS 1)."""
        self._next_status = now + self.cfg.mqtt.status_interval_s
        msg = status_online(
            robot=self.cfg.robot.id,
            stamp=now + self.offset_s,
            health=health,
            inputs=inputs,
            extra=extra,
        )
        assert self.link is not None
        self.link.publish(self.topics.status, dumps(msg), qos=1, retain=True)

    def particles_due(self, now: float) -> bool:
        """Whether a particle cloud is due (``mqtt.particles``, at its rate, connected)."""
        mq = self.cfg.mqtt
        if mq.particles and now >= self._next_particles and self.connected:
            self._next_particles = now + 1.0 / mq.particles_rate_hz
            return True
        return False

    def publish_particles(self, now: float, particles: np.ndarray, weights: np.ndarray) -> None:
        """A downsampled particle cloud (QoS 0)."""
        assert self.link is not None
        msg = particles_message(
            particles,
            weights,
            robot=self.cfg.robot.id,
            stamp=now + self.offset_s,
            max_count=self.cfg.mqtt.particles_max,
        )
        if self.link.publish(self.topics.particles, dumps(msg), qos=0):
            self._stats.particles_published += 1

    def stop(self, stamp_wall_s: float | None) -> None:
        """Disconnect; ``stamp_wall_s`` given: first the retained ``offline`` (``stopped``),
        waiting at most 0.8 s for the broker's ack."""
        if self.link is None:
            return
        final = None
        if stamp_wall_s is not None:
            final = (
                self.topics.status,
                dumps(
                    status_offline(robot=self.cfg.robot.id, reason="stopped", stamp=stamp_wall_s)
                ),
            )
        self.link.stop(final, timeout_s=0.8)
