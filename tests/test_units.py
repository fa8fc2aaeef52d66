"""The systemd units and the udev rule in systemd/, checked with the real systemd tools.

Every ``systemd/*.service`` goes through ``systemd-analyze verify``. verify insists that each
``Exec*=`` binary exists, and the daemons' binaries exist only on an installed robot, so each
unit is verified as a copy whose missing ``Exec*=`` binaries point at stub scripts under a
temporary directory: every other line is verified as written (``--root`` would need a whole
unit tree in the temporary root; measured on systemd 252: "Unit sysinit.target not found").
verify exits 0 on unknown keys and unparsable values and only prints them, so any output
fails the test.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SYSTEMD = ROOT / "systemd"
UNITS = sorted(SYSTEMD.glob("*.service"))
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")
EXPOSURE_MAX = 3.0  # issue 7's target for haskond.service
EXEC_KEYS = re.compile(r"^(Exec(?:Start|StartPre|StartPost|Reload|Stop|StopPost|Condition))=(.*)$")
TIMEOUT_S = 60  # safety net only


def unit_settings(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of each assignment, in order; continuation lines joined."""
    out: list[tuple[str, str, str]] = []
    section = ""
    lines = iter(text.splitlines())
    for raw in lines:
        line = raw.strip()
        while line.endswith("\\"):
            line = line[:-1] + " " + next(lines, "").strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {raw!r}"
        out.append((section, key.strip(), value.strip()))
    return out


def values(text: str, section: str, key: str) -> list[str]:
    return [v for s, k, v in unit_settings(text) if s == section and k == key]


def stubbed_copy(unit: Path, tmp: Path) -> Path:
    """A copy of ``unit`` whose missing Exec binaries are stub scripts under ``tmp``."""
    lines = []
    for line in unit.read_text(encoding="utf-8").splitlines():
        m = EXEC_KEYS.match(line.strip())
        if m:
            key, value = m.groups()
            prefix = re.match(r"^[-@:+!|]*", value).group(0)
            argv = value[len(prefix) :].split()
            exe = argv[0] if argv else ""
            if exe.startswith("/") and not Path(exe).exists():
                stub = tmp / "stubs" / exe.lstrip("/")
                stub.parent.mkdir(parents=True, exist_ok=True)
                stub.write_text("#!/bin/sh\nexit 0\n", encoding="utf-8")
                stub.chmod(0o755)
                line = f"{key}={prefix}{' '.join([str(stub), *argv[1:]])}"
        lines.append(line)
    copy = tmp / "units" / unit.name
    copy.parent.mkdir(parents=True, exist_ok=True)
    copy.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return copy


def verify(unit: Path, tmp: Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, "verify", "--man=no", "--generators=no", str(stubbed_copy(unit, tmp))],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )


def exposure(unit: Path) -> float:
    """The overall exposure of ``systemd-analyze security --offline=true`` (0 = best, 10)."""
    assert ANALYZE is not None
    proc = subprocess.run(
        [ANALYZE, "security", "--offline=true", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", proc.stdout)
    assert m, f"no exposure figure (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return float(m.group(1))


def test_the_unit_files_exist() -> None:
    assert SYSTEMD / "haskond.service" in UNITS


@needs_analyze
@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_systemd_analyze_verify(unit: Path, tmp_path: Path) -> None:
    proc = verify(unit, tmp_path)
    assert proc.returncode == 0 and not (proc.stdout + proc.stderr).strip(), (
        f"systemd-analyze verify {unit.name} (rc {proc.returncode}):\n{proc.stdout}{proc.stderr}"
    )


@needs_analyze
def test_verify_catches_a_planted_mistake(tmp_path: Path) -> None:
    """What the verify test relies on: a bad key or value is reported (as output, rc 0)."""
    text = (SYSTEMD / "haskond.service").read_text(encoding="utf-8")
    bad = tmp_path / "in" / "haskond.service"
    bad.parent.mkdir()
    bad.write_text(
        text.replace("ProtectSystem=strict", "ProtectSystem=stricter\nProtectSytem=strict"),
        encoding="utf-8",
    )
    out = verify(bad, tmp_path / "v")
    report = out.stdout + out.stderr
    assert "stricter" in report and "ProtectSytem" in report, report


@needs_analyze
def test_haskond_exposure_is_within_target() -> None:
    assert exposure(SYSTEMD / "haskond.service") <= EXPOSURE_MAX


@needs_analyze
def test_exposure_parser_sees_a_worse_unit(tmp_path: Path) -> None:
    """The exposure figure responds: the same unit without its hardening scores far worse."""
    keep = ("Type", "ExecStart", "User", "Description")
    lines = [
        ln
        for ln in (SYSTEMD / "haskond.service").read_text(encoding="utf-8").splitlines()
        if "=" not in ln or ln.split("=", 1)[0] in keep
    ]
    weak = tmp_path / "haskond.service"
    weak.write_text("\n".join(lines) + "\n", encoding="utf-8")
    assert exposure(weak) > EXPOSURE_MAX + 3


HASKOND = (SYSTEMD / "haskond.service").read_text(encoding="utf-8")


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("Type", "notify"),
        ("NotifyAccess", "main"),
        (
            "ExecStart",
            "/opt/rfkon/venv/bin/haskond run --config /etc/rfkon/haskond.toml"
            " --state-dir /var/lib/haskond",
        ),
        (
            "ExecReload",
            "/opt/rfkon/venv/bin/haskond reload --config /etc/rfkon/haskond.toml"
            " --state-dir /var/lib/haskond",
        ),
        ("Restart", "on-failure"),
        ("User", "haskond"),
        ("SupplementaryGroups", "dialout"),
        ("AmbientCapabilities", "CAP_NET_ADMIN"),
        ("CapabilityBoundingSet", "CAP_NET_ADMIN"),
        ("StateDirectory", "haskond"),
        ("ConfigurationDirectory", "rfkon"),
        ("ProtectSystem", "strict"),
    ],
)
def test_haskond_unit_setting(key: str, expected: str) -> None:
    assert values(HASKOND, "Service", key) == [expected]


def test_haskond_unit_keeps_what_the_daemon_needs() -> None:
    """The hardening must leave: serial devices, netlink for iw, IP for MQTT, AF_UNIX for
    notify and journald, CAP_NET_ADMIN effective in the host's network namespace."""
    families = " ".join(values(HASKOND, "Service", "RestrictAddressFamilies")).split()
    assert set(families) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    allow = values(HASKOND, "Service", "DeviceAllow")
    assert "char-ttyUSB rw" in allow and "char-ttyACM rw" in allow
    # These would hide the serial device, cut netlink/MQTT, or confine CAP_NET_ADMIN to a
    # user namespace where nl80211 scans are refused.
    for key in ("PrivateDevices", "PrivateNetwork", "PrivateUsers", "DynamicUser"):
        assert values(HASKOND, "Service", key) in ([], ["no"]), key
    watchdog = values(HASKOND, "Service", "WatchdogSec")
    assert watchdog and re.fullmatch(r"\d+s?", watchdog[0]) and int(watchdog[0].rstrip("s")) >= 5
    assert values(HASKOND, "Install", "WantedBy") == ["multi-user.target"]


def test_exec_start_flags_match_the_cli_contract() -> None:
    """``haskond run`` takes --config and --state-dir (DESIGN.md); the unit uses no others."""
    argv = values(HASKOND, "Service", "ExecStart")[0].split()
    assert argv[1] == "run"
    assert [a for a in argv[2:] if a.startswith("--")] == ["--config", "--state-dir"]


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_units_stop_retry_and_limit_as_a_real_systemd_showed(unit: Path) -> None:
    """Issue 13 section 7: KillMode=control-group also SIGTERMed a running iw (a failed scan
    logged at every stop); a config error (exit 2) was retried for nothing; manual restarts
    used up StartLimitBurst=5 in 300 s."""
    text = unit.read_text(encoding="utf-8")
    assert values(text, "Service", "KillMode") == ["mixed"]
    assert values(text, "Service", "RestartPreventExitStatus") == ["2"]
    burst = int(values(text, "Unit", "StartLimitBurst")[0])
    interval_s = int(values(text, "Unit", "StartLimitIntervalSec")[0].rstrip("s"))
    restart_s = int(values(text, "Service", "RestartSec")[0].rstrip("s"))
    assert burst >= 10 and interval_s <= 120  # an operator's few restarts are not refused
    assert burst * restart_s < interval_s  # a crash loop still ends in a failed unit


def test_exec_reload_waits_within_the_reload_timeout() -> None:
    """ExecReload= is the waiting ``haskond reload`` (not ``kill -HUP``), with the daemon's
    own --config and --state-dir, and its default wait ends before systemd's timeout
    (TimeoutStartSec= bounds ExecReload=)."""
    from haskond import reloadctl

    argv = values(HASKOND, "Service", "ExecReload")[0].split()
    run = values(HASKOND, "Service", "ExecStart")[0].split()
    assert argv[0] == run[0] and argv[1] == "reload"
    assert argv[2:] == run[2:]  # the same --config and --state-dir as the daemon
    assert "--timeout" not in argv
    timeout_s = int(values(HASKOND, "Service", "TimeoutStartSec")[0].rstrip("s"))
    assert timeout_s > reloadctl.DEFAULT_TIMEOUT_S


# ------------------------------------------------------------------------------ udev rule

RULE = (SYSTEMD / "99-rfkon-dsk.rules").read_text(encoding="utf-8")
UDEV_PAIR = re.compile(r'^([A-Z_]+)(\{[^}]+\})?(==|!=|\+=|-=|:=|=)"([^"]*)"$')


def rule_lines(text: str) -> list[list[tuple[str, str, str, str]]]:
    """Each rule line as (key, {attr}, operator, value) tuples; raises on bad syntax."""
    rules = []
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pairs = []
        for item in (p.strip() for p in line.split(",")):
            m = UDEV_PAIR.match(item)
            assert m, f"not a udev key/value: {item!r}"
            pairs.append((m.group(1), m.group(2) or "", m.group(3), m.group(4)))
        rules.append(pairs)
    return rules


def test_udev_rule_gives_a_stable_name_and_the_dialout_group() -> None:
    (rule,) = rule_lines(RULE)
    got = {(k + a, op): v for k, a, op, v in rule}
    assert got[("SUBSYSTEM", "==")] == "tty"
    assert re.fullmatch(r"[0-9a-f]{4}", got[("ATTRS{idVendor}", "==")])
    assert re.fullmatch(r"[0-9a-f]{4}", got[("ATTRS{idProduct}", "==")])
    assert got[("SYMLINK", "+=")] == "rfkon-dsk"
    assert got[("GROUP", "=")] == "dialout"
    assert got[("MODE", "=")] == "0660"
    assert got[("ENV{ID_MM_DEVICE_IGNORE}", "=")] == "1"


def test_udev_rule_documents_how_to_set_the_ids() -> None:
    assert "udevadm info" in RULE and "--dsk-usb-id" in RULE


def test_udev_rule_parser_rejects_bad_syntax() -> None:
    with pytest.raises(AssertionError):
        rule_lines('SUBSYSTEM=="tty", SYMLINK+=rfkon-dsk\n')
