"""scripts/install: dry runs change nothing; installs into a temporary root tree, twice.

The real script runs with the real ``useradd``/``usermod --prefix``, ``install`` and
``systemctl --root``; the target is a minimal root tree under ``tmp_path`` (etc/passwd,
group, shadow, gshadow). Real installs need root (file ownership, useradd); the dry runs do
not. The venv path (python -m venv, pip install of this package with its systemd extra) is
tested once; the other installs pass ``--no-venv``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest
from test_units import needs_analyze, verify

ROOT = Path(__file__).resolve().parent.parent
INSTALL = Path("scripts") / "install"
TIMEOUT_S = 300  # safety net only; the venv install takes ~20 s on an idle machine
STEPS = [f"== {n}/8 " for n in range(1, 9)]
IS_ROOT = os.geteuid() == 0
needs_root = pytest.mark.skipif(
    not IS_ROOT or shutil.which("useradd") is None,
    reason="a real install needs root and useradd (file ownership, the user entry)",
)
PLACEHOLDER_CONFIG = "# placeholder example config written by tests/test_install.py\n"


def make_src(tmp: Path, *, config: bool = True, package: bool = False) -> Path:
    """A source tree with the installer and systemd/ (and the package when ``package``)."""
    src = tmp / "src"
    (src / "scripts").mkdir(parents=True)
    shutil.copy2(ROOT / INSTALL, src / INSTALL)
    shutil.copytree(ROOT / "systemd", src / "systemd")
    example = src / "systemd" / "haskond.toml"
    if config and not example.exists():
        example.write_text(PLACEHOLDER_CONFIG, encoding="utf-8")
    if not config:
        example.unlink(missing_ok=True)
    if package:
        ignore = shutil.ignore_patterns("__pycache__")
        for name in ("haskond", "sensdug"):
            shutil.copytree(ROOT / name, src / name, ignore=ignore)
        for name in ("pyproject.toml", "README.md"):
            shutil.copy2(ROOT / name, src / name)
    return src


def make_root(tmp: Path) -> Path:
    """A minimal root filesystem tree: the account files useradd --prefix edits."""
    root = tmp / "root"
    (root / "etc").mkdir(parents=True)
    files = {
        "passwd": ("root:x:0:0:root:/root:/bin/bash\n", 0o644),
        "group": ("root:x:0:\ndialout:x:20:\n", 0o644),
        "shadow": ("root:*:19000:0:99999:7:::\n", 0o600),
        "gshadow": ("root:*::\ndialout:*::\n", 0o600),
    }
    for name, (text, mode) in files.items():
        path = root / "etc" / name
        path.write_text(text, encoding="utf-8")
        path.chmod(mode)
    return root


def run_install(
    src: Path, *args: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(src / INSTALL), *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env=env,
        cwd=src.parent,
        check=False,
    )


def snapshot(root: Path) -> dict[str, tuple[object, ...]]:
    """Every path under ``root``: mode, owner, and content hash or link target."""
    out: dict[str, tuple[object, ...]] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            st = path.lstat()
            if stat.S_ISLNK(st.st_mode):
                what: object = os.readlink(path)
            elif stat.S_ISREG(st.st_mode):
                what = hashlib.sha256(path.read_bytes()).hexdigest()
            else:
                what = None
            out[str(path.relative_to(root))] = (st.st_mode, st.st_uid, st.st_gid, what)
    return out


def entry(root: Path, db: str, name: str) -> list[str]:
    for line in (root / "etc" / db).read_text(encoding="utf-8").splitlines():
        fields = line.split(":")
        if fields[0] == name:
            return fields
    raise AssertionError(f"no {name} in {db}")


def ok(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode == 0, f"rc {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def executed(stdout: str) -> list[str]:
    return [ln for ln in stdout.splitlines() if ln.startswith("[install]    run:")]


# ------------------------------------------------------------------------------ dry runs


def test_dry_run_into_a_root_lists_every_step_and_changes_nothing(tmp_path: Path) -> None:
    src, root = make_src(tmp_path), make_root(tmp_path)
    before = snapshot(root)
    out = ok(run_install(src, "--dry-run", "--root", str(root), "--dsk-usb-id", "1a86:7523"))
    assert snapshot(root) == before
    for step in STEPS:
        assert step in out, step
    assert not executed(out)
    would = "\n".join(ln for ln in out.splitlines() if "would run:" in ln)
    for fragment in (
        f"useradd --prefix {root} --system",
        "-m venv",
        "pip install",
        f"{root}/etc/rfkon/haskond.toml",
        f"{root}/etc/systemd/system/haskond.service",
        f"{root}/etc/udev/rules.d/99-rfkon-dsk.rules",
        f"{root}/etc/modules-load.d/rfkon.conf",
        f"systemctl --root={root} --quiet enable haskond.service",
    ):
        assert fragment in would, fragment
    assert "apt-get" not in would  # skipped in --root mode


def test_dry_run_on_this_machine_runs_no_changing_command(tmp_path: Path) -> None:
    """Every command that could change the system is a tripwire on PATH: none may run."""
    src = make_src(tmp_path)
    trip = tmp_path / "tripwires"
    trip.mkdir()
    log = tmp_path / "tripped.log"
    for cmd in ("apt-get", "useradd", "usermod", "groupadd", "systemctl", "install", "udevadm"):
        (trip / cmd).write_text(f'#!/bin/sh\necho "{cmd} $*" >>{log}\nexit 97\n', encoding="utf-8")
        (trip / cmd).chmod(0o755)
    watched = [
        Path(p)
        for p in (
            "/opt/rfkon",
            "/etc/rfkon",
            "/etc/systemd/system/haskond.service",
            "/etc/udev/rules.d/99-rfkon-dsk.rules",
            "/etc/modules-load.d/rfkon.conf",
        )
    ]
    existed = [p.exists() for p in watched]
    passwd = Path("/etc/passwd").read_text(encoding="utf-8")
    env = {**os.environ, "PATH": f"{trip}:{os.environ['PATH']}"}
    out = ok(run_install(src, "--dry-run", env=env))
    assert not log.exists(), log.read_text(encoding="utf-8")
    assert [p.exists() for p in watched] == existed
    assert Path("/etc/passwd").read_text(encoding="utf-8") == passwd
    for step in STEPS:
        assert step in out, step
    assert not executed(out)
    if not Path("/run/systemd/system").is_dir():
        assert "systemd is not PID 1 here" in out


# ----------------------------------------------------------------------- real installs


@needs_root
def test_install_into_a_root_twice(tmp_path: Path) -> None:
    src, root = make_src(tmp_path), make_root(tmp_path)
    host_passwd = Path("/etc/passwd").read_bytes()
    ok(run_install(src, "--root", str(root), "--no-venv", "--dsk-usb-id", "1a86:7523"))
    assert Path("/etc/passwd").read_bytes() == host_passwd  # the prefix's, not the host's

    user = entry(root, "passwd", "haskond")
    group = entry(root, "group", "haskond")
    assert int(user[2]) < 1000, "a system uid"
    assert user[3] == group[2]
    assert user[5:] == ["/var/lib/haskond", "/usr/sbin/nologin"]
    assert "haskond" in entry(root, "group", "dialout")[3].split(",")

    def check(rel: str, mode: int, gid: int = 0) -> Path:
        path = root / rel
        st = path.stat()
        assert (stat.S_IMODE(st.st_mode), st.st_uid, st.st_gid) == (mode, 0, gid), rel
        return path

    conf = check("etc/rfkon/haskond.toml", 0o640, int(group[2]))
    assert conf.read_bytes() == (src / "systemd/haskond.toml").read_bytes()
    assert check("etc/rfkon/haskond.toml.example", 0o644).read_bytes() == conf.read_bytes()
    unit = check("etc/systemd/system/haskond.service", 0o644)
    assert unit.read_bytes() == (ROOT / "systemd/haskond.service").read_bytes()
    rule = check("etc/udev/rules.d/99-rfkon-dsk.rules", 0o644).read_text(encoding="utf-8")
    assert 'ATTRS{idVendor}=="1a86", ATTRS{idProduct}=="7523"' in rule
    assert 'SYMLINK+="rfkon-dsk"' in rule
    mods = check("etc/modules-load.d/rfkon.conf", 0o644).read_text(encoding="utf-8").split()
    assert {"usbserial", "cdc_acm"} <= set(mods)
    wants = root / "etc/systemd/system/multi-user.target.wants/haskond.service"
    assert os.readlink(wants) == "/etc/systemd/system/haskond.service"
    assert not (root / "opt").exists()  # --no-venv

    first = snapshot(root)
    again = ok(run_install(src, "--root", str(root), "--no-venv"))
    assert snapshot(root) == first
    assert not executed(again), again
    assert "keeping the existing /etc/rfkon/haskond.toml" in again


@needs_root
def test_operators_config_is_never_overwritten(tmp_path: Path) -> None:
    src, root = make_src(tmp_path), make_root(tmp_path)
    conf = root / "etc/rfkon/haskond.toml"
    conf.parent.mkdir(parents=True)
    conf.write_text("# the operator's own\n", encoding="utf-8")
    conf.chmod(0o600)
    ok(run_install(src, "--root", str(root), "--no-venv"))
    assert conf.read_text(encoding="utf-8") == "# the operator's own\n"
    assert stat.S_IMODE(conf.stat().st_mode) == 0o600
    example = root / "etc/rfkon/haskond.toml.example"
    assert example.read_bytes() == (src / "systemd/haskond.toml").read_bytes()


@needs_root
def test_udev_rule_keeps_its_ids_and_local_edits(tmp_path: Path) -> None:
    src, root = make_src(tmp_path), make_root(tmp_path)
    rule = root / "etc/udev/rules.d/99-rfkon-dsk.rules"
    shipped = (src / "systemd/99-rfkon-dsk.rules").read_text(encoding="utf-8")

    ok(run_install(src, "--root", str(root), "--no-venv"))
    assert rule.read_text(encoding="utf-8") == shipped
    ok(run_install(src, "--root", str(root), "--no-venv", "--dsk-usb-id", "10C4:EA60"))
    assert 'ATTRS{idVendor}=="10C4", ATTRS{idProduct}=="EA60"' in rule.read_text(encoding="utf-8")
    out = ok(run_install(src, "--root", str(root), "--no-venv"))  # no ids given: kept
    assert 'ATTRS{idVendor}=="10C4"' in rule.read_text(encoding="utf-8")
    assert not executed(out)

    edited = rule.read_text(encoding="utf-8").replace(
        'SYMLINK+="rfkon-dsk"', 'ATTRS{serial}=="A10K5XYZ", SYMLINK+="rfkon-dsk"'
    )
    rule.write_text(edited, encoding="utf-8")
    out = ok(run_install(src, "--root", str(root), "--no-venv"))
    assert rule.read_text(encoding="utf-8") == edited
    assert "local edits" in out
    ok(run_install(src, "--root", str(root), "--no-venv", "--dsk-usb-id", "0403:6015"))
    assert "A10K5XYZ" not in rule.read_text(encoding="utf-8")


@needs_root
def test_existing_user_is_added_to_dialout(tmp_path: Path) -> None:
    src, root = make_src(tmp_path), make_root(tmp_path)
    with (root / "etc/passwd").open("a", encoding="utf-8") as f:
        f.write("haskond:x:990:990::/var/lib/haskond:/usr/sbin/nologin\n")
    with (root / "etc/group").open("a", encoding="utf-8") as f:
        f.write("haskond:x:990:\n")
    with (root / "etc/shadow").open("a", encoding="utf-8") as f:
        f.write("haskond:!:19000::::::\n")
    with (root / "etc/gshadow").open("a", encoding="utf-8") as f:
        f.write("haskond:!::\n")
    out = ok(run_install(src, "--root", str(root), "--no-venv"))
    assert "usermod" in out
    assert entry(root, "group", "dialout")[3].split(",") == ["haskond"]
    assert entry(root, "passwd", "haskond")[2] == "990"


@pytest.mark.parametrize("dry", [True, False], ids=["dry-run", "install"])
def test_missing_example_config_is_a_clear_error(tmp_path: Path, dry: bool) -> None:
    if not dry and not IS_ROOT:
        pytest.skip("a real install needs root")
    src, root = make_src(tmp_path, config=False), make_root(tmp_path)
    before = snapshot(root)
    proc = run_install(src, *(["--dry-run"] if dry else []), "--root", str(root), "--no-venv")
    assert proc.returncode != 0
    assert "systemd/haskond.toml (the example config) is missing" in proc.stderr
    assert snapshot(root) == before
    assert "== 1/8" not in proc.stdout  # checked before any step


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--dsk-usb-id", "12:34"], "want VVVV:PPPP"),
        (["--root", "/nonexistent/rfkon-root"], "no such directory"),
        (["--frobnicate"], "unknown argument"),
        (["--root", "EMPTY"], "it must be a root filesystem tree"),
        (["--role", "robot"], "want haskond, sensdug or konsens"),
        (["--role", "konsens", "--dsk-usb-id", "1a86:7523"], "is for --role haskond"),
    ],
)
def test_bad_arguments_are_refused(tmp_path: Path, args: list[str], message: str) -> None:
    src = make_src(tmp_path)
    (tmp_path / "empty").mkdir()
    args = [str(tmp_path / "empty") if a == "EMPTY" else a for a in args]
    proc = run_install(src, "--dry-run", *args)
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr


# -------------------------------------------------------------------------------- roles

ROLES = ("haskond", "sensdug", "konsens")


@pytest.mark.parametrize("role", ROLES)
def test_dry_run_of_each_role(tmp_path: Path, role: str) -> None:
    src, root = make_src(tmp_path), make_root(tmp_path)
    before = snapshot(root)
    out = ok(run_install(src, "--dry-run", "--role", role, "--root", str(root)))
    assert snapshot(root) == before and not executed(out)
    for step in STEPS:
        assert step in out, step
    would = "\n".join(ln for ln in out.splitlines() if "would run:" in ln)
    for fragment in (
        f"useradd --prefix {root} --system",
        f" {role}\n",  # the user's name ends the useradd line
        f"systemd/{role}.toml {root}/etc/rfkon/{role}.toml",
        f"systemd/{role}.service {root}/etc/systemd/system/{role}.service",
        f"systemctl --root={root} --quiet enable {role}.service",
    ):
        assert fragment in would + "\n", fragment
    serial = ("99-rfkon-dsk.rules", "modules-load.d", "--groups dialout")
    for fragment in serial:
        assert (fragment in would) == (role == "haskond"), fragment


@needs_root
def test_install_the_three_roles_into_one_root_twice(tmp_path: Path) -> None:
    src, root = make_src(tmp_path), make_root(tmp_path)
    for role in ROLES:
        ok(run_install(src, "--role", role, "--root", str(root), "--no-venv"))
    for role in ROLES:
        user, group = entry(root, "passwd", role), entry(root, "group", role)
        assert int(user[2]) < 1000 and user[3] == group[2], role
        assert user[6] == "/usr/sbin/nologin"
        conf = root / "etc/rfkon" / f"{role}.toml"
        st = conf.stat()
        assert (stat.S_IMODE(st.st_mode), st.st_uid, st.st_gid) == (0o640, 0, int(group[2]))
        assert conf.read_bytes() == (src / "systemd" / f"{role}.toml").read_bytes()
        unit = root / "etc/systemd/system" / f"{role}.service"
        assert unit.read_bytes() == (ROOT / "systemd" / f"{role}.service").read_bytes()
        wants = root / "etc/systemd/system/multi-user.target.wants" / f"{role}.service"
        assert os.readlink(wants) == f"/etc/systemd/system/{role}.service"
    assert entry(root, "group", "dialout")[3].split(",") == ["haskond"]  # only the robot's
    assert entry(root, "passwd", "konsens")[5] == "/nonexistent"  # it keeps no local state

    first = snapshot(root)
    for role in ROLES:
        again = ok(run_install(src, "--role", role, "--root", str(root), "--no-venv"))
        assert not executed(again), again
    assert snapshot(root) == first


@needs_analyze
@needs_root
def test_installed_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    """The unit files as the installer leaves them (each role), through the real verify."""
    src, root = make_src(tmp_path), make_root(tmp_path)
    for role in ROLES:
        ok(run_install(src, "--role", role, "--root", str(root), "--no-venv", "--no-enable"))
        unit = root / "etc/systemd/system" / f"{role}.service"
        proc = verify(unit, tmp_path / "verify" / role)
        report = (proc.stdout + proc.stderr).strip()
        assert proc.returncode == 0 and not report, f"{role}: rc {proc.returncode}\n{report}"


def systemd_dry_run(tmp_path: Path, udevd: bool) -> tuple[str, list[str]]:
    """A dry run on this machine as if systemd were PID 1 (``RFKON_SYSTEMD_RUNDIR``), with or
    without a running udevd (``RFKON_UDEV_CONTROL``), every changing command a tripwire."""
    src = make_src(tmp_path)
    trip = tmp_path / "tripwires"
    trip.mkdir()
    log = tmp_path / "tripped.log"
    for cmd in ("apt-get", "useradd", "usermod", "groupadd", "systemctl", "install", "udevadm"):
        (trip / cmd).write_text(f'#!/bin/sh\necho "{cmd} $*" >>{log}\nexit 97\n', encoding="utf-8")
        (trip / cmd).chmod(0o755)
    (tmp_path / "run-systemd-system").mkdir()
    control = tmp_path / "udev-control"
    if udevd:
        control.write_text("", encoding="utf-8")
    env = {
        **os.environ,
        "PATH": f"{trip}:{os.environ['PATH']}",
        "RFKON_SYSTEMD_RUNDIR": str(tmp_path / "run-systemd-system"),
        "RFKON_UDEV_CONTROL": str(control),
    }
    out = ok(run_install(src, "--dry-run", env=env))
    tripped = log.read_text(encoding="utf-8").splitlines() if log.exists() else []
    return out, tripped


@pytest.mark.skipif(
    Path("/etc/udev/rules.d/99-rfkon-dsk.rules").exists(),
    reason="this machine has the rule installed: the dry run would not change it",
)
@pytest.mark.parametrize("udevd", [False, True], ids=["no-udevd", "udevd"])
def test_udevadm_runs_only_when_udevd_does(tmp_path: Path, udevd: bool) -> None:
    """Issue 13 section 7: in a container with systemd but no udevd, ``udevadm control
    --reload`` failed and the installer exited 1. Without /run/udev/control it is skipped."""
    out, tripped = systemd_dry_run(tmp_path, udevd)
    assert tripped == ["systemctl --quiet is-enabled haskond.service"]  # a query, not a change
    would = [ln for ln in out.splitlines() if "would run:" in ln]
    assert any("systemctl enable haskond.service" in ln for ln in would)
    commands = [ln.split("would run: ", 1)[1] for ln in would]
    udevadm = [c for c in commands if c.startswith("udevadm")]
    if udevd:
        assert udevadm == [
            "udevadm control --reload",
            "udevadm trigger --subsystem-match=tty --action=add",
        ]
    else:
        assert udevadm == []
        assert "udevd is not running" in out


# ------------------------------------------------------------------------------- venv


@needs_root
@pytest.mark.slow
def test_venv_into_a_root(tmp_path: Path) -> None:
    """The venv step for an image: this package with its systemd extra, scripts and byte
    code pointing at /opt/rfkon/venv (the path the tree has once it is the root)."""
    src, root = make_src(tmp_path, package=True), make_root(tmp_path)
    ok(run_install(src, "--root", str(root)))
    venv = root / "opt/rfkon/venv"
    script = (venv / "bin/haskond").read_text(encoding="utf-8")
    assert script.splitlines()[0] == "#!/opt/rfkon/venv/bin/python"
    leftovers = [
        p.name for p in (venv / "bin").iterdir() if str(root) in p.read_text(errors="replace")
    ]
    assert not leftovers, leftovers
    assert not (src / "build").exists() and not list(src.glob("*.egg-info"))
    probe = (
        "import haskond, haskond.cli, systemd.daemon, marshal;"
        "print(haskond.__file__);"
        "print(marshal.loads(open(haskond.cli.__cached__, 'rb').read()[16:]).co_filename)"
    )
    proc = subprocess.run(
        [str(venv / "bin/python"), "-c", probe],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=TIMEOUT_S,
        check=False,
    )
    where, compiled_as = ok(proc).split()
    assert where.startswith(str(venv))
    assert compiled_as.startswith("/opt/rfkon/venv/lib/") and compiled_as.endswith("/cli.py")
    helped = subprocess.run(
        [str(venv / "bin/python"), "-m", "haskond", "--help"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert "replay" in ok(helped)

    # A second real venv run costs another pip install (~15 s idle, a minute on a loaded
    # machine); the dry run shows that it reuses the venv rather than building a new one.
    again = ok(run_install(src, "--dry-run", "--root", str(root)))
    assert "/opt/rfkon/venv exists: upgrading" in again
    assert "-m venv" not in again and "pip install" in again
