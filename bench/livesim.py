"""Real parts around a live ``haskond run``: Mosquitto, a DSK on a pty, a fake ``iw`` world.

Used by tests/test_daemon_e2e.py (through tests/realparts_mqtt.py) and bench/live_load.py.

* :class:`Mosquitto`: the real broker on a free loopback port in a temporary directory;
  ``stop()``/``start()`` again on the same port stage a broker restart.
* :class:`PtyDsk`: ``haskond.dsksim`` frames written in real time to a pseudo-terminal,
  reached through a symlink (as a udev ``by-id`` path); ``unplug()`` closes the pty,
  ``replug()`` opens a new one and re-points the link.
* :func:`install_fake_iw`: an ``iw`` on PATH (``bench/livesim_iw.py``) that prints a scan of
  the simulated world at the robot's true position *now* (it reads the trajectory the test
  wrote, on the shared CLOCK_MONOTONIC), and logs its exit time (for latency figures).
* :func:`lap_commands`: rounded-rectangle laps inside the 10 x 10 m area.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pwd
import shutil
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np

from haskond.dsksim import Command, SimRun, simulate
from haskond.odometry import DEFAULT_GEOMETRY, RobotGeometry

ROOT = Path(__file__).resolve().parent.parent
FAKE_IW = Path(__file__).resolve().parent / "livesim_iw.py"


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def mosquitto_path() -> str | None:
    """The mosquitto binary, or None when it is not installed."""
    return shutil.which("mosquitto") or next(
        (p for p in ("/usr/sbin/mosquitto", "/usr/bin/mosquitto") if os.access(p, os.X_OK)), None
    )


class Mosquitto:
    """A real Mosquitto on ``127.0.0.1:port`` (anonymous, no persistence)."""

    def __init__(self, workdir: Path, port: int | None = None, extra_conf: str = "") -> None:
        exe = mosquitto_path()
        if exe is None:
            raise FileNotFoundError("mosquitto is not installed (apt-get install mosquitto)")
        self.exe = exe
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.conf = self.workdir / "mosquitto.conf"
        # As root, mosquitto would switch to the "mosquitto" user, who cannot read our files.
        user = f"user {pwd.getpwuid(os.geteuid()).pw_name}\n" if os.geteuid() == 0 else ""
        self.conf.write_text(
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n{user}"
            f"log_dest file {self.workdir / 'mosquitto.log'}\n{extra_conf}"
        )
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 10.0) -> Mosquitto:
        self.proc = subprocess.Popen(
            [self.exe, "-c", str(self.conf)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        end = time.monotonic() + timeout_s
        while True:
            with (
                contextlib.suppress(OSError),
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2),
            ):
                return self
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"mosquitto did not start on port {self.port}")
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


def lap_commands(t0_s: float, speed_mps: float = 0.3, still_s: float = 2.0) -> list[Command]:
    """Stand still ``still_s``, then laps of a rounded rectangle (5 m legs, 1 m turns) from
    (2.5, 1.5) heading +x, for an hour."""
    out = [Command(t0_s, 0.0, 0.0)]
    t = t0_s + still_s
    leg_s = 5.0 / speed_mps
    turn_s = 0.5 * math.pi / speed_mps
    while t < t0_s + 3600.0:
        out.append(Command(t, speed_mps, 0.0))
        t += leg_s
        out.append(Command(t, speed_mps, speed_mps))
        t += turn_s
    return out


START_POSE = (2.5, 1.5, 0.0)


def simulate_laps(
    duration_s: float,
    *,
    geometry: RobotGeometry = DEFAULT_GEOMETRY,
    rate_hz: float = 50.0,
    speed_mps: float = 0.3,
) -> SimRun:
    """The DSK run of :func:`lap_commands` from t = 0 (no line faults)."""
    return simulate(
        geometry,
        lap_commands(0.0, speed_mps),
        duration_s,
        frame_rate_hz=rate_hz,
        start_pose=START_POSE,
    )


class PtyDsk:
    """Writes a :class:`SimRun`'s wire bytes to a pty in real time from ``t0`` (monotonic).

    The daemon opens ``link`` (a symlink to the pty's slave). Frames due while unplugged
    are not sent (a real DSK's bytes are lost then too).
    """

    def __init__(self, link: Path, run: SimRun) -> None:
        self.link = Path(link)
        self.run = run
        self.t0 = 0.0
        self.sent = 0
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="pty-dsk", daemon=True)
        self.replug()

    def replug(self) -> None:
        """A new pty; the link re-pointed to it atomically."""
        master, slave = os.openpty()
        tty.setraw(slave)
        tmp = self.link.with_name(self.link.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        os.replace(tmp, self.link)
        with self._lock:
            self._master, self._slave = master, slave

    def unplug(self) -> None:
        """Close the pty (the reader's next read fails; the node disappears)."""
        with self._lock:
            fds = (self._master, self._slave)
            self._master = self._slave = None
        for fd in fds:
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)

    def start(self, t0: float) -> PtyDsk:
        self.t0 = t0
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.unplug()

    def _loop(self) -> None:
        for slot in self.run.slots:
            delay = self.t0 + slot.t_s - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            if self._stop.is_set():
                return
            with self._lock:
                fd = self._master
                if fd is None:
                    continue
                with contextlib.suppress(OSError):  # a full pty buffer: the reader is gone
                    os.write(fd, slot.wire)
                    self.sent += 1


def install_fake_iw(
    workdir: Path,
    run: SimRun,
    t0: float,
    *,
    world: str = "paper",
    n_aps: int = 5,
    seed: int = 0,
) -> dict[str, str]:
    """Write the trajectory and an ``iw`` wrapper into ``workdir``; return env additions
    (``PATH`` first, ``LIVESIM_IW_DIR``) for the daemon. ``world``: ``"paper"`` (81
    landmarks, 5 APs) or ``"grid"`` (441 landmarks, ``n_aps`` APs)."""
    workdir = Path(workdir)
    bindir = workdir / "bin"
    bindir.mkdir(parents=True, exist_ok=True)
    rate_hz = len(run.truth) / max(1.0, run.truth[-1].t_s - run.truth[0].t_s)
    step = max(1, round(rate_hz / 10))  # 10 Hz is plenty for a scan's position
    truth = run.truth[::step]
    (workdir / "trajectory.json").write_text(
        json.dumps(
            {
                "t0": t0,
                "t": [p.t_s for p in truth],
                "x": [p.x for p in truth],
                "y": [p.y for p in truth],
                "world": world,
                "n_aps": n_aps,
                "seed": seed,
            }
        )
    )
    wrapper = bindir / "iw"
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} {FAKE_IW} "$@"\n')
    wrapper.chmod(0o755)
    return {
        "PATH": f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}",
        "LIVESIM_IW_DIR": str(workdir),
        "PYTHONPATH": str(ROOT),
    }


def iw_exits(workdir: Path) -> list[float]:
    """Monotonic times the fake iw exited (with a scan), in order."""
    path = Path(workdir) / "iw_exits.log"
    if not path.exists():
        return []
    return [float(line) for line in path.read_text().split()]


def set_iw_failure(workdir: Path, rc: int | None, stderr: str = "") -> None:
    """Make the fake iw fail with ``rc``/``stderr`` (None: work again)."""
    path = Path(workdir) / "fail.json"
    if rc is None:
        path.unlink(missing_ok=True)
    else:
        path.write_text(json.dumps({"rc": rc, "stderr": stderr}))


def world_map(world: str = "paper", n_aps: int = 5, seed: int = 0):  # type: ignore[no-untyped-def]
    """The radio map of the world the fake iw observes."""
    from bench.synthetic import grid_world, paper_world

    w = paper_world(seed) if world == "paper" else grid_world(21, n_aps, seed)
    return w.radio_map()


def truth_at(run: SimRun, t_rel_s: float) -> tuple[float, float]:
    """The true (x, y) at ``t_rel_s`` after the run's start."""
    n = len(run.truth)
    k = int(np.clip(round(t_rel_s * (n - 1) / max(run.truth[-1].t_s, 1e-9)), 0, n - 1))
    p = run.truth[k]
    return p.x, p.y
