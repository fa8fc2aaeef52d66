"""Architecture rules, checked on the source with ``ast``.

* ``haskond`` never imports ``sensdug``;
* pure [P] modules import no I/O, threading or clock module;
* ``sensdug`` imports from ``haskond`` only the shared modules listed below.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

PURE_MODULES = [
    "haskond/errors.py",
    "haskond/events.py",
    "haskond/config.py",
    "haskond/dsk.py",
    "haskond/odometry.py",
    "haskond/wifi.py",
    "haskond/radiomap.py",
    "haskond/measurement.py",
    "haskond/resample.py",
    "haskond/filter.py",
    "haskond/motion.py",
    "haskond/recovery.py",
    "haskond/estimate.py",
    "haskond/pose.py",
    "haskond/core.py",
    "haskond/sessionlog.py",
    "haskond/dsksim.py",
    "sensdug/protocol.py",
]
IO_MODULES = {
    "serial", "socket", "subprocess", "paho", "pymongo", "systemd", "threading", "time",
    "asyncio", "select", "selectors", "urllib", "http", "random",
}  # fmt: skip
SENSDUG_MAY_IMPORT = {
    "haskond", "haskond.wifi", "haskond.config", "haskond.scanner", "haskond.service",
    "haskond.errors",
}  # fmt: skip


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module == "haskond":  # `from haskond import wifi` uses haskond.wifi
                names.update(f"haskond.{a.name}" for a in node.names)
    return names


def _sources(pkg: str) -> list[Path]:
    return sorted((ROOT / pkg).rglob("*.py"))


@pytest.mark.parametrize("path", _sources("haskond"), ids=lambda p: p.name)
def test_haskond_never_imports_sensdug(path: Path) -> None:
    bad = {n for n in _imports(path) if n == "sensdug" or n.startswith("sensdug.")}
    assert not bad, f"{path.name} imports {sorted(bad)}"


@pytest.mark.parametrize("rel", PURE_MODULES)
def test_pure_modules_do_no_io(rel: str) -> None:
    path = ROOT / rel
    if not path.exists():
        pytest.skip(f"{rel} not written yet")
    bad = {n for n in _imports(path) if n.split(".")[0] in IO_MODULES}
    assert not bad, f"pure module {rel} imports {sorted(bad)}"


@pytest.mark.parametrize("path", _sources("sensdug"), ids=lambda p: p.name)
def test_sensdug_uses_only_shared_haskond_modules(path: Path) -> None:
    used = {n for n in _imports(path) if n == "haskond" or n.startswith("haskond.")}
    bad = used - SENSDUG_MAY_IMPORT
    assert not bad, f"{path.name} imports {sorted(bad)}"
