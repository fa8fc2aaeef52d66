"""haskond.config: TOML + environment + flags -> Config; errors name the key and what is allowed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from haskond.config import (
    Config,
    changed_keys,
    check_robot_id,
    parse_config,
    parse_mqtt_url,
    to_dict,
)
from haskond.errors import ConfigError
from haskond.mqtt import Topics

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "systemd" / "haskond.toml"
MINIMAL = '[map]\nfile = "/srv/map.json"\n'
MAP = ROOT / "tests" / "data" / "maps" / "paper_synthetic.json"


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
        (MINIMAL, {"HASKOND_SERIAL_SPEED": "1"}, "HASKOND_SERIAL_SPEED: serial.speed: unknown key"),
        (MINIMAL, {"HASKOND_NOPE": "1"}, "HASKOND_NOPE: unknown variable"),
        (MINIMAL, {"HASKOND_MQTT_PARTICLES": "maybe"}, "mqtt.particles: 'maybe' is not true"),
        ("[robot]\n  id = \n", {}, "not valid TOML"),
        # beyond any sense: they failed deep inside `run` (a 745 GiB particle array, a
        # 20-digit deque length, a 70,000-character host for DNS, an OS timeout overflow)
        (
            MINIMAL + "[filter]\nparticles = 100000000000\n",
            {},
            "filter.particles: 100000000000 must be <= 1000000",
        ),
        (
            MINIMAL + "[konsens]\nwindow = 99999999999999999999\n",
            {},
            "konsens.window: 99999999999999999999 must be <= 4096",
        ),
        (
            MINIMAL + f'[konsens]\nenabled = true\naddress = "{"a" * 70_000}:7447"\n',
            {},
            "is not a host name or address",
        ),
        (
            MINIMAL + '[konsens]\nenabled = true\naddress = "ho st:7447"\n',
            {},
            "konsens.address: 'ho st' is not a host",
        ),
        (
            MINIMAL + "[konsens]\nconnect_timeout_s = 1e300\n",
            {},
            "konsens.connect_timeout_s: 1e+300 must be <= 2592000",
        ),
        (
            MINIMAL + "[state]\nmax_age_s = 1e12\n",
            {},
            "state.max_age_s: 1000000000000.0 must be <= 2592000",
        ),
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
    good.write_text(f'[map]\nfile = "{MAP}"\n[state]\ndir = "{tmp_path}"\n')
    bad = tmp_path / "bad.toml"
    bad.write_text(MINIMAL + "[mqtt]\nqos = 5\n")
    run = [sys.executable, "-m", "haskond", "config", "check"]
    ok = subprocess.run([*run, str(good)], capture_output=True, text=True, check=False)
    assert ok.returncode == 0 and "ok" in ok.stdout
    shown = subprocess.run([*run, "--show", str(good)], capture_output=True, text=True, check=False)
    assert f'"file": "{MAP}"' in shown.stdout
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


# --------------------------------------------------------------------------- robot ids


@pytest.mark.parametrize("robot", ["", "a/#", "a/b", "+", "#", "r 1", "x" * 65, "r\n"])
def test_a_bad_robot_id_is_refused_everywhere(robot: str) -> None:
    """One validator: the config's robot.id, Topics.of (the daemon and listen)."""
    with pytest.raises(ConfigError, match="must be 1-64 of"):
        check_robot_id(robot)
    with pytest.raises(ConfigError, match=r"robot\.id: .* must be 1-64 of"):
        parse_config(MINIMAL + f"[robot]\nid = {robot!r}\n".replace("'", '"'))
    if robot != "+":
        with pytest.raises(ConfigError, match="must be 1-64 of"):
            Topics.of(robot)


def test_robot_ids_that_are_allowed() -> None:
    assert check_robot_id("robot-1.a_B") == "robot-1.a_B"
    assert check_robot_id("+", allow_all=True) == "+"
    assert Topics.of("+").pose == "rfkon/+/pose"
    assert parse_config(MINIMAL, {"HASKOND_ROBOT_ID": "r2"}).robot.id == "r2"


@pytest.mark.parametrize("robot", ["a/#", "", "#"])
def test_listen_refuses_a_bad_robot_id(run_haskond: Any, robot: str) -> None:
    """Before: ``--robot 'a/#'`` subscribed ``rfkon/a/#/pose``, ``''`` ``rfkon//pose``."""
    proc = run_haskond("listen", "--mqtt", "mqtt://127.0.0.1:1", "--robot", robot, timeout_s=20)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"haskond listen: error: --robot: {robot!r} must be 1-64 of A-Z a-z 0-9 _ . - or '+' "
        "(every robot) (it is an MQTT topic level)"
    ]


def test_a_robot_id_from_the_environment_is_blamed_on_the_variable() -> None:
    with pytest.raises(ConfigError) as err:
        parse_config(MINIMAL, {"HASKOND_ROBOT_ID": "a/b"}, name="robot.toml")
    assert str(err.value).startswith("HASKOND_ROBOT_ID: robot.id: 'a/b'")


# --------------------------------------------------------------------------- config check


def _one_error_line(proc: Any) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("haskond config check: error: "), lines
    assert len(lines[0]) < 300, lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("value", "needle"),
    [
        ("9" * 400, "robot.wheel_radius_m: 99999"),  # OverflowError: int too large for float
        ("9" * 5000, "not valid TOML: Exceeds the limit"),  # int() refuses > 4300 digits
        ("[" * 5000 + "]" * 5000, "not valid TOML: arrays or tables nested too deeply"),
        ("[" * 200 + "]" * 200, "robot.wheel_radius_m: [[[[[["),  # parses; repr cut short
    ],
)
def test_config_check_huge_and_deep_values_are_one_line(
    run_haskond: Any, tmp_path: Path, value: str, needle: str
) -> None:
    """Before: an OverflowError / RecursionError traceback and exit 1."""
    conf = tmp_path / "robot.toml"
    conf.write_text(f"{MINIMAL}[robot]\nwheel_radius_m = {value}\n")
    line = _one_error_line(run_haskond("config", "check", "--syntax-only", str(conf)))
    assert needle in line


def test_a_huge_alpha_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"alpha: .* has a number too large"):
        parse_config(MINIMAL + f"[filter.options]\nalpha = [{'9' * 400}, 0, 0, 0]\n")


def test_an_environment_variable_is_blamed_for_its_value(run_haskond: Any, tmp_path: Path) -> None:
    """Before: ``HASKOND_MQTT_QOS=abc`` was reported as ``robot.toml: mqtt.qos: ...``."""
    conf = tmp_path / "robot.toml"
    conf.write_text(MINIMAL)
    proc = run_haskond("config", "check", str(conf), env={"HASKOND_MQTT_QOS": "abc"})
    line = _one_error_line(proc)
    assert (
        line == "haskond config check: error: HASKOND_MQTT_QOS: mqtt.qos: 'abc' is not an integer"
    )


def _config(tmp_path: Path, extra: str = "", map_file: Path | str = MAP) -> str:
    state = tmp_path / "state"
    return f'[map]\nfile = "{map_file}"\n[state]\ndir = "{state}"\n{extra}'


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ('[mqtt]\npassword_file = "{tmp}/nope"\n', "mqtt.password_file: {tmp}/nope does not exist"),
        ('[mqtt]\nca_file = "{tmp}"\n', "mqtt.ca_file: {tmp} is a directory"),
        ('[record]\nfile = "{tmp}/no/dir/run.jsonl"\n', "the directory {tmp}/no/dir does not"),
        ('[record]\nfile = "{tmp}"\n', "record.file: {tmp} is a directory"),
        ('[state]\ndir = "{tmp}/plain/sub"\n', "state.dir: the state directory {tmp}/plain"),
        ("[filter.options]\nsigma_dbm = -5.0\n", "filter.options.sigma_dbm: -5.0 must be > 0"),
        # the options of issue 16: what the filter would refuse at start-up, refused here
        ("[filter.options]\nthin_scan_fraction = -1.0\n", "thin_scan_fraction: -1.0 must be in 0"),
        ("[filter.options]\ncov_jump_factor = -2.0\n", "cov_jump_factor: -2.0 must be >= 0"),
        ("[filter.options]\ncov_jump_memory = 1.0\n", "cov_jump_memory: 1.0 must be >= 0 and < 1"),
        ("[filter.options]\nrecovery_learn_z = -3.0\n", "recovery_learn_z: -3.0 must be > 0"),
        ("[filter.options]\nconverged_weight = 1.5\n", "converged_weight: 1.5 must be in 0"),
        ("[filter.options]\ncov_jump_allow = -1.0\n", "cov_jump_allow: -1.0 must be >= 0"),
        ("[filter.options]\nrecovery_drop_z = 0.0\n", "recovery_drop_z: 0.0 must be > 0"),
        ("[filter.options]\nrecovery_clip_z = -1.0\n", "recovery_clip_z: -1.0 must be > 0"),
        ("[filter.options]\nscan_lag_fraction = 1.5\n", "scan_lag_fraction: 1.5 must be in 0"),
        ("[filter.options]\nscan_lag_fraction = nan\n", "scan_lag_fraction: nan is not a number"),
        ("[filter.options]\nscan_lag_fraction = inf\n", "scan_lag_fraction: inf is not a number"),
        ('[filter.options]\nscan_lag_fraction = "half"\n', "scan_lag_fraction: 'half' is not a"),
        (
            "[filter.options]\nscan_lag_fraction = " + "9" * 400 + "\n",
            "scan_lag_fraction: 9999999999999999999999999999999999999... is too large for a number",
        ),
        (
            "[filter.options]\nsigma_min_dbm = 8.0\nsigma_max_dbm = 3.0\n",
            "sigma_min_dbm 8.0 must be <= sigma_max_dbm 3.0",
        ),
    ],
)
def test_config_check_finds_what_run_would_fail_on(
    run_haskond: Any, tmp_path: Path, extra: str, needle: str
) -> None:
    """Before: all of these passed ``config check`` (``haskond run`` failed, or ran with a
    nonsensical filter)."""
    (tmp_path / "plain").write_text("a file where a directory should be")
    # a case that sets state.dir itself gets no [state] section from _config
    text = f'[map]\nfile = "{MAP}"\n' if "[state]" in extra else _config(tmp_path)
    conf = tmp_path / "robot.toml"
    conf.write_text(text + extra.format(tmp=tmp_path))
    line = _one_error_line(run_haskond("config", "check", str(conf)))
    assert needle.format(tmp=tmp_path) in line


@pytest.mark.parametrize("map_text", [None, "{not json", '{"landmarks": []}'])
def test_config_check_loads_the_map(run_haskond: Any, tmp_path: Path, map_text: str | None) -> None:
    """A missing or malformed map file fails ``config check`` as it fails ``run``."""
    map_file = tmp_path / "map.json"
    if map_text is not None:
        map_file.write_text(map_text)
    conf = tmp_path / "robot.toml"
    conf.write_text(_config(tmp_path, map_file=map_file))
    line = _one_error_line(run_haskond("config", "check", str(conf)))
    assert f"robot.toml: map.file: {map_file}" in line
    ok = run_haskond("config", "check", "--syntax-only", str(conf))
    assert ok.returncode == 0, ok.stderr


def test_config_check_of_a_file_that_is_not_text(run_haskond: Any, tmp_path: Path) -> None:
    conf = tmp_path / "robot.toml"
    conf.write_bytes(b"\xff\xfe[map]\n")
    assert "not UTF-8 text" in _one_error_line(run_haskond("config", "check", str(conf)))
