"""haskond.mqtt against a real Mosquitto: publish, last will, broker down at start, auth, TLS."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from realparts_mqtt import Subscriber, mosquitto, wait_for  # noqa: F401 - fixture

from bench.livesim import Mosquitto, free_port, mosquitto_path
from haskond.config import MqttEndpoint, parse_mqtt_url
from haskond.errors import ConfigError
from haskond.mqtt import Inbound, MqttLink, Topics, Will, read_secret

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(60)


def link(port: int, **kw: object) -> MqttLink:
    return MqttLink(
        MqttEndpoint(False, "127.0.0.1", port),
        client_id=str(kw.pop("client_id", "t")),
        reconnect_min_s=0.1,
        reconnect_max_s=0.5,
        **kw,  # type: ignore[arg-type]
    )


def test_topics() -> None:
    t = Topics.of("r1")
    assert (t.pose, t.status, t.particles, t.initialpose) == (
        "rfkon/r1/pose",
        "rfkon/r1/status",
        "rfkon/r1/particles",
        "rfkon/r1/initialpose",
    )


def test_publish_and_receive(mosquitto: Mosquitto) -> None:  # noqa: F811
    sub = Subscriber(mosquitto.port, ["rfkon/#"])
    got: list[tuple[str, bytes]] = []
    a = link(
        mosquitto.port,
        subscriptions=(("rfkon/r1/initialpose", 1),),
        on_message=lambda t, p: got.append((t, p)),
    )
    a.start()
    try:
        assert a.wait_connected(10)
        assert sub.wait_for(lambda: sub.connects, "subscriber")
        assert sub.wait_for(a.service, "the first service() after connect")
        assert not a.service()  # once per connect
        assert a.publish("rfkon/r1/pose", '{"x":1}', qos=1)
        sub.wait_for(lambda: sub.json_of("/pose"), "the pose")
        assert sub.json_of("/pose") == [{"x": 1}]
        sub.client.publish("rfkon/r1/initialpose", b'{"x":2}', qos=1)
        sub.wait_for(lambda: got, "the initial pose handed off")
        assert got == [("rfkon/r1/initialpose", b'{"x":2}')]
    finally:
        assert a.stop(("rfkon/r1/status", '{"state":"offline"}'))  # acked by the broker
        sub.close()
    late = Subscriber(mosquitto.port, ["rfkon/r1/status"])
    try:
        msgs = late.wait_for(lambda: late.messages, "the retained offline status")
        assert msgs[0][3] is True and json.loads(msgs[0][2]) == {"state": "offline"}
    finally:
        late.close()


def test_a_failing_callback_never_stops_the_link(mosquitto: Mosquitto) -> None:  # noqa: F811
    """An exception in a handler is counted and logged; paho's network thread goes on (an
    exception raised into paho ends it: no more messages, no more reconnects)."""
    got: list[Inbound] = []

    def handler(msg: Inbound) -> None:
        if msg.payload == b"boom":
            raise OverflowError("int too large to convert to float")
        got.append(msg)

    a = link(mosquitto.port, subscriptions=(("rfkon/r1/initialpose", 1),), on_inbound=handler)
    sub = Subscriber(mosquitto.port, [])
    a.start()
    try:
        assert a.wait_connected(10)
        wait_for(a.service, "subscribed")
        wait_for(lambda: sub.connects, "the sender")

        def subscribed() -> bool:  # until the broker has the subscription: probes
            sub.client.publish("rfkon/r1/initialpose", b"probe", qos=1)
            time.sleep(0.05)
            return bool(got)

        wait_for(subscribed, "the subscription in place")
        got.clear()
        for payload in (b"boom", b"boom", b"ok"):
            sub.client.publish("rfkon/r1/initialpose", payload, qos=1)
        wait_for(lambda: [m for m in got if m.payload == b"ok"], "the message after the failures")
        assert got[-1].payload == b"ok" and got[-1].retained is False
        assert a.stats.callback_errors == 2 and a.connected
    finally:
        a.stop()
        sub.close()


def test_last_will_on_a_crash(mosquitto: Mosquitto, tmp_path: Path) -> None:  # noqa: F811
    script = textwrap.dedent(
        f"""
        import os, sys
        sys.path.insert(0, {str(ROOT)!r})
        from haskond.config import MqttEndpoint
        from haskond.mqtt import MqttLink, Will
        will = Will("rfkon/c/status", '{{"state":"offline","reason":"connection lost"}}')
        a = MqttLink(MqttEndpoint(False, "127.0.0.1", {mosquitto.port}), client_id="crash",
                     will=will)
        a.start()
        assert a.wait_connected(10)
        a.publish("rfkon/c/status", '{{"state":"online"}}', qos=1, retain=True)
        import time; time.sleep(0.3)
        os._exit(0)  # no DISCONNECT: the broker sends the will
        """
    )
    sub = Subscriber(mosquitto.port, ["rfkon/c/status"])
    try:
        subprocess.run([sys.executable, "-c", script], check=True, timeout=30)
        states = sub.wait_for(
            lambda: (
                [m["state"] for m in sub.json_of("/status")][-1:] == ["offline"]
                and sub.json_of("/status")
            ),
            "the will",
        )
        assert states[-1]["reason"] == "connection lost"
    finally:
        sub.close()
    # a subscriber that joins later gets the will at once, retained
    late = Subscriber(mosquitto.port, ["rfkon/c/status"])
    try:
        msgs = late.wait_for(lambda: late.messages, "the retained will")
        assert msgs[0][3] is True and json.loads(msgs[0][2])["state"] == "offline"
    finally:
        late.close()


def test_broker_down_at_start_then_up(tmp_path: Path) -> None:
    if mosquitto_path() is None:
        pytest.skip("mosquitto not installed")
    port = free_port()
    a = link(port).start()
    broker = Mosquitto(tmp_path / "b", port)
    try:
        assert not a.connected
        assert not a.publish("rfkon/r/pose", "{}")  # refused, not queued
        assert a.stats.not_connected == 1
        broker.start()
        assert a.wait_connected(15)
        assert a.service()  # the owner learns it must publish its status again
        broker.stop()
        wait_for(lambda: not a.connected, "disconnect")
        assert not a.service()
        broker.start()
        assert a.wait_connected(15)
        assert a.service()
        assert a.stats.connects == 2 and a.stats.disconnects >= 1
    finally:
        a.stop()
        broker.stop()


def test_username_password(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    if mosquitto_path() is None or shutil.which("mosquitto_passwd") is None:
        pytest.skip("mosquitto / mosquitto_passwd not installed")
    pw = tmp_path / "passwd"
    subprocess.run(["mosquitto_passwd", "-c", "-b", str(pw), "robot", "s3cret-pw"], check=True)
    pw.chmod(0o600)
    broker = Mosquitto(tmp_path / "b", extra_conf="")
    conf = broker.conf.read_text().replace("allow_anonymous true", "allow_anonymous false")
    broker.conf.write_text(conf + f"password_file {pw}\n")
    broker.start()
    secret = tmp_path / "secret"
    secret.write_text("s3cret-pw\n")
    good = bad = None
    try:
        with caplog.at_level(logging.DEBUG):
            good = MqttLink(
                parse_mqtt_url(f"mqtt://robot@127.0.0.1:{broker.port}"),
                client_id="good",
                password=read_secret(str(secret)),
            ).start()
            assert good.wait_connected(10)
            bad = MqttLink(
                parse_mqtt_url(f"mqtt://robot@127.0.0.1:{broker.port}"),
                client_id="bad",
                password="wrong",
                reconnect_min_s=0.2,
                reconnect_max_s=0.5,
            ).start()
            wait_for(lambda: bad.stats.refused, "refusal")
            assert not bad.connected
        assert "s3cret-pw" not in caplog.text
        assert any("refused" in r.message for r in caplog.records)
    finally:
        for c in (good, bad):
            if c is not None:
                c.stop()
        broker.stop()
    with pytest.raises(ConfigError, match=r"mqtt\.password_file"):
        read_secret(str(tmp_path / "missing"))


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def test_tls_with_ca_and_client_certificate(tmp_path: Path) -> None:
    if mosquitto_path() is None or shutil.which("openssl") is None:
        pytest.skip("mosquitto / openssl not installed")
    d = tmp_path
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=test-ca",
             "-keyout", str(d / "ca.key"), "-out", str(d / "ca.pem"))  # fmt: skip
    for name, cn in (("server", "127.0.0.1"), ("client", "robot1")):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={cn}",
                 "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.csr"))  # fmt: skip
        ext = d / f"{name}.ext"
        ext.write_text("subjectAltName=IP:127.0.0.1\n" if name == "server" else "")
        _openssl("x509", "-req", "-in", str(d / f"{name}.csr"), "-CA", str(d / "ca.pem"),
                 "-CAkey", str(d / "ca.key"), "-CAcreateserial", "-days", "2",
                 "-extfile", str(ext), "-out", str(d / f"{name}.pem"))  # fmt: skip
    broker = Mosquitto(d / "b")
    conf = broker.conf.read_text()
    broker.conf.write_text(
        conf
        + f"cafile {d / 'ca.pem'}\ncertfile {d / 'server.pem'}\nkeyfile {d / 'server.key'}\n"
        + "require_certificate true\n"
    )
    broker.start()
    ok = MqttLink(
        parse_mqtt_url(f"mqtts://127.0.0.1:{broker.port}"),
        client_id="tls",
        ca_file=str(d / "ca.pem"),
        cert_file=str(d / "client.pem"),
        key_file=str(d / "client.key"),
    ).start()
    no_cert = MqttLink(
        parse_mqtt_url(f"mqtts://127.0.0.1:{broker.port}"),
        client_id="tls2",
        ca_file=str(d / "ca.pem"),
        reconnect_min_s=0.2,
        reconnect_max_s=0.5,
    ).start()
    try:
        assert ok.wait_connected(15)
        assert ok.publish("rfkon/t/pose", "{}", qos=1)
        assert not no_cert.wait_connected(1.5)  # the broker demands a client certificate
    finally:
        ok.stop()
        no_cert.stop()
        broker.stop()
    with pytest.raises(ConfigError, match="need an mqtts:// URL"):
        MqttLink(MqttEndpoint(False, "h", 1), client_id="x", ca_file=str(d / "ca.pem"))
    assert Will("t", "p").qos == 1


def test_haskond_listen_prints_poses_and_availability(mosquitto: Mosquitto) -> None:  # noqa: F811
    pub = link(mosquitto.port, client_id="pub").start()
    assert pub.wait_connected(10)
    pose = {
        "stamp": 1797292686.25, "robot": "r9", "frame_id": "map", "x": 1.5, "y": 2.25,
        "theta": 0.5, "cov": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01], "converged": True,
        "localization": "converged", "ess": 500.0, "scan_age_s": 0.1,
    }  # fmt: skip
    out = {}
    for mode in ("--json", None):
        argv = [sys.executable, "-m", "haskond", "listen", "--mqtt", mosquitto.url]
        argv += ["--robot", "r9", "--count", "2"] + ([mode] if mode else [])
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            pub.publish("rfkon/r9/status", '{"state":"online","robot":"r9"}', qos=1, retain=True)
            # publish until the listener has subscribed and counted two poses
            wait_for(
                lambda p=proc: (
                    pub.publish("rfkon/r9/pose", json.dumps(pose), qos=1) and p.poll() is not None
                ),
                "haskond listen to exit after --count poses",
            )
            stdout, stderr = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, stderr
        out[mode] = stdout.splitlines()
    js = out["--json"]
    assert json.loads(js[0]) == {"topic": "rfkon/r9/status", "state": "online", "robot": "r9"}
    assert [json.loads(line) for line in js[1:]] == [pose, pose]
    human = out[None]
    assert human[0] == "r9 is online"
    assert "x=1.50 y=2.25 m theta=0.50 rad sigma=0.14 m converged ess=500" in human[1]
    pub.stop()


def test_paho_is_imported_without_dnspython_which_stays_importable() -> None:
    # pymongo installs dnspython; paho would import it for connect_srv (unused here): about
    # 3 MB of the daemon's RSS. Hidden during paho's import only, so pymongo's SRV URIs work.
    import subprocess
    import sys

    code = (
        "import sys, haskond.mqtt, paho.mqtt.client as c\n"
        "assert 'dns' not in sys.modules, 'dns imported'\n"
        "assert c.HAVE_DNS is False\n"
        "import dns.resolver\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok", out.stderr
