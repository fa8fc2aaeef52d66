"""haskond.serialio: the real pyserial on a pseudo-terminal, with a simulated DSK behind it.

Unplug is staged by closing the pty (the reader's next read fails, the node disappears);
replug by a NEW pty and the stable symlink re-pointed to it, as a udev by-id path behaves.
Tests wait on behaviour (counters, frames) with generous deadlines; they never assert on
how long something took.
"""

from __future__ import annotations

import os
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

import pytest
import serial

from haskond.dsk import EncoderFrame, FrameParser, encode_frame
from haskond.dsksim import Command, simulate
from haskond.errors import DskLinkError
from haskond.events import DskBytes
from haskond.odometry import DEFAULT_GEOMETRY
from haskond.serialio import SerialReader

DEADLINE_S = 10.0  # only reached when something is broken

pytestmark = pytest.mark.timeout(60)


class PtyDevice:
    """The DSK end of a pseudo-terminal: write to the master, the reader opens the slave."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # a serial device has no line discipline of its own
        self.path = os.ttyname(self._slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view) :]

    def unplug(self) -> None:
        os.close(self.master)
        os.close(self._slave)


def point(link: Path, target: str) -> None:
    """Atomically (re)point the symlink ``link`` at ``target``, as udev does."""
    tmp = link.with_name(link.name + ".new")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(target)
    os.replace(tmp, link)


def wait_for(pred: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + DEADLINE_S
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


class Collector:
    """Callback sink: parses what the reader delivers (in the test, not in the reader)."""

    def __init__(self) -> None:
        self.parser = FrameParser()
        self.frames: list[EncoderFrame] = []
        self.events: list[DskBytes] = []
        self._lock = threading.Lock()

    def __call__(self, event: DskBytes) -> None:
        with self._lock:
            self.events.append(event)
            self.frames += self.parser.feed(event.data)

    def count(self) -> int:
        with self._lock:
            return len(self.frames)


def sim_frames(n: int) -> list[EncoderFrame]:
    run = simulate(DEFAULT_GEOMETRY, [Command(0.0, 0.3, 0.5)], duration_s=(n - 1) / 50)
    return [s.frame for s in run.slots]


def make_reader(port: Path | str, sink: Collector, **kw: object) -> SerialReader:
    options: dict = dict(
        read_timeout_s=0.02, backoff_initial_s=0.01, backoff_max_s=0.1, path_check_interval_s=0.02
    )
    options.update(kw)
    return SerialReader(str(port), sink, **options)


@pytest.fixture
def link(tmp_path: Path) -> Path:
    return tmp_path / "dsk"


def test_reads_frames_through_pyserial(link: Path) -> None:
    dev = PtyDevice()
    point(link, dev.path)
    sink = Collector()
    frames = sim_frames(200)
    reader = make_reader(link, sink).start(require_open=True)
    try:
        for f in frames:
            dev.write(encode_frame(f))
        wait_for(lambda: sink.count() == len(frames), "all frames")
    finally:
        reader.stop()
        dev.unplug()
    assert sink.frames == frames
    assert sink.parser.stats.bytes_dropped == 0
    times = [e.t_s for e in sink.events]
    assert times == sorted(times)
    assert reader.stats.bytes == sum(len(encode_frame(f)) for f in frames)
    assert not reader.running


def test_coalescing_gathers_the_frames_behind_the_first_byte(link: Path) -> None:
    # Frames written 5 ms apart, the reader told to gather for 0.3 s after a chunk's first
    # byte: each burst of 4 arrives as one event (a 60x margin over the writes' spacing),
    # every frame intact and in order. The daemon uses 40 ms (two DSK frames at 50 Hz).
    dev = PtyDevice()
    point(link, dev.path)
    sink = Collector()
    frames = sim_frames(12)
    reader = make_reader(link, sink, coalesce_s=0.3).start(require_open=True)
    try:
        for burst in range(3):
            for f in frames[4 * burst : 4 * burst + 4]:
                dev.write(encode_frame(f))
                time.sleep(0.005)
            wait_for(lambda b=burst: sink.count() == 4 * b + 4, "the burst")
    finally:
        reader.stop()
        dev.unplug()
    assert sink.frames == frames
    assert len(sink.events) == 3, [len(e.data) for e in sink.events]


def test_garbage_on_the_line(link: Path) -> None:
    dev = PtyDevice()
    point(link, dev.path)
    sink = Collector()
    frames = sim_frames(50)
    reader = make_reader(link, sink).start(require_open=True)
    try:
        for i, f in enumerate(frames):
            dev.write(bytes([i % 256, 0xFF, 0x24]) + b"\r\n\x00noise" + encode_frame(f))
        wait_for(lambda: sink.count() == len(frames), "all frames")
    finally:
        reader.stop()
        dev.unplug()
    assert sink.frames == frames
    assert reader.stats.errors == reader.stats.disconnects == 0


def test_unplug_and_replug_on_a_new_pty(link: Path, caplog: pytest.LogCaptureFixture) -> None:
    frames = sim_frames(400)
    before, during, after = frames[:100], frames[100:], []
    dev1 = PtyDevice()
    point(link, dev1.path)
    sink = Collector()
    reader = make_reader(link, sink).start(require_open=True)
    dev2: PtyDevice | None = None
    try:
        for f in before:
            dev1.write(encode_frame(f))
        wait_for(lambda: sink.count() == len(before), "frames before the unplug")

        dev1.unplug()  # the old node disappears; the symlink now dangles
        wait_for(lambda: reader.stats.disconnects == 1, "the loss to be noticed")
        wait_for(lambda: reader.stats.open_failures >= 2, "retries against no device")
        assert not reader.connected

        dev2 = PtyDevice()  # replug: a new node behind the same stable path
        point(link, dev2.path)
        # The DSK streams from the moment it is plugged in, whether the port is open or not.
        it = iter(during)
        while reader.stats.reconnects == 0:
            frame = next(it, None)
            assert frame is not None, "no reconnect while the DSK sent 300 frames"
            dev2.write(encode_frame(frame))
            time.sleep(0.002)
        after = list(it)  # everything written once the reader had the port open again
        for f in after:
            dev2.write(encode_frame(f))
        wait_for(lambda: sink.count() > 0 and sink.frames[-1] == frames[-1], "the last frame")
    finally:
        reader.stop()
        if dev2 is not None:
            dev2.unplug()
    got = sink.frames
    assert got[: len(before)] == before  # nothing lost before the unplug
    resumed = got[len(before) :]
    lost = len(during) - len(resumed)
    # Every frame written after the replug arrives: those sent before the reader reopened
    # the port (kept, not flushed, by the open) and those after.
    assert len(after) < len(during)  # some frames really went out before the reopen
    assert resumed == during, f"{lost} frames lost"
    assert reader.stats.reconnects == 1 and reader.stats.connects == 2
    lost_logs = [r for r in caplog.records if "lost" in r.getMessage()]
    assert len(lost_logs) == 1  # logged once, however many retries


def test_repointed_path_is_followed_while_the_old_device_is_silent(link: Path) -> None:
    dev1, dev2 = PtyDevice(), PtyDevice()
    point(link, dev1.path)
    sink = Collector()
    frames = sim_frames(40)
    reader = make_reader(link, sink, silence_timeout_s=None).start(require_open=True)
    try:
        dev1.write(encode_frame(frames[0]))
        wait_for(lambda: sink.count() == 1, "the first frame")
        point(link, dev2.path)  # dev1 stays open, just silent: only the path tells
        wait_for(lambda: reader.stats.reconnects == 1, "the switch to the new device")
        for f in frames[1:]:
            dev2.write(encode_frame(f))
        wait_for(lambda: sink.count() == len(frames), "all frames")
    finally:
        reader.stop()
        dev1.unplug()
        dev2.unplug()
    assert sink.frames == frames
    assert reader.stats.path_changes == 1 and reader.stats.errors == 0


def test_silent_line_is_reopened(link: Path) -> None:
    dev = PtyDevice()
    point(link, dev.path)
    sink = Collector()
    frames = sim_frames(20)
    reader = make_reader(link, sink, silence_timeout_s=0.1).start(require_open=True)
    try:
        wait_for(lambda: reader.stats.reconnects >= 1, "a reopen after silence")
        connects = reader.stats.connects
        wait_for(lambda: reader.stats.connects > connects, "one more reopen")  # it keeps trying
        # The reader keeps reopening the silent port; frames written meanwhile (even during
        # a reopen) all arrive, since the open does not flush the input.
        for f in frames:
            dev.write(encode_frame(f))
            time.sleep(0.01)
        wait_for(lambda: sink.count() == len(frames), "frames after the silence")
    finally:
        reader.stop()
        dev.unplug()
    assert reader.stats.silence_timeouts >= 2
    assert sink.frames == frames


def test_open_failure_is_a_dsk_link_error(tmp_path: Path) -> None:
    reader = SerialReader(str(tmp_path / "no-such-tty"), lambda e: None)
    with pytest.raises(DskLinkError, match="cannot open") as info:
        reader.start(require_open=True)
    assert isinstance(info.value.__cause__, serial.SerialException)
    assert not reader.running


def test_starts_without_the_device_and_waits_for_it(link: Path) -> None:
    sink = Collector()
    reader = make_reader(link, sink).start()  # nothing at the path yet
    dev = PtyDevice()
    try:
        wait_for(lambda: reader.stats.open_failures >= 1, "a failed open")
        point(link, dev.path)
        assert reader.wait_connected(DEADLINE_S)
        frame = sim_frames(1)[0]
        dev.write(encode_frame(frame))
        wait_for(lambda: sink.count() == 1, "the frame")
    finally:
        reader.stop()
        dev.unplug()
    assert sink.frames == [frame]


def test_full_queue_drops_and_counts(link: Path) -> None:
    dev = PtyDevice()
    point(link, dev.path)
    reader = SerialReader(str(link), queue_size=1, read_timeout_s=0.02).start(require_open=True)
    try:
        for i in range(3):
            dev.write(b"chunk %d\n" % i)
            wait_for(lambda i=i: reader.stats.chunks + reader.stats.dropped_chunks > i, "a chunk")
    finally:
        reader.stop()
        dev.unplug()
    assert reader.queue is not None and reader.queue.qsize() == 1
    assert reader.stats.dropped_chunks == 2
    assert reader.stats.dropped_bytes == 2 * len(b"chunk 0\n")


def test_works_with_a_pyserial_url() -> None:
    got: list[DskBytes] = []
    reader = SerialReader("loop://", got.append, read_timeout_s=0.02).start(require_open=True)
    try:
        wait_for(lambda: reader.connected, "open")
        reader._ser.write(b"$ENC,1,20,0,0*7B\r\n")  # loop:// echoes what is written
        wait_for(lambda: sum(len(e.data) for e in got) == 18, "the echo")
    finally:
        reader.stop()
    assert b"".join(e.data for e in got) == b"$ENC,1,20,0,0*7B\r\n"
