"""SensDug's durable outbox: :mod:`haskond.outbox` (one implementation for SensDug and
haskond's contributions), re-exported under its old name."""

from __future__ import annotations

from haskond.outbox import RESERVE_BYTES, Outbox, OutboxEntry, OutboxError, OutboxStats

__all__ = ["RESERVE_BYTES", "Outbox", "OutboxEntry", "OutboxError", "OutboxStats"]
