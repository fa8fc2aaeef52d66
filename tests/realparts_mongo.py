"""A real MongoDB wire server for tests: ``MONGODB_URI`` if set, else ``nx-27017``.

``nx-27017`` (PyPI; MongoDB wire protocol over SQLite) is started as a subprocess on a
free loopback port with its data in a temporary directory, and driven through the real
pymongo. With ``MONGODB_URI`` set, that server is used as it is: it cannot be stopped or
restarted from here, so tests that need that skip, saying why.

Use from a test module::

    from realparts_mongo import MongoServer, mongo_db, mongo_server  # noqa: F401

Fixtures: ``mongo_server`` (one per session), ``mongo_db`` (a fresh, uniquely named
database per test, dropped afterwards; yields its name) and ``own_mongo_server`` (a
private nx-27017 per test that the test may stop and restart; skips with MONGODB_URI).

Known gap of nx-27017 0.8.1 (checked): a ``$group`` whose ``_id`` is a document is not
evaluated (the expression comes back as it is); a scalar key built with ``$concat`` /
``$toString`` groups correctly, and ``$avg``, ``$sum``, ``$stdDevSamp`` work.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

import pymongo
import pytest

from bench.livesim import free_port  # one free-port helper for every real part

START_TIMEOUT_S = 30.0  # a safety net: nx-27017 is up in well under a second here
STOP_TIMEOUT_S = 10.0


class MongoServerError(RuntimeError):
    """The test server could not be started, or cannot be stopped (external server)."""


def _nx_executable() -> str:
    beside = Path(sys.executable).parent / "nx-27017"
    if beside.exists():
        return str(beside)
    found = shutil.which("nx-27017")
    if found is None:
        raise MongoServerError(
            "nx-27017 not found: pip install nx-27017 (the 'test' extra), or set MONGODB_URI"
        )
    return found


class MongoServer:
    """A MongoDB server for tests; ``.uri`` is its ``mongodb://`` URI.

    ``uri`` given (or ``MONGODB_URI`` set, when ``use_env``): an external server;
    :meth:`start`/:meth:`stop`/:meth:`restart` raise :class:`MongoServerError` and
    ``.restartable`` is False. Otherwise an nx-27017 subprocess on a free 127.0.0.1 port
    that stays the same across :meth:`restart`, data in ``data_dir`` (a temporary
    directory removed by :meth:`close` when none is given). ``log`` keeps the server's
    log in ``data_dir/nx.log`` (it logs every command; off by default).
    """

    def __init__(
        self,
        uri: str | None = None,
        *,
        use_env: bool = True,
        data_dir: Path | None = None,
        log: bool = False,
    ) -> None:
        if uri is None and use_env:
            uri = os.environ.get("MONGODB_URI") or None
        self.restartable = uri is None
        self._proc: subprocess.Popen[bytes] | None = None
        self._own_dir = data_dir is None and self.restartable
        self._dir = (
            Path(tempfile.mkdtemp(prefix="rfkon-nx-"))
            if self._own_dir
            else (data_dir or Path(tempfile.gettempdir()))
        )
        self._log = log
        if uri is not None:
            self.uri = uri
            self.port = 0
        else:
            self.port = free_port()
            self.uri = f"mongodb://127.0.0.1:{self.port}"

    @property
    def running(self) -> bool:
        """True while the nx-27017 process is alive (always True for an external server)."""
        if not self.restartable:
            return True
        return self._proc is not None and self._proc.poll() is None

    def _require_restartable(self, what: str) -> None:
        if not self.restartable:
            raise MongoServerError(f"cannot {what} an external server (MONGODB_URI={self.uri})")

    def start(self) -> None:
        """Start nx-27017 and wait until it answers ``ping``; a no-op when running."""
        self._require_restartable("start")
        if self.running:
            return
        log_file = str(self._dir / "nx.log") if self._log else os.devnull
        argv = [
            _nx_executable(),
            "--data-dir", str(self._dir / "data"),
            "--host", "127.0.0.1",
            "--port", str(self.port),
            "--log-file", log_file,
            "--pid-file", str(self._dir / "nx.pid"),
        ]  # fmt: skip
        out = (self._dir / "nx.out").open("ab")
        try:
            self._proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT
            )
        finally:
            out.close()
        self._wait_ready()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        last: Exception | None = None
        while time.monotonic() < deadline:
            if self._proc is not None and self._proc.poll() is not None:
                tail = (self._dir / "nx.out").read_text(errors="replace")[-2000:]
                raise MongoServerError(f"nx-27017 exited with {self._proc.returncode}: {tail}")
            try:
                with pymongo.MongoClient(
                    self.uri, serverSelectionTimeoutMS=500, connectTimeoutMS=500
                ) as client:
                    client.admin.command("ping")
                return
            except pymongo.errors.PyMongoError as err:
                last = err
                time.sleep(0.05)
        self.stop()
        raise MongoServerError(f"nx-27017 on {self.uri} not ready in {START_TIMEOUT_S} s: {last}")

    def stop(self) -> None:
        """Stop nx-27017 (SIGTERM, then SIGKILL); its data stays for :meth:`start`."""
        self._require_restartable("stop")
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(STOP_TIMEOUT_S)

    def restart(self) -> None:
        """:meth:`stop`, then :meth:`start` on the same port and data."""
        self.stop()
        self.start()

    def close(self) -> None:
        """Stop the server (if ours) and remove the temporary data directory."""
        if self.restartable:
            self.stop()
        if self._own_dir:
            shutil.rmtree(self._dir, ignore_errors=True)

    def client(self, **kwargs: object) -> pymongo.MongoClient[dict[str, object]]:
        """A new pymongo client for this server (short server-selection timeout)."""
        kwargs.setdefault("serverSelectionTimeoutMS", 5000)
        return pymongo.MongoClient(self.uri, **kwargs)  # type: ignore[arg-type]

    def __enter__(self) -> MongoServer:
        if self.restartable:
            self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@pytest.fixture(scope="session")
def mongo_server() -> Iterator[MongoServer]:
    """One MongoDB server for the session (MONGODB_URI, else nx-27017)."""
    try:
        server = MongoServer()
        server.__enter__()
    except MongoServerError as err:
        pytest.fail(str(err))
    try:
        yield server
    finally:
        server.close()


@pytest.fixture
def mongo_db(mongo_server: MongoServer) -> Iterator[str]:
    """The name of a fresh, uniquely named database on ``mongo_server``; dropped afterwards."""
    name = f"rfkon_test_{uuid.uuid4().hex[:12]}"
    yield name
    with mongo_server.client() as client:
        client.drop_database(name)


@pytest.fixture
def own_mongo_server() -> Iterator[MongoServer]:
    """A private nx-27017 for one test, which it may stop and restart."""
    if os.environ.get("MONGODB_URI"):
        pytest.skip("needs a MongoDB it can stop and restart; MONGODB_URI names an external one")
    with MongoServer(use_env=False) as server:
        yield server
