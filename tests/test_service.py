"""haskond.service: sd_notify through systemd-python to a real AF_UNIX datagram socket."""

from __future__ import annotations

import logging
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from haskond.service import Notifier, setup_logging

systemd = pytest.importorskip("systemd.daemon", reason="systemd-python not installed")


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield s, path
    s.close()


def recv(s: socket.socket) -> str:
    return s.recv(4096).decode()


def test_messages_reach_the_socket(
    notify_socket: tuple[socket.socket, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    s, path = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)  # systemd-python reads it at each call
    n = Notifier()
    assert n.enabled
    assert n.ready("converged; 0.5 poses/s")
    assert recv(s) == "READY=1\nSTATUS=converged; 0.5 poses/s"
    assert n.watchdog()
    assert recv(s) == "WATCHDOG=1"
    assert n.status("line one\nline two")
    assert recv(s) == "STATUS=line one line two"
    assert not n.status("line one line two")  # unchanged: not resent
    n.reloading()
    assert recv(s) == "RELOADING=1"
    n.extend_timeout(2.5)
    assert recv(s) == "EXTEND_TIMEOUT_USEC=2500000"
    n.stopping()
    assert recv(s) == "STOPPING=1"
    assert n.sent == 6


def test_no_socket_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    assert not n.ready() and not n.watchdog()
    assert n.sent == 0


def test_without_systemd_python_it_says_so_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    monkeypatch.setitem(sys.modules, "systemd", None)  # import systemd -> ImportError
    with caplog.at_level(logging.INFO, logger="haskond.service"):
        n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "x.sock")})
        assert not n.enabled and not n.ready() and not n.watchdog()
    warnings = [r for r in caplog.records if "systemd-python is not installed" in r.message]
    assert len(warnings) == 1


@pytest.mark.parametrize(
    ("env", "period"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "20000000"}, 10.0),
        ({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": "123"}, 10.0),
        ({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": "124"}, None),  # another process's
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
    ],
)
def test_watchdog_period(env: dict[str, str], period: float | None) -> None:
    assert Notifier(env, pid=123, notify=lambda s: True).watchdog_period_s() == period


def test_logging_goes_to_the_journal_only_under_journald() -> None:
    root = logging.getLogger()
    saved = list(root.handlers), root.level
    try:
        assert setup_logging("haskond-test", logging.INFO, {}) == "stderr"
        where = setup_logging("haskond-test", logging.INFO, {"JOURNAL_STREAM": "8:1234"})
        assert where == "journal"
        assert type(root.handlers[0]).__name__ == "JournalHandler"
    finally:
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in saved[0]:
            root.addHandler(h)
        root.setLevel(saved[1])
