"""``haskond view`` and the ``--view`` / ``--bag`` outputs of ``haskond replay``
(``docs/view.md``): a command-line front end, so it prints.

Hooks for ``haskond/cli.py``: :func:`add_parser` + :func:`run` (the ``view`` command),
:func:`add_replay_flags` (the replay's flags) and :func:`replay_outputs` (what the replay
loop feeds each pose record, then :meth:`ReplayOutputs.finish`).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from haskond import jsontext

if TYPE_CHECKING:
    from haskond.core import Localizer, PoseRecord
    from haskond.radiomap import RadioMap
    from haskond.view.server import ViewServer
    from haskond.view.state import FloorPlan

DEFAULT_LISTEN = "127.0.0.1:8080"
REPLAY_ROBOT = "replay"
REPLAY_PARTICLES = 300
"""Particles of the replay's filter sent to the page per pose (every k-th)."""
LOOPBACK = ("127.0.0.1", "::1", "localhost")


class ViewSetupError(Exception):
    """A flag or file the view cannot use; the text is the one-line message."""


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT``; port 0: any free port) -> ``(host, port)``."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ViewSetupError(f"--listen: expected HOST:PORT, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return host, int(port)


def _add_listen_flags(p: argparse.ArgumentParser, *, listen_default: str | None) -> None:
    p.add_argument(
        "--listen",
        default=listen_default,
        metavar="HOST:PORT",
        help=f"where the page is served (default {DEFAULT_LISTEN}: this machine only; "
        "0.0.0.0:PORT for the network, then better with --http-password-file and TLS)",
    )
    p.add_argument(
        "--http-password-file",
        metavar="FILE",
        help="require this password (first line; HTTP Basic, any user name; default: none)",
    )
    p.add_argument(
        "--tls-cert",
        metavar="FILE",
        help="serve https with this certificate (PEM; default: plain http)",
    )
    p.add_argument("--tls-key", metavar="FILE", help="its private key (PEM; default: in the cert)")
    p.add_argument(
        "--trail", type=int, default=200, metavar="N", help="poses in each trail (default 200)"
    )


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``haskond view``."""
    v = sub.add_parser(
        "view",
        help="a web page with the map and every robot's pose, live from MQTT",
        description="Subscribe to rfkon/<robot>/pose, /status and /particles and serve a "
        "page (plain HTML, canvas, Server-Sent Events; nothing from the internet) with the "
        "map, each robot's pose, 95 %% ellipse, trail and state (docs/view.md).",
    )
    v.add_argument(
        "--mqtt",
        required=True,
        metavar="URL",
        help="the broker: mqtt://[user@]host[:port] or mqtts://… (no default)",
    )
    src = v.add_mutually_exclusive_group()
    src.add_argument(
        "--map",
        metavar="FILE",
        help="radio map JSON file (landmarks, bounds; default: no map, poses only)",
    )
    src.add_argument(
        "--mongo", metavar="URI", help="build the map from KONSENS' MongoDB (default: --map)"
    )
    v.add_argument("--db", metavar="NAME", help="MongoDB database for --mongo (default rfkon)")
    v.add_argument(
        "--aps", metavar="FILE", help="AP positions of `konsens aps estimate` (default: none shown)"
    )
    v.add_argument(
        "--floorplan",
        metavar="FILE",
        help="floor-plan registration JSON {image, px_per_m, origin_px} (docs/view.md); "
        "default: the map's own 'floorplan' entry, if any",
    )
    v.add_argument(
        "--robot",
        action="extend",
        nargs="+",
        default=[],
        metavar="ID",
        help="show only these robots (default: all)",
    )
    v.add_argument(
        "--password-file", metavar="FILE", help="MQTT broker password (first line; default: none)"
    )
    v.add_argument(
        "--ca-file", metavar="FILE", help="CA bundle for mqtts:// (default: the system's)"
    )
    v.add_argument(
        "--allow-initialpose",
        action="store_true",
        help="let the page publish rfkon/<robot>/initialpose (after a confirmation; default: off)",
    )
    _add_listen_flags(v, listen_default=DEFAULT_LISTEN)
    v.set_defaults(func=run)


def add_replay_flags(r: argparse.ArgumentParser) -> None:
    """The replay's ``--view``, ``--listen`` ... and ``--bag DIR`` flags."""
    g = r.add_argument_group("outputs for viewers (docs/view.md)")
    g.add_argument(
        "--view",
        action="store_true",
        help="serve the replay as the view's web page (with the truth when the log has it); "
        "after the replay the page stays up until Ctrl-C (default: off)",
    )
    g.add_argument(
        "--bag",
        metavar="DIR",
        help="also write the replay as a ROS 2 bag (MCAP) for rviz2 / Foxglove; needs "
        "pip install 'rfkon[ros]' (default: no bag)",
    )
    _add_listen_flags(g, listen_default=None)  # type: ignore[arg-type]


# -------------------------------------------------------------------------- shared set-up


def _read_json(path: str, what: str) -> Any:
    try:
        return jsontext.decode(Path(path).read_bytes())
    except (OSError, jsontext.JsonTextError) as err:
        raise ViewSetupError(f"{what} {path}: cannot read: {err}") from None


def _floorplan(path: str, doc: Any) -> tuple[FloorPlan, str]:
    from haskond.view.state import FloorPlan

    try:
        plan = FloorPlan.from_doc(doc)
    except ValueError as err:
        raise ViewSetupError(f"{path}: {err}") from None
    image = Path(path).parent / plan.image
    if not image.is_file():
        raise ViewSetupError(f"{path}: floor-plan image {image} not found")
    return plan, str(image)


def _settings(args: argparse.Namespace, radio_map: RadioMap | None, raw_map: Any) -> Any:
    from haskond.errors import HaskondError
    from haskond.mqtt import read_secret
    from haskond.view.server import ViewSettings
    from haskond.view.state import aps_layer, map_layer

    host, port = parse_listen(args.listen or DEFAULT_LISTEN)
    password = None
    if args.http_password_file:
        try:
            password = read_secret(args.http_password_file)
        except HaskondError as err:
            msg = str(err).replace("mqtt.password_file", "--http-password-file")
            raise ViewSetupError(msg) from None
        if not password:
            raise ViewSetupError(f"--http-password-file {args.http_password_file} is empty")
    if args.tls_key and not args.tls_cert:
        raise ViewSetupError("--tls-key needs --tls-cert")
    if args.trail < 1:
        raise ViewSetupError("--trail must be >= 1")
    plan, image = None, ""
    if getattr(args, "floorplan", None):
        plan, image = _floorplan(args.floorplan, _read_json(args.floorplan, "--floorplan"))
    elif isinstance(raw_map, dict) and "floorplan" in raw_map:
        plan, image = _floorplan(args.map, raw_map["floorplan"])
    aps: list[dict[str, Any]] = []
    if getattr(args, "aps", None):
        try:
            aps = aps_layer(_read_json(args.aps, "--aps"))
        except ValueError as err:
            raise ViewSetupError(f"--aps {args.aps}: {err}") from None
    bounds = None
    landmarks: list[tuple[float, float]] = []
    if radio_map is not None:
        bounds = tuple(float(v) for v in radio_map.bounds)
        landmarks = [(float(x), float(y)) for x, y in radio_map.positions]
    allow = bool(getattr(args, "allow_initialpose", False))
    title = (
        "haskond view" if radio_map is None else f"haskond view: {radio_map.n_landmarks} landmarks"
    )
    return ViewSettings(
        host=host,
        port=port,
        password=password,
        tls_cert=args.tls_cert or "",
        tls_key=args.tls_key or "",
        allow_initialpose=allow,
        map_layer=map_layer(
            bounds,  # type: ignore[arg-type]
            landmarks,
            aps,
            plan,
            allow_initialpose=allow,
            title=title,
        ),
        floorplan_file=image,
    )


def _open_server(settings: Any, state: Any) -> ViewServer:
    import ssl

    from haskond.view.server import ViewServer

    try:
        return ViewServer(settings, state)
    except ssl.SSLError as err:
        raise ViewSetupError(f"--tls-cert/--tls-key: {err}") from None
    except OSError as err:
        raise ViewSetupError(
            f"cannot listen on {settings.host}:{settings.port}: {err.strerror or err}"
        ) from None


def _announce(command: str, server: ViewServer) -> None:
    host = server.settings.host
    print(f"haskond {command}: the view is at {server.url} (Ctrl-C to stop)", file=sys.stderr)
    if host not in LOOPBACK and server.settings.password is None:
        print(
            f"haskond {command}: warning: listening on {host} without a password "
            "(--http-password-file): anyone who can reach it sees the robots",
            file=sys.stderr,
        )


def _wait_for_signal() -> None:
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not stop.wait(0.5):
        pass


# -------------------------------------------------------------------------- haskond view


def run(args: argparse.Namespace) -> int:
    """``haskond view``: returns the exit status (2: bad flags or files)."""
    import os

    from haskond.config import parse_mqtt_url
    from haskond.errors import HaskondError
    from haskond.mqtt import MqttLink, Topics, read_secret
    from haskond.view.state import ViewState

    try:
        endpoint = parse_mqtt_url(args.mqtt, key="--mqtt")
        mqtt_password = read_secret(args.password_file) if args.password_file else None
        radio_map, raw = None, None
        if args.map:
            from haskond.radiomap import RadioMap

            radio_map = RadioMap.load(args.map)
            raw = _read_json(args.map, "--map")
        elif args.mongo:
            from haskond.mapbuild import DEFAULT_DB
            from haskond.mapstore import load_radio_map

            radio_map = load_radio_map(args.mongo, args.db or DEFAULT_DB)
        settings = _settings(args, radio_map, raw)
        robots = tuple(dict.fromkeys(args.robot))
        state = ViewState(trail_len=args.trail, robots=robots)
        server = _open_server(settings, state)
        subs: list[tuple[str, int]] = []
        for robot in robots or ("+",):
            t = Topics.of(robot)
            subs += [(t.pose, 0), (t.status, 1), (t.particles, 0)]
        server.link = MqttLink(
            endpoint,
            client_id=f"haskond-view-{os.getpid()}",
            password=mqtt_password,
            ca_file=args.ca_file or "",
            subscriptions=tuple(subs),
            on_message=server.on_mqtt,
        )
    except (HaskondError, ViewSetupError, OSError) as err:
        print(f"haskond view: error: {err}", file=sys.stderr)
        return 2
    server.start()
    _announce("view", server)
    try:
        _wait_for_signal()
    finally:
        server.stop()
    return 0


# -------------------------------------------------------------------------- replay outputs


class ReplayOutputs:
    """What ``haskond replay --view / --bag`` does with each pose record."""

    def __init__(self, server: ViewServer | None, bag: Any, robot: str = REPLAY_ROBOT) -> None:
        self.server = server
        self.bag = bag
        self.robot = robot
        self._seq = 0
        self._was_converged = False

    def add(self, rec: PoseRecord, localizer: Localizer) -> None:
        """One record of the replay, with the localizer that made it (its particles)."""
        self._seq += 1
        if self.bag is not None:
            self.bag.add(rec, localizer)
        if self.server is None:
            return
        from haskond.view.state import PoseFix

        p = rec.pose
        if p.converged:
            self._was_converged = True
        loc = "converged" if p.converged else "lost" if self._was_converged else "global"
        fix = PoseFix(
            stamp=rec.t_s,
            x=float(p.x),
            y=float(p.y),
            theta=math.remainder(float(p.theta), 2 * math.pi),
            cov=tuple(float(v) for v in p.cov.reshape(-1)),
            localization=loc,
            scan_age_s=None if rec.t_meas_s is None else max(0.0, rec.t_s - rec.t_meas_s),
            seq=self._seq,
            truth=rec.truth,
        )
        hub = self.server.hub
        hub.add_pose(self.robot, fix, time.monotonic())
        parts = localizer.filter.particles
        step = max(1, math.ceil(len(parts) / REPLAY_PARTICLES))
        xs = [round(float(v), 3) for v in parts[::step, 0]]
        ys = [round(float(v), 3) for v in parts[::step, 1]]
        hub.add_particles(self.robot, xs, ys)

    def finish(self, log_path: str) -> int:
        """After the replay: write the bag; keep the page up until Ctrl-C. Exit status."""
        status = 0
        if self.bag is not None:
            from haskond.rosbag import BagError

            try:
                info = self.bag.write(log_path)
            except BagError as err:
                print(f"haskond replay: error: {err}", file=sys.stderr)
                status = 1
            else:
                print(f"haskond replay: {info}", file=sys.stderr)
        if self.server is not None:
            print(
                f"haskond replay: replay done; the view stays at {self.server.url} until Ctrl-C",
                file=sys.stderr,
            )
            try:
                _wait_for_signal()
            finally:
                self.server.stop()
        return status


def replay_outputs(args: argparse.Namespace, radio_map: RadioMap) -> ReplayOutputs | None:
    """The replay's outputs from its flags (None when there are none); ViewSetupError."""
    if args.listen is not None and not args.view:
        raise ViewSetupError("--listen needs --view")
    if not args.view and not args.bag:
        return None
    bag = None
    if args.bag:
        from haskond.rosbag import BagError, BagRecorder

        try:
            bag = BagRecorder(args.bag, radio_map)
        except BagError as err:
            raise ViewSetupError(str(err)) from None
    server = None
    if args.view:
        from haskond.view.state import ViewState

        server = _open_server(_settings(args, radio_map, None), ViewState(trail_len=args.trail))
        server.start()
        _announce("replay", server)
    return ReplayOutputs(server, bag)
