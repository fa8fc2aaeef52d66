"""``haskond listen``: poses and robot availability arriving over MQTT (docs/mqtt.md).

[IO] command line: prints one line per message.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from haskond import jsontext
from haskond.cli_args import Subparsers, positive_int


def add_parser(sub: Subparsers) -> None:
    r = sub.add_parser(
        "listen",
        help="print poses arriving over MQTT (and robot availability)",
        description="Subscribe to rfkon/<robot>/pose and /status and print one line per "
        "message (docs/mqtt.md).",
    )
    r.add_argument(
        "--mqtt",
        required=True,
        metavar="URL",
        help="broker, mqtt://[user@]host[:port] or mqtts://...",
    )
    r.add_argument(
        "--robot",
        default="+",
        metavar="ID",
        help="robot id, or '+' for every robot (default: %(default)s)",
    )
    r.add_argument(
        "--json",
        action="store_true",
        help="print the messages as JSON lines (default: one readable line each)",
    )
    r.add_argument(
        "--count",
        type=positive_int,
        metavar="N",
        help="exit after N poses (default: until SIGINT/SIGTERM)",
    )
    r.add_argument(
        "--password-file",
        metavar="FILE",
        help="broker password, its first line (default: none, no password)",
    )
    r.add_argument(
        "--ca-file",
        metavar="FILE",
        help="CA bundle for mqtts:// (default: the system's)",
    )
    r.set_defaults(func=run)


def _format_pose(msg: dict[str, Any]) -> str:
    import math
    import time as _time

    cov = msg.get("cov") or [0.0] * 9
    sigma = math.sqrt(max(0.0, float(cov[0]) + float(cov[4])))
    stamp = float(msg.get("stamp", 0.0))
    when = _time.strftime("%H:%M:%S", _time.localtime(stamp)) + f".{int(stamp * 1000) % 1000:03d}"
    state = msg.get("localization") or ("converged" if msg.get("converged") else "-")
    return (
        f"{msg.get('robot')} {when} x={msg.get('x', 0.0):.2f} y={msg.get('y', 0.0):.2f} m "
        f"theta={msg.get('theta', 0.0):.2f} rad sigma={sigma:.2f} m {state} "
        f"ess={msg.get('ess', 0.0):.0f} scan_age={msg.get('scan_age_s')} s"
        + (f" floor={msg['floor']}" if msg.get("floor") is not None else "")
    )


def run(args: argparse.Namespace) -> int:
    import contextlib
    import json
    import queue
    import signal

    from haskond.config import check_robot_id, parse_mqtt_url
    from haskond.errors import HaskondError
    from haskond.mqtt import MqttLink, Topics, read_secret

    try:
        endpoint = parse_mqtt_url(args.mqtt, key="--mqtt")
        password = read_secret(args.password_file) if args.password_file else None
        topics = Topics.of(check_robot_id(args.robot, "--robot", allow_all=True))
        inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=10000)

        def on_message(topic: str, payload: bytes) -> None:
            with contextlib.suppress(queue.Full):
                inbox.put_nowait((topic, payload))

        import os

        link = MqttLink(
            endpoint,
            client_id=f"haskond-listen-{os.getpid()}",
            password=password,
            ca_file=args.ca_file or "",
            # status first: its retained availability is printed before any pose
            subscriptions=((topics.status, 1), (topics.pose, 0)),
            on_message=on_message,
        ).start()
    except HaskondError as err:
        print(f"haskond listen: error: {err}", file=sys.stderr)
        return 2
    stop = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    poses = 0
    availability: dict[str, str] = {}
    try:
        while not stop:
            link.service()
            try:
                topic, payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                msg = jsontext.decode(payload)
            except jsontext.JsonTextError as err:
                print(f"haskond listen: {topic}: {err}", file=sys.stderr)
                continue
            if not isinstance(msg, dict):
                continue
            if topic.endswith("/status"):
                robot = topic.split("/")[1]
                state = str(msg.get("state"))
                if availability.get(robot) == state:
                    continue
                availability[robot] = state
                if args.json:
                    print(json.dumps({"topic": topic, **msg}, separators=(",", ":")), flush=True)
                else:
                    print(f"{robot} is {state}", flush=True)
                continue
            poses += 1
            if args.json:
                print(json.dumps(msg, separators=(",", ":")), flush=True)
            else:
                print(_format_pose(msg), flush=True)
            if args.count is not None and poses >= args.count:
                break
    finally:
        link.stop()
    return 0
