"""haskond.config: TOML + environment + flags -> Config; errors name the key and what is allowed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from haskond.config import (
    Config,
    changed_keys,
    parse_config,
    parse_mqtt_url,
    to_dict,
)
from haskond.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "systemd" / "haskond.toml"
MINIMAL = '[map]\nfile = "/srv/map.json"\n'


def test_defaults_need_only_a_map() -> None:
    cfg = parse_config(MINIMAL)
    assert cfg.map.file == "/srv/map.json"
    assert cfg == Config(map=cfg.map)  # everything else is the documented default
    assert cfg.robot.id == "robot1" and cfg.serial.port == "/dev/ttyUSB0"
    assert cfg.mqtt.endpoint.host == "127.0.0.1" and cfg.mqtt.endpoint.port == 1883
    assert cfg.state.dir == "/var/lib/haskond"


def test_flags_alone_make_a_config() -> None:
    cfg = parse_config("", {}, {"map.file": "m.json", "serial.port": "/dev/dsk", "robot.id": "r7"})
    assert (cfg.map.file, cfg.serial.port, cfg.robot.id) == ("m.json", "/dev/dsk", "r7")


def test_precedence_flags_over_env_over_file() -> None:
    text = MINIMAL + '[robot]\nid = "file"\n[mqtt]\nqos = 0\npose_rate_hz = 2.0\n'
    env = {"HASKOND_ROBOT_ID": "env", "HASKOND_MQTT_QOS": "1", "PATH": "/bin"}
    cfg = parse_config(text, env, {"robot.id": "flag", "serial.port": None})
    assert cfg.robot.id == "flag"  # flag > env
    assert cfg.mqtt.qos == 1  # env (text, converted) > file
    assert cfg.mqtt.pose_rate_hz == 2.0  # file > default
    assert cfg.serial.port == "/dev/ttyUSB0"  # a None flag is "not given"


def test_filter_options_are_checked_against_the_filter() -> None:
    text = MINIMAL + (
        "[filter]\nparticles = 500\npaper = true\n"
        '[filter.options]\nresampling = "multinomial"\nsigma_dbm = 5\n'
        "alpha = [0.1, 0.1, 0.1, 0.1]\n"
    )
    cfg = parse_config(text)
    opts = cfg.filter.filter_options()
    assert opts == {
        "resampling": "multinomial",
        "sigma_dbm": 5.0,
        "alpha": (0.1, 0.1, 0.1, 0.1),
        "paper": True,
    }
    assert isinstance(opts["sigma_dbm"], float)


@pytest.mark.parametrize(
    ("text", "env", "needle"),
    [
        ("[mapp]\n", {}, "[mapp]: unknown section; allowed: robot, serial"),
        (MINIMAL + "[serial]\nbaud_rate = 9600\n", {}, "serial.baud_rate: unknown key; allowed"),
        (MINIMAL + "[serial]\nbaud = -1\n", {}, "serial.baud: -1 must be > 0"),
        (MINIMAL + '[serial]\nbaud = "fast"\n', {}, "serial.baud: 'fast' is not an integer"),
        (MINIMAL + "[mqtt]\nqos = 3\n", {}, "mqtt.qos: 3 is not one of 0, 1, 2"),
        (MINIMAL + '[wifi]\nmode = "active"\n', {}, "wifi.mode: 'active' is not one of"),
        (MINIMAL + "[wifi]\nscan_interval_s = 0.01\n", {}, "wifi.scan_interval_s: 0.01 must be >="),
        (MINIMAL + "[filter.options]\nsigma = 3\n", {}, "filter.options.sigma: unknown option"),
        (
            MINIMAL + '[filter.options]\nmodel = "knn"\n',
            {},
            "filter.options.model: 'knn' is not one of 'nearest', 'interpolated'",
        ),
        (MINIMAL + '[robot]\nid = "a/b"\n', {}, "robot.id: 'a/b' must be"),
        (MINIMAL + "[robot]\nwheel_base_m = 0\n", {}, "robot.wheel_base_m: 0.0 must be > 0"),
        ("", {}, "map: give exactly one radio map source"),
        ('[map]\nfile = "a"\nmongo_uri = "mongodb://x"\n', {}, "exactly one radio map source"),
        (MINIMAL + '[mqtt]\nurl = "http://broker"\n', {}, "mqtt.url: 'http://broker' is not"),
        (MINIMAL + '[mqtt]\ncert_file = "c.pem"\n', {}, "cert_file and mqtt.key_file go together"),
        (MINIMAL, {"HASKOND_SERIAL_BAUD": "x"}, "serial.baud: 'x' is not an integer"),
        (MINIMAL, {"HASKOND_SERIAL_SPEED": "1"}, "serial.speed: unknown key (environment"),
        (MINIMAL, {"HASKOND_NOPE": "1"}, "HASKOND_NOPE: unknown variable"),
        (MINIMAL, {"HASKOND_MQTT_PARTICLES": "maybe"}, "mqtt.particles: 'maybe' is not true"),
        ("[robot]\n  id = \n", {}, "not valid TOML"),
    ],
)
def test_bad_input_names_the_key_and_the_allowed_values(
    text: str, env: dict[str, str], needle: str
) -> None:
    with pytest.raises(ConfigError) as err:
        parse_config(text, env, name="robot.toml")
    assert needle in str(err.value)
    assert str(err.value).startswith(("robot.toml: ", "HASKOND_"))


def test_mqtt_urls() -> None:
    ep = parse_mqtt_url("mqtts://haskond@broker.lan")
    assert (ep.tls, ep.host, ep.port, ep.username) == (True, "broker.lan", 8883, "haskond")
    ep = parse_mqtt_url("mqtt://[::1]:1884")
    assert (ep.tls, ep.host, ep.port) == (False, "::1", 1884)
    with pytest.raises(ConfigError, match="no password in the URL"):
        parse_mqtt_url("mqtt://u:secret@host")
    with pytest.raises(ConfigError, match="port 0"):
        parse_mqtt_url("mqtt://host:0")
    cfg = parse_config(MINIMAL + '[mqtt]\nurl = "mqtt://a@h"\nusername = "b"\n')
    assert cfg.mqtt.endpoint.username == "b"


def test_changed_keys_split_reloadable_from_restart() -> None:
    old = parse_config(MINIMAL)
    new = parse_config(
        '[map]\nfile = "/srv/other.json"\n[mqtt]\npose_rate_hz = 1.0\n[serial]\nbaud = 9600\n'
    )
    reload, restart = changed_keys(old, new)
    assert reload == ["map.file", "mqtt.pose_rate_hz"]
    assert restart == ["serial.baud"]


def test_example_config_is_valid_and_documented() -> None:
    cfg = parse_config(EXAMPLE.read_text(), {}, name=str(EXAMPLE))
    assert cfg.state.dir == "/var/lib/haskond"
    doc = (ROOT / "docs" / "config.md").read_text()
    for sec, values in to_dict(cfg).items():
        assert f"[{sec}]" in doc, sec
        for key in values:
            assert f"`{key}`" in doc, f"{sec}.{key} not in docs/config.md"


def test_config_check_command(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text(MINIMAL)
    bad = tmp_path / "bad.toml"
    bad.write_text(MINIMAL + "[mqtt]\nqos = 5\n")
    run = [sys.executable, "-m", "haskond", "config", "check"]
    ok = subprocess.run([*run, str(good)], capture_output=True, text=True, check=False)
    assert ok.returncode == 0 and "ok" in ok.stdout
    shown = subprocess.run([*run, "--show", str(good)], capture_output=True, text=True, check=False)
    assert '"file": "/srv/map.json"' in shown.stdout
    no = subprocess.run([*run, str(bad)], capture_output=True, text=True, check=False)
    assert no.returncode == 2
    assert "mqtt.qos: 5 is not one of 0, 1, 2" in no.stderr


def test_scan_handling_keys() -> None:
    """``filter.lag_compensation`` / ``filter.skip_stale``: on by default, off from the file
    or the environment, anything but a boolean refused naming the key."""
    assert (
        parse_config(MINIMAL).filter.lag_compensation,
        parse_config(MINIMAL).filter.skip_stale,
    ) == (True, True)
    cfg = parse_config(MINIMAL + "[filter]\nlag_compensation = false\n")
    assert (cfg.filter.lag_compensation, cfg.filter.skip_stale) == (False, True)
    cfg = parse_config(MINIMAL, {"HASKOND_FILTER_SKIP_STALE": "off"})
    assert (cfg.filter.lag_compensation, cfg.filter.skip_stale) == (True, False)
    with pytest.raises(ConfigError, match=r"filter\.skip_stale: 1 is not true or false"):
        parse_config(MINIMAL + "[filter]\nskip_stale = 1\n")


def test_shared_value_helpers() -> None:
    """The one ``--since`` parser (haskond map build, konsens aps estimate) and the MongoDB
    URI helpers (haskond.mapstore, sensdug.apstore)."""
    from haskond.configspec import mongo_timeout_options, redact_uri, unix_time

    assert unix_time("1700000000.5") == 1700000000.5
    assert unix_time("2026-12-15T00:00:00") == unix_time("2026-12-15T01:00:00+01:00")
    for bad in ("yesterday", "nan", "inf"):
        with pytest.raises(ValueError, match="not "):
            unix_time(bad)
    assert redact_uri("mongodb://u:secret@h:27017/db") == "mongodb://u:***@h:27017/db"
    assert redact_uri("mongodb://h:27017") == "mongodb://h:27017"
    assert mongo_timeout_options("mongodb://h", 2.5) == {
        "serverSelectionTimeoutMS": 2500,
        "connectTimeoutMS": 2500,
    }
    assert mongo_timeout_options("mongodb://h/?serverSelectionTimeoutMS=9", 2.5) == {
        "connectTimeoutMS": 2500
    }
