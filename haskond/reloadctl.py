"""``haskond reload``: a reload that waits for its result (the unit's ``ExecReload=``).

With ``Type=notify`` and ``ExecReload=/bin/kill -HUP $MAINPID``, ``systemctl reload`` returned
as soon as ``kill`` exited, before the daemon had even started loading, and a failed map load
still returned 0. This command is the waiting side of the reload contract with the daemon
(docs/install.md, *Reload*):

1. it writes ``<state dir>/reload-request`` atomically as ``{"nonce": "<random hex>"}``;
2. it sends SIGHUP to the daemon (``--pid``, default ``$MAINPID``, which systemd sets for
   ``ExecReload=``);
3. the daemon reads the request when the load starts and, when the reload is over, writes
   ``<state dir>/reload.json`` = ``{"nonce", "ok", "detail", "t", "pid"}``;
4. this command polls ``reload.json`` until its nonce is ours: exit 0 when ``ok``, else the
   daemon's ``detail`` on one line of stderr and exit 1. A timeout, a daemon that is gone or
   a bad argument: one line, exit 1 (2 for a config that cannot be read).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import sys
import time
from pathlib import Path
from typing import Any

from haskond import jsontext

REQUEST_FILE = "reload-request"
RESULT_FILE = "reload.json"
DEFAULT_TIMEOUT_S = 50.0  # under the unit's TimeoutStartSec=60s, which bounds ExecReload=
POLL_S = 0.05


class ReloadError(Exception):
    """The reload failed, timed out or could not be asked for; the message is one line."""


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``haskond reload`` on the ``haskond`` command's subparsers."""
    r = subparsers.add_parser(
        "reload",
        help="reload the running daemon and wait for the result (ExecReload=)",
        description="Ask the running haskond (PID, default $MAINPID) to reload its map and "
        "reloadable keys, and wait until it reports the result: exit 0 when the reload "
        "succeeded, 1 (with the daemon's reason) when it failed, timed out or the daemon "
        "is gone.",
    )
    r.add_argument(
        "--config", metavar="FILE", help="the daemon's config, for state.dir (default: none)"
    )
    r.add_argument(
        "--state-dir",
        metavar="DIR",
        help="the daemon's state directory (default: the config's state.dir)",
    )
    r.add_argument("--pid", type=int, help="the daemon's PID (default: $MAINPID)")
    r.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        metavar="S",
        help=f"seconds to wait for the result (default {DEFAULT_TIMEOUT_S:g})",
    )
    r.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Do one waited reload; returns the exit status (0 ok, 1 failed, 2 bad config)."""
    try:
        state_dir = _state_dir(args.state_dir, args.config)
    except (OSError, ValueError) as err:
        print(f"haskond reload: error: {err}", file=sys.stderr)
        return 2
    try:
        pid = _pid(args.pid, os.environ)
        result = request_and_wait(state_dir, pid, args.timeout)
    except ReloadError as err:
        print(f"haskond reload: {err}", file=sys.stderr)
        return 1
    if not result.get("ok"):
        detail = " ".join(str(result.get("detail") or "reload failed").split())
        print(f"haskond reload: failed: {detail}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """``haskond reload`` on its own (tests): parse ``argv`` and :func:`run`."""
    p = argparse.ArgumentParser(prog="haskond")
    add_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["reload", *(argv or [])])
    result: int = args.func(args)
    return result


def request_and_wait(state_dir: Path, pid: int, timeout_s: float) -> dict[str, Any]:
    """Write a fresh request, SIGHUP ``pid``, and return the daemon's ``reload.json`` once
    its nonce is ours. Raises :class:`ReloadError` on timeout (``timeout_s``, seconds), a
    daemon that is gone or a request that cannot be written."""
    from haskond.statestore import write_atomic  # the daemon's own atomic write, one way

    nonce = secrets.token_hex(16)
    try:
        write_atomic(state_dir / REQUEST_FILE, json.dumps({"nonce": nonce}) + "\n")
    except OSError as err:
        raise ReloadError(f"cannot write the reload request: {err}") from None
    try:
        os.kill(pid, signal.SIGHUP)
    except ProcessLookupError:
        raise ReloadError(f"no daemon with PID {pid}") from None
    except PermissionError:
        raise ReloadError(f"not allowed to signal PID {pid}") from None
    deadline = time.monotonic() + timeout_s
    result_path = state_dir / RESULT_FILE
    while True:
        result = _read_result(result_path)
        if result is not None and result.get("nonce") == nonce:
            return result
        if not _alive(pid):
            raise ReloadError(f"the daemon (PID {pid}) exited during the reload")
        if time.monotonic() >= deadline:
            raise ReloadError(
                f"no reload result from PID {pid} within {timeout_s:g} s "
                f"({result_path} not updated)"
            )
        time.sleep(POLL_S)


def _read_result(path: Path) -> dict[str, Any] | None:
    """``reload.json`` as a dict, or None while absent or not (yet) a JSON object."""
    try:
        value = jsontext.decode(path.read_bytes())
    except (OSError, jsontext.JsonTextError):
        return None
    return value if isinstance(value, dict) else None


def _alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
    except OSError:
        return True  # no procfs view (ProcSubset=pid still shows our own user's): assume so
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


def _pid(given: int | None, env: os._Environ[str] | dict[str, str]) -> int:
    if given is not None:
        pid = given
    else:
        text = env.get("MAINPID", "")
        if not text.isdigit():
            raise ReloadError("no daemon PID: give --pid (systemd sets $MAINPID for ExecReload=)")
        pid = int(text)
    if pid <= 1:
        raise ReloadError(f"bad daemon PID {pid}")
    return pid


def _state_dir(given: str | None, config: str | None) -> Path:
    """``--state-dir``, else the config's ``state.dir`` parsed as the daemon parses it."""
    if given:
        return Path(given)
    from haskond.config import parse_config

    text = Path(config).read_text(encoding="utf-8") if config else ""
    return Path(parse_config(text, os.environ, name=config or "<defaults>").state.dir)
