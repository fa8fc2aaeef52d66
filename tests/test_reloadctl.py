"""``haskond reload`` (haskond/reloadctl.py) against a real process playing the daemon side.

The stand-in daemon is a Python subprocess that handles SIGHUP as the reload contract says
(docs/install.md, *Reload*): it reads ``reload-request`` when the load starts and writes
``reload.json`` with that nonce at the end. What it does on SIGHUP is set per test: succeed,
fail with a detail, first report a stale result, never answer, or exit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from haskond import cli, reloadctl

START_TIMEOUT_S = 20.0  # safety net: the stand-in is up in well under a second

STAND_IN = r"""
import json, os, signal, sys, time
from pathlib import Path

state, mode = Path(sys.argv[1]), sys.argv[2]
hups = []

def on_hup(signum, frame):
    hups.append(1)

signal.signal(signal.SIGHUP, on_hup)
(state / "ready").write_text(str(os.getpid()))
while True:
    if not hups:
        time.sleep(0.01)
        continue
    hups.clear()
    try:
        nonce = json.loads((state / "reload-request").read_text())["nonce"]
    except (OSError, ValueError, KeyError):
        nonce = None
    (state / "hups.log").open("a").write(f"{nonce}\n")
    if mode == "exit":
        sys.exit(3)
    if mode == "silent":
        continue
    def result(nonce, ok, detail):
        tmp = state / ".reload.json.tmp"
        tmp.write_text(json.dumps({"nonce": nonce, "ok": ok, "detail": detail,
                                   "t": time.time(), "pid": os.getpid()}))
        os.replace(tmp, state / "reload.json")
    if mode == "stale-then-ok":
        result("an-older-nonce", False, "an older reload failed")
        time.sleep(0.3)
    time.sleep(0.2)  # the load takes a while: the waiter must not return before it ends
    if mode == "fail":
        result(nonce, False, "map: /etc/rfkon/map.json: not a radio map\n(line 1)")
    else:
        result(nonce, True, "map swapped in")
"""


class StandIn:
    """The stand-in daemon in ``state``; ``mode`` chooses its answer to SIGHUP."""

    def __init__(self, state: Path, mode: str) -> None:
        self.state = state
        state.mkdir(exist_ok=True)
        self.proc = subprocess.Popen([sys.executable, "-c", STAND_IN, str(state), mode])
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (state / "ready").exists():
            assert self.proc.poll() is None, "the stand-in daemon died"
            assert time.monotonic() < deadline, "the stand-in daemon did not start"
            time.sleep(0.01)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def hups(self) -> list[str]:
        log = self.state / "hups.log"
        return log.read_text().split() if log.exists() else []

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(START_TIMEOUT_S)


@pytest.fixture
def stand_in(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[StandIn]:
    daemon = StandIn(tmp_path / "state", request.param)
    yield daemon
    daemon.stop()


def reload(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    rc = reloadctl.main(list(argv))
    return rc, capsys.readouterr().err


def request_nonce(state: Path) -> str:
    nonce: str = json.loads((state / "reload-request").read_text())["nonce"]
    return nonce


@pytest.mark.parametrize("stand_in", ["ok"], indirect=True)
def test_a_successful_reload_returns_0_after_the_daemon_reported(
    stand_in: StandIn, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, err = reload(capsys, "--state-dir", str(stand_in.state), "--pid", str(stand_in.pid))
    assert (rc, err) == (0, "")
    nonce = request_nonce(stand_in.state)
    assert stand_in.hups() == [nonce]  # one SIGHUP, after the request was written
    result = json.loads((stand_in.state / "reload.json").read_text())
    assert result["nonce"] == nonce and result["ok"] is True  # returned only after this


@pytest.mark.parametrize("stand_in", ["fail"], indirect=True)
def test_a_failed_reload_exits_1_with_the_daemons_detail_on_one_line(
    stand_in: StandIn, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, err = reload(capsys, "--state-dir", str(stand_in.state), "--pid", str(stand_in.pid))
    assert rc == 1
    assert err == "haskond reload: failed: map: /etc/rfkon/map.json: not a radio map (line 1)\n"


@pytest.mark.parametrize("stand_in", ["stale-then-ok"], indirect=True)
def test_a_result_with_another_nonce_is_not_ours(
    stand_in: StandIn, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, err = reload(capsys, "--state-dir", str(stand_in.state), "--pid", str(stand_in.pid))
    assert (rc, err) == (0, "")
    assert json.loads((stand_in.state / "reload.json").read_text())["nonce"] == request_nonce(
        stand_in.state
    )


@pytest.mark.parametrize("stand_in", ["silent"], indirect=True)
def test_no_answer_is_a_timeout(stand_in: StandIn, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--state-dir", str(stand_in.state), "--pid", str(stand_in.pid), "--timeout", "0.5"]
    rc, err = reload(capsys, *args)
    assert rc == 1
    assert err.startswith("haskond reload: no reload result from PID") and err.count("\n") == 1
    assert stand_in.hups() == [request_nonce(stand_in.state)]  # it was asked, once


@pytest.mark.parametrize("stand_in", ["exit"], indirect=True)
def test_a_daemon_that_exits_during_the_reload_fails_it(
    stand_in: StandIn, capsys: pytest.CaptureFixture[str]
) -> None:
    # The timeout is far longer than the test may take: the exit must end the wait.
    args = ["--state-dir", str(stand_in.state), "--pid", str(stand_in.pid), "--timeout", "600"]
    rc, err = reload(capsys, *args)
    assert (rc, err) == (
        1,
        f"haskond reload: the daemon (PID {stand_in.pid}) exited during the reload\n",
    )


@pytest.mark.parametrize("stand_in", ["ok"], indirect=True)
def test_a_pid_that_is_gone_fails_at_once(
    stand_in: StandIn, capsys: pytest.CaptureFixture[str]
) -> None:
    stand_in.stop()  # killed and reaped: the PID is free
    rc, err = reload(capsys, "--state-dir", str(stand_in.state), "--pid", str(stand_in.pid))
    assert (rc, err) == (1, f"haskond reload: no daemon with PID {stand_in.pid}\n")


@pytest.mark.parametrize("stand_in", ["ok"], indirect=True)
def test_mainpid_and_the_configs_state_dir_are_the_defaults(
    stand_in: StandIn,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
) -> None:
    """As ExecReload= runs it: --config only, the PID from $MAINPID; through the CLI."""
    config = tmp_path / "haskond.toml"
    config.write_text(f'[map]\nfile = "m.json"\n\n[state]\ndir = "{stand_in.state}"\n')
    monkeypatch.setenv("MAINPID", str(stand_in.pid))
    assert cli.main(["reload", "--config", str(config)]) == 0
    assert capsys.readouterr().err == ""
    assert stand_in.hups() == [request_nonce(stand_in.state)]


def test_no_pid_and_a_bad_config_are_one_line_errors(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("MAINPID", raising=False)
    rc, err = reload(capsys, "--state-dir", str(tmp_path))
    assert rc == 1 and "give --pid" in err and err.count("\n") == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nid = 'not a topic level'\n")
    rc, err = reload(capsys, "--config", str(bad), "--pid", str(os.getpid()))
    assert rc == 2 and "robot.id" in err and err.count("\n") == 1
    assert not (tmp_path / "reload-request").exists()


def test_the_request_is_written_before_the_signal(tmp_path: Path) -> None:
    """A SIGHUP to ourselves: the handler sees the request already in place."""
    seen: list[str] = []

    def on_hup(signum: int, frame: object) -> None:
        seen.append(request_nonce(tmp_path))
        (tmp_path / "reload.json").write_text(json.dumps({"nonce": seen[0], "ok": True}))

    old = signal.signal(signal.SIGHUP, on_hup)
    try:
        result = reloadctl.request_and_wait(tmp_path, os.getpid(), 5.0)
    finally:
        signal.signal(signal.SIGHUP, old)
    assert seen and result["nonce"] == seen[0]
