"""A walk simulator: a robot driving a path on a floor, as a session's events plus ground truth.

[P] pure: randomness only from an injected ``numpy.random.Generator``; time is simulated.
Built on :func:`haskond.dsksim.simulate` (DSK frames and the exact trajectory) and
:func:`haskond.wifi.format_scan` (iw text); the floor's radio is an injected ``observe``
function (``bench.synthetic.observe`` for the synthetic floors), so this module knows no
radio model of its own. Used by tests (``tests/test_scan_timing.py``) and benches
(``bench/walk_accuracy.py``, ``bench/replay_speed.py``).

What makes a walk realistic for scan timing (``docs/replay.md``):

* **iw runs take time.** Run k starts at ``t_start`` and returns ``duration_s`` (2-4 s by
  default) later, at ``t_end``; each AP's reading is taken at its own uniform random time
  inside the run, at the robot's true position then, and iw reports it with
  ``last seen: (t_end - t_read) ms``. The event is ``IwText(t_end, ..., t_start_s=t_start)``.
* **Odometry is imperfect.** The frames come from the *true* wheels (radius and wheel base
  scaled by :class:`OdometryError`, plus per-frame random slip), while the session header
  carries the nominal geometry, so dead reckoning drifts as on a real robot.
* **Stale caches** (optional): with ``repeat_prob`` a run returns the previous run's
  readings unchanged, their ages grown by the time since (``iw scan dump`` of a cache
  nothing refreshed).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import IO, Any

import numpy as np

from haskond.dsk import encode_frame, wrap_i32
from haskond.dsksim import Command, SimFrame, SimRun, simulate
from haskond.events import Event, IwText, Truth
from haskond.odometry import RobotGeometry
from haskond.sessionlog import SessionWriter
from haskond.wifi import BSS, format_scan

Observe = Callable[[tuple[float, float], np.random.Generator], Mapping[str, float]]
"""``observe((x_m, y_m), rng) -> {bssid: dBm}``: one noisy reading of every AP heard there."""

FREQS_MHZ = (2412.0, 2437.0, 2462.0, 5180.0, 5240.0)  # AP k is on FREQS_MHZ[k % 5]
IFACE = "wlan0"


@dataclass(frozen=True, slots=True)
class OdometryError:
    """How the true wheels differ from the nominal geometry the odometry uses.

    ``wheel_radius_scale`` / ``wheel_base_scale``: true value over nominal (systematic:
    a distance scale error and a turn-rate error); ``slip_std``: per frame, each wheel's
    travel is off by N(0, slip_std) times itself (random slip).
    """

    wheel_radius_scale: float = 1.0
    wheel_base_scale: float = 1.0
    slip_std: float = 0.0


DEFAULT_ODOMETRY_ERROR = OdometryError(0.99, 1.01, 0.02)
"""The benches' odometry: 1% short wheels, 1% wide wheel base, 2% per-frame slip."""


@dataclass(frozen=True, slots=True)
class ScanTiming:
    """When iw runs: each takes U(``duration_s``) seconds; run k+1 starts ``idle_s`` after
    run k returns, or ``period_s`` after run k started, whichever is later."""

    duration_s: tuple[float, float] = (2.0, 4.0)
    idle_s: float = 0.2
    period_s: float = 0.0
    first_start_s: float = 1.0  # after the walk's start


@dataclass(frozen=True, slots=True)
class WalkScan:
    """Ground truth of one iw run: its times, and each reading as (bssid, t_read_s, dBm)."""

    t_start_s: float
    t_end_s: float
    reads: tuple[tuple[str, float, float], ...]
    repeated: bool = False  # the previous run's cache, returned again


@dataclass(frozen=True, slots=True)
class Walk:
    """A simulated walk: the session's events (DSK bytes, iw runs, truth), ordered by time."""

    geometry: RobotGeometry  # nominal: what the session header says
    run: SimRun  # the DSK simulation (true wheels; truth at every frame slot)
    scans: tuple[WalkScan, ...]
    events: tuple[Event, ...]

    def truth_at(self, t_s: float) -> tuple[float, float, float]:
        """The true pose at ``t_s`` (linear between frame slots; heading wrapped)."""
        return truth_at(self.run, t_s)

    def write(self, fileobj: IO[str], created: str, meta: Mapping[str, Any] | None = None) -> int:
        """Write the walk as a session log to an open text file; returns the records written."""
        writer = SessionWriter(fileobj, self.geometry, created, meta)
        for event in self.events:
            writer.write(event)
        return writer.stats.records


def truth_at(run: SimRun, t_s: float) -> tuple[float, float, float]:
    """The true pose of ``run`` at ``t_s``: linear between its frame slots, clamped to them."""
    truth = run.truth
    t0 = truth[0].t_s
    dt = truth[1].t_s - t0 if len(truth) > 1 else 1.0
    k = (t_s - t0) / dt
    i = min(max(math.floor(k), 0), len(truth) - 1)
    a = truth[i]
    if i + 1 >= len(truth) or k <= i:
        return a.x, a.y, a.theta
    b = truth[i + 1]
    f = min(k - i, 1.0)
    dth = math.remainder(b.theta - a.theta, 2.0 * math.pi)
    theta = math.remainder(a.theta + f * dth, 2.0 * math.pi)
    return a.x + f * (b.x - a.x), a.y + f * (b.y - a.y), theta


def waypoint_commands(
    rng: np.random.Generator,
    duration_s: float,
    bounds: tuple[float, float, float, float],
    *,
    speed_mps: float = 0.5,
    turn_radps: float = 1.5,
    margin_m: float = 1.0,
    min_leg_m: float = 2.0,
    start_pose: tuple[float, float, float] = (2.0, 2.0, 0.0),
    t0_s: float = 0.0,
) -> list[Command]:
    """Commands for a random waypoint tour: turn in place towards a uniform random point
    (``margin_m`` inside ``bounds``, at least ``min_leg_m`` away), drive to it at
    ``speed_mps``, repeat until ``duration_s``; then stop."""
    if speed_mps <= 0 or turn_radps <= 0:
        raise ValueError("speed_mps and turn_radps must be > 0")
    x0, y0, x1, y1 = bounds
    lo, hi = (x0 + margin_m, y0 + margin_m), (x1 - margin_m, y1 - margin_m)
    x, y, th = start_pose
    t = t0_s
    out: list[Command] = []
    while t < t0_s + duration_s:
        while True:
            gx, gy = (float(v) for v in rng.uniform(lo, hi))
            if math.hypot(gx - x, gy - y) >= min_leg_m:
                break
        heading = math.atan2(gy - y, gx - x)
        turn = math.remainder(heading - th, 2.0 * math.pi)
        if abs(turn) > 1e-9:
            out.append(Command(t, 0.0, math.copysign(turn_radps, turn)))
            t += abs(turn) / turn_radps
        out.append(Command(t, speed_mps, 0.0))
        t += math.hypot(gx - x, gy - y) / speed_mps
        x, y, th = gx, gy, heading
    out.append(Command(t, 0.0, 0.0))
    return out


def _true_geometry(nominal: RobotGeometry, err: OdometryError) -> RobotGeometry:
    return replace(
        nominal,
        wheel_radius_m=nominal.wheel_radius_m * err.wheel_radius_scale,
        wheel_base_m=nominal.wheel_base_m * err.wheel_base_scale,
    )


def _slip(run: SimRun, slip_std: float, rng: np.random.Generator) -> SimRun:
    """``run`` with each frame's wheel travel off by N(0, slip_std) x itself (cumulative)."""
    if slip_std <= 0:
        return run
    slots: list[SimFrame] = []
    prev = None
    extra_l = extra_r = 0.0
    for s in run.slots:
        f = s.frame
        if prev is not None:
            dl = wrap_i32(f.left_ticks - prev.left_ticks)
            dr = wrap_i32(f.right_ticks - prev.right_ticks)
            nl, nr = rng.normal(0.0, slip_std, size=2)
            extra_l += float(nl) * dl
            extra_r += float(nr) * dr
        prev = f
        frame = replace(
            f,
            left_ticks=wrap_i32(f.left_ticks + round(extra_l)),
            right_ticks=wrap_i32(f.right_ticks + round(extra_r)),
        )
        wire = encode_frame(frame) if s.status == "ok" else s.wire
        slots.append(SimFrame(s.t_s, frame, wire, s.status))
    return SimRun(run.geometry, tuple(slots), run.truth, run.restarts)


def walk(
    geometry: RobotGeometry,
    commands: Sequence[Command],
    duration_s: float,
    observe: Observe,
    bssids: Sequence[str],
    rng: np.random.Generator,
    *,
    frame_rate_hz: float = 50.0,
    t0_s: float = 0.0,
    start_pose: tuple[float, float, float] = (2.0, 2.0, 0.0),
    odometry_error: OdometryError = DEFAULT_ODOMETRY_ERROR,
    timing: ScanTiming | None = None,
    repeat_prob: float = 0.0,
    truth_every_s: float = 0.2,
    iface: str = IFACE,
) -> Walk:
    """Simulate a walk of ``duration_s`` seconds from ``t0_s`` (see the module docstring).

    ``geometry`` is the nominal geometry (the session header's); ``bssids`` the APs whose
    readings ``observe`` gives (their order sets each AP's channel). Truth is emitted every
    ``truth_every_s`` and just before every iw run's event, at its end time.
    """
    timing = timing or ScanTiming()
    lo, hi = timing.duration_s
    if not 0 < lo <= hi:
        raise ValueError("scan duration range must be 0 < lo <= hi")
    run = simulate(
        _true_geometry(geometry, odometry_error),
        commands,
        duration_s,
        frame_rate_hz=frame_rate_hz,
        t0_s=t0_s,
        start_pose=start_pose,
    )
    run = _slip(run, odometry_error.slip_std, rng)
    t_stop = t0_s + duration_s
    scans: list[WalkScan] = []
    extra: list[Event] = []
    every = max(1, round(truth_every_s * frame_rate_hz))
    truths = [tr for k, tr in enumerate(run.truth) if k % every == 0]
    ti = 0
    t_start = t0_s + timing.first_start_s
    while True:
        t_end = t_start + float(rng.uniform(lo, hi))
        if t_end > t_stop:
            break
        if scans and rng.random() < repeat_prob:
            prev = scans[-1]
            scan = WalkScan(t_start, t_end, prev.reads, repeated=True)
        else:
            reads = []
            for b in bssids:
                t_read = t_start + float(rng.random()) * (t_end - t_start)
                x, y, _ = truth_at(run, t_read)
                dbm = observe((x, y), rng).get(b)
                if dbm is not None:
                    reads.append((b, t_read, round(float(dbm), 2)))
            scan = WalkScan(t_start, t_end, tuple(reads))
        scans.append(scan)
        while ti < len(truths) and truths[ti].t_s < t_end:
            extra.append(truths[ti])
            ti += 1
        x, y, th = truth_at(run, t_end)
        extra.append(Truth(t_end, x, y, th))
        extra.append(IwText(t_end, 0, _scan_text(scan, bssids, iface), "", iface, t_start))
        t_start = max(t_end + timing.idle_s, t_start + timing.period_s)
    extra.extend(truths[ti:])
    events = run.events(truth=False, extra_events=extra)
    return Walk(geometry, run, tuple(scans), tuple(events))


def _scan_text(scan: WalkScan, bssids: Sequence[str], iface: str) -> str:
    channel = {b: FREQS_MHZ[k % len(FREQS_MHZ)] for k, b in enumerate(bssids)}
    records = [
        BSS(
            bssid=b,
            ssid=f"rfkon-node-{k + 1}",
            freq_mhz=channel.get(b, FREQS_MHZ[0]),
            signal_dbm=dbm,
            last_seen_ms=round((scan.t_end_s - t_read) * 1000.0),
            iface=iface,
            capability=0x0431,
        )
        for k, (b, t_read, dbm) in enumerate(scan.reads)
    ]
    return format_scan(records)
