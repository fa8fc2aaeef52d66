"""Architecture rules, checked on the source with ``ast``; the planted cases below show they bite.

* A module is pure when its docstring has a line starting with ``[P]``; the set is derived
  from the source, so a new module marked ``[P]`` is checked without editing this file.
* Pure code imports no I/O, thread, clock or global-RNG module (``import``, ``from``,
  ``importlib.import_module("...")``, ``__import__("...")``, ``getattr(module, "...")``), calls
  no ``open()``/``print()``/``input()``/``exec()``/``eval()``, no ``os.system``/``os.popen``/
  ``os.environ`` (nothing of ``os`` but path arithmetic), no file methods (``read_text``...),
  no ``datetime.now()``/``utcnow()``/``today()``, no ``numpy.random`` global functions (a
  ``Generator`` from ``default_rng(seed)`` is the one way), and imports only pure modules of
  the project. ``logging.getLogger`` is allowed; handlers are set up by the I/O shell.
  File objects a caller opened and passes in (``sessionlog.SessionWriter``) are injected I/O,
  like an injected ``sleep``: calling their ``write`` is allowed.
* ``ALLOWED`` names each exception (module, function, name) with its reason; an entry that no
  longer matches anything fails, so the list cannot rot into a blanket pass.
* ``haskond`` never imports ``sensdug``; ``sensdug`` imports from ``haskond`` only
  ``SENSDUG_MAY_IMPORT``.
"""

from __future__ import annotations

import ast
import builtins
import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("haskond", "sensdug")
PURE_MARK = re.compile(r"^\s*\[P\]", re.MULTILINE)
IO_MARK = re.compile(r"^\s*\[IO\]", re.MULTILINE)


def _words(text: str) -> frozenset[str]:
    return frozenset(text.split())


# Modules pure code may not import or touch at all (I/O, threads, clock, processes, global RNG).
IO_ROOTS = _words(
    """serial socket socketserver ssl select selectors signal subprocess threading _thread
    multiprocessing concurrent asyncio queue sched time random secrets paho pymongo bson
    systemd urllib http requests ftplib smtplib telnetlib shutil tempfile glob fileinput
    sqlite3 dbm shelve mmap fcntl termios tty pty ctypes resource pwd grp platform
    webbrowser"""
)
BUILTINS_FORBIDDEN = frozenset(
    f"builtins.{n}"
    for n in ("open", "print", "input", "exec", "eval", "breakpoint", "exit", "quit")
)
# Of os and sys, only what computes and reads no process or filesystem state.
OS_PURE = _words(
    """os os.PathLike os.fspath os.fsencode os.fsdecode os.sep os.altsep os.linesep
    os.pathsep os.curdir os.pardir os.extsep os.path os.path.join os.path.basename
    os.path.dirname os.path.split os.path.splitext os.path.normpath os.path.normcase
    os.path.isabs os.path.commonpath os.path.commonprefix os.path.sep"""
)
SYS_PURE = _words(
    """sys sys.version_info sys.hexversion sys.byteorder sys.maxsize sys.float_info
    sys.int_info sys.implementation"""
)
NP_RANDOM_OK = _words(
    "default_rng Generator SeedSequence BitGenerator PCG64 PCG64DXSM Philox SFC64 MT19937"
)
DATETIME_CLOCK = frozenset(
    f"datetime.{c}.{m}" for c in ("datetime", "date") for m in ("now", "utcnow", "today")
)
OTHER_FORBIDDEN = _words(
    """io.open io.open_code io.FileIO pathlib.Path.cwd pathlib.Path.home uuid.uuid1
    uuid.uuid4 importlib.reload logging.basicConfig logging.FileHandler
    logging.StreamHandler logging.handlers"""
)
# Methods that touch the filesystem whatever the receiver (``Path(p).read_text()``).
FS_METHODS = _words(
    """read_text write_text read_bytes write_bytes open touch mkdir rmdir unlink iterdir
    glob rglob exists is_file is_dir stat lstat chmod symlink_to hardlink_to readlink
    samefile expanduser"""
)
IMPORTERS = frozenset({"importlib.import_module", "builtins.__import__"})

# (module file, function, forbidden name) -> why it is allowed. Exact: nothing else passes.
ALLOWED: dict[tuple[str, str, str], str] = {
    ("haskond/radiomap.py", "RadioMap.save", ".write_text"): (
        "documented thin file wrapper: writes the JSON text of to_dict(); the format is pure"
    ),
    ("haskond/radiomap.py", "RadioMap.load", ".read_bytes"): (
        "documented thin file wrapper: reads bytes for jsontext.decode() and from_dict(); "
        "errors -> RadioMapError"
    ),
    ("haskond/radiomap.py", "RadioMap.from_csv", ".read_text"): (
        "documented thin file wrapper: reads text for from_csv_text(), which is pure"
    ),
}
# Modules that are pure today; dropping the [P] marker must not silently exempt one.
KNOWN_PURE = _words(
    "haskond/config.py haskond/configspec.py haskond/core.py haskond/dsk.py "
    "haskond/dsksim.py haskond/errors.py haskond/health.py "
    "haskond/events.py haskond/filter.py haskond/measurement.py haskond/odometry.py "
    "haskond/pose.py haskond/radiomap.py haskond/resample.py haskond/sessionlog.py "
    "haskond/wifi.py haskond/konsenswire.py sensdug/protocol.py"
)
SENSDUG_MAY_IMPORT = _words(
    "haskond haskond.wifi haskond.config haskond.configspec haskond.scanner haskond.service "
    "haskond.errors haskond.mongo haskond.outbox haskond.konsensclient haskond.konsenswire"
)


@dataclass(frozen=True, slots=True)
class Module:
    name: str  # dotted, e.g. haskond.wifi (a package's __init__ is the package name)
    rel: str  # path relative to the root, '/' separated
    tree: ast.Module
    pure: bool
    io: bool
    is_pkg: bool


@dataclass(frozen=True, slots=True)
class Violation:
    rel: str
    line: int
    scope: str  # enclosing Class.function, or "<module>"
    rule: str
    name: str  # the forbidden qualified name, import target or ".method"

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.rel, self.scope, self.name)

    def __str__(self) -> str:
        return f"{self.rel}:{self.line} ({self.scope}): {self.rule}: {self.name}"


def discover(root: Path) -> dict[str, Module]:
    """Every module of the project's packages under ``root``, by dotted name."""
    mods: dict[str, Module] = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            parts = rel[:-3].split("/")
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
            doc = ast.get_docstring(tree) or ""
            mods[".".join(parts)] = Module(
                ".".join(parts),
                rel,
                tree,
                bool(PURE_MARK.search(doc)),
                bool(IO_MARK.search(doc)),
                is_pkg,
            )
    return mods


def forbidden_reason(qual: str) -> str | None:
    """Why pure code may not use the qualified name ``qual``, or ``None`` when it may."""
    root = qual.split(".")[0]
    if root in IO_ROOTS:
        return "io-module"
    if qual in BUILTINS_FORBIDDEN:
        return "io-builtin"
    if root == "os" and qual not in OS_PURE:
        return "os-io"
    if root == "sys" and qual not in SYS_PURE:
        return "sys-io"
    if qual.startswith("numpy.random.") and qual.split(".")[2] not in NP_RANDOM_OK:
        return "global-rng"
    if any(qual == c or qual.startswith(c + ".") for c in DATETIME_CLOCK):
        return "clock"
    if any(qual == c or qual.startswith(c + ".") for c in OTHER_FORBIDDEN):
        return "io-call"
    return None


def _bound_names(tree: ast.AST) -> set[str]:
    """Names a module binds itself (arguments, assignments, defs): these shadow builtins."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.arg):
            names.add(node.arg)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
    return names


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


class _Checker(ast.NodeVisitor):
    """One module's imports (for the direction rules) and, when pure, its violations."""

    def __init__(self, mod: Module, mods: dict[str, Module]) -> None:
        self.mod, self.mods = mod, mods
        self.aliases: dict[str, str] = {}
        self.local = _bound_names(mod.tree)
        self.scope: list[str] = []
        self.type_only = 0
        self.imports: list[tuple[int, str]] = []  # (line, target), type-only ones included
        self.violations: list[Violation] = []

    # -- bookkeeping
    def _flag(self, node: ast.AST, rule: str, name: str) -> None:
        if self.mod.pure:
            scope = ".".join(self.scope) or "<module>"
            v = Violation(self.mod.rel, node.lineno, scope, rule, name)
            if v not in self.violations:
                self.violations.append(v)

    def _scoped(self, node: ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef) -> None:
        self.scope.append(node.name)
        self.generic_visit(node)
        self.scope.pop()

    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:
        self._scoped(node)

    def visit_AsyncFunctionDef(self, node: ast.AsyncFunctionDef) -> None:
        self._scoped(node)

    def visit_ClassDef(self, node: ast.ClassDef) -> None:
        self._scoped(node)

    def visit_If(self, node: ast.If) -> None:
        if _is_type_checking(node.test):
            self.type_only += 1
            for child in node.body:
                self.visit(child)
            self.type_only -= 1
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    # -- names
    def qual(self, node: ast.expr) -> str | None:
        """The dotted name an expression refers to (``np.random.seed`` -> numpy.random.seed)."""
        parts: list[str] = []
        while isinstance(node, ast.Attribute):
            parts.append(node.attr)
            node = node.value
        if not isinstance(node, ast.Name):
            return None
        if node.id in self.aliases:
            base = self.aliases[node.id]
        elif node.id not in self.local and hasattr(builtins, node.id):
            base = f"builtins.{node.id}"
        else:
            return None
        return ".".join([base, *reversed(parts)])

    def _check_name(self, node: ast.AST, qual: str) -> None:
        reason = forbidden_reason(qual)
        if reason:
            self._flag(node, reason, qual)

    def visit_Name(self, node: ast.Name) -> None:
        qual = self.qual(node)
        if qual:
            self._check_name(node, qual)

    def visit_Attribute(self, node: ast.Attribute) -> None:
        qual = self.qual(node)
        if qual is None:
            self.generic_visit(node)
        else:
            self._check_name(node, qual)

    # -- imports
    def _resolve_relative(self, module: str | None, level: int) -> str:
        if level == 0:
            return module or ""
        pkg = self.mod.name.split(".")
        if not self.mod.is_pkg:
            pkg = pkg[:-1]
        base = pkg[: len(pkg) - (level - 1)]
        return ".".join([*base, module] if module else base)

    def _imported(self, node: ast.AST, target: str) -> None:
        self.imports.append((node.lineno, target))
        if self.type_only or not self.mod.pure:
            return
        root = target.split(".")[0]
        if root in PACKAGES:
            dep = self.mods.get(target)
            if dep is None:
                self._flag(node, "unknown-own-module", target)
            elif not dep.pure:
                self._flag(node, "impure-own-module", target)
        else:
            self._check_name(node, target)

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            if a.asname:
                self.aliases[a.asname] = a.name
            else:
                head = a.name.split(".")[0]
                self.aliases[head] = head
            self._imported(node, a.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        module = self._resolve_relative(node.module, node.level)
        for a in node.names:
            full = f"{module}.{a.name}" if module else a.name
            self.aliases[a.asname or a.name] = full
            own = module.split(".")[0] in PACKAGES
            # `from haskond import wifi` imports haskond.wifi; `from os import system` uses
            # os.system; `from haskond.dsk import X` imports haskond.dsk.
            if own:
                self._imported(node, full if full in self.mods else module)
            else:
                self._imported(node, full)

    def visit_Call(self, node: ast.Call) -> None:
        func = self.qual(node.func)
        arg0 = node.args[0] if node.args else None
        const = arg0.value if isinstance(arg0, ast.Constant) else None
        if func in IMPORTERS:
            if isinstance(const, str):
                self._imported(
                    node,
                    self._resolve_relative(const.lstrip("."), len(const) - len(const.lstrip("."))),
                )
            else:
                self._flag(node, "dynamic-import", func)
        elif func == "builtins.getattr" and len(node.args) >= 2:
            owner = self.qual(node.args[0]) if node.args[0] is not None else None
            attr = node.args[1]
            if owner and isinstance(attr, ast.Constant) and isinstance(attr.value, str):
                self._check_name(node, f"{owner}.{attr.value}")
        fs_method = isinstance(node.func, ast.Attribute) and node.func.attr in FS_METHODS
        if fs_method and (func is None or forbidden_reason(func) is None):
            self._flag(node, "file-io-method", f".{node.func.attr}")
        self.generic_visit(node)


@dataclass(frozen=True, slots=True)
class Report:
    modules: dict[str, Module]
    imports: dict[str, list[tuple[int, str]]]  # module name -> (line, target)
    violations: list[Violation]  # pure-code violations, ALLOWED ones included


def check_tree(root: Path) -> Report:
    """Run every rule over the packages under ``root``."""
    mods = discover(root)
    imports: dict[str, list[tuple[int, str]]] = {}
    violations: list[Violation] = []
    for mod in mods.values():
        checker = _Checker(mod, mods)
        checker.visit(mod.tree)
        imports[mod.name] = checker.imports
        violations += checker.violations
    return Report(mods, imports, violations)


def direction_violations(report: Report, name: str) -> list[str]:
    """Import-direction breaches of one module: haskond -> sensdug, sensdug -> haskond I/O."""
    bad = []
    for line, target in report.imports[name]:
        root = target.split(".")[0]
        if name.startswith("haskond") and root == "sensdug":
            bad.append(f"line {line}: haskond imports {target}")
        if name.startswith("sensdug") and root == "haskond":
            top = ".".join(target.split(".")[:2])
            if top not in SENSDUG_MAY_IMPORT:
                bad.append(f"line {line}: sensdug imports {target}")
    return bad


def unallowed(violations: list[Violation]) -> list[Violation]:
    return [v for v in violations if v.key not in ALLOWED]


REPORT = check_tree(ROOT)
PURE = sorted(m.rel for m in REPORT.modules.values() if m.pure)


# -------------------------------------------------------------------- the project's own tree


def test_pure_set_is_derived_from_markers() -> None:
    assert "haskond/wifi.py" in PURE and "haskond/scanner.py" not in PURE
    for rel in KNOWN_PURE:
        if (ROOT / rel).exists():
            assert rel in PURE, f"{rel} lost its [P] marker: the layering rules no longer check it"


@pytest.mark.parametrize("name", sorted(REPORT.modules))
def test_marker_is_not_both(name: str) -> None:
    mod = REPORT.modules[name]
    assert not (mod.pure and mod.io), f"{mod.rel} is marked both [P] and [IO]"


@pytest.mark.parametrize("rel", PURE)
def test_pure_module_does_no_io(rel: str) -> None:
    bad = [str(v) for v in unallowed(REPORT.violations) if v.rel == rel]
    assert not bad, "pure code breaks the layering rules:\n" + "\n".join(bad)


def test_every_allowed_exception_is_still_used() -> None:
    used = {v.key for v in REPORT.violations}
    stale = [k for k in ALLOWED if k not in used]
    assert not stale, f"ALLOWED entries that match nothing any more (remove them): {stale}"


@pytest.mark.parametrize("name", sorted(REPORT.modules))
def test_import_direction(name: str) -> None:
    bad = direction_violations(REPORT, name)
    assert not bad, f"{REPORT.modules[name].rel}: " + "; ".join(bad)


# -------------------------------------------------------------------- planted violations

PLANTED = {
    # id: (source of a pure module haskond/planted.py, the violation name that must be reported)
    "open": ("x = open('f')", "builtins.open"),
    "print": ("print('x')", "builtins.print"),
    "input": ("x = input()", "builtins.input"),
    "exec": ("exec('1')", "builtins.exec"),
    "eval": ("x = eval('1')", "builtins.eval"),
    "os.system": ("import os\nos.system('ls')", "os.system"),
    "os.popen": ("import os\nos.popen('ls')", "os.popen"),
    "from os import system": ("from os import system\nsystem('ls')", "os.system"),
    "os.environ": ("import os\nx = os.environ['HOME']", "os.environ"),
    "os.getenv": ("import os\nx = os.getenv('HOME')", "os.getenv"),
    "os.path.exists": ("import os.path\nx = os.path.exists('f')", "os.path.exists"),
    "getattr os": ("import os\ngetattr(os, 'system')('ls')", "os.system"),
    "import subprocess": ("import subprocess", "subprocess"),
    "subprocess alias": ("import subprocess as sp\nsp.run(['ls'])", "subprocess.run"),
    "import socket": ("import socket", "socket"),
    "from socket": ("from socket import create_connection", "socket.create_connection"),
    "threading": ("import threading", "threading"),
    "serial": ("import serial", "serial"),
    "time.time": ("import time\nt = time.time()", "time.time"),
    "time.monotonic": ("from time import monotonic\nt = monotonic()", "time.monotonic"),
    "time.sleep": ("import time\ntime.sleep(1)", "time.sleep"),
    "datetime.now": ("from datetime import datetime\nt = datetime.now()", "datetime.datetime.now"),
    "datetime.utcnow": (
        "import datetime\nt = datetime.datetime.utcnow()",
        "datetime.datetime.utcnow",
    ),
    "date.today": ("from datetime import date\nt = date.today()", "datetime.date.today"),
    "np.random.seed": ("import numpy as np\nnp.random.seed(0)", "numpy.random.seed"),
    "np.random.rand": ("import numpy as np\nx = np.random.rand(3)", "numpy.random.rand"),
    "np.random.normal": ("import numpy\nx = numpy.random.normal()", "numpy.random.normal"),
    "from numpy.random": ("from numpy.random import randint", "numpy.random.randint"),
    "import random": ("import random\nx = random.random()", "random"),
    "random.choice": ("import random\nx = random.choice([1])", "random.choice"),
    "import_module": ("import importlib\nm = importlib.import_module('subprocess')", "subprocess"),
    "from importlib": (
        "from importlib import import_module\nm = import_module('socket')",
        "socket",
    ),
    "__import__": ("m = __import__('socket')", "socket"),
    "dynamic import": (
        "import importlib\ndef f(n):\n    return importlib.import_module(n)",
        "importlib.import_module",
    ),
    "import haskond.serialio": ("import haskond.serialio", "haskond.serialio"),
    "from haskond import": ("from haskond import serialio", "haskond.serialio"),
    "from haskond.scanner": ("from haskond.scanner import Scanner", "haskond.scanner"),
    "relative import": ("from . import recorder", "haskond.recorder"),
    "relative from": ("from .serialio import SerialReader", "haskond.serialio"),
    "import_module own": (
        "import importlib\nimportlib.import_module('haskond.serialio')",
        "haskond.serialio",
    ),
    "unmarked module": ("from haskond.unmarked import X", "haskond.unmarked"),
    "missing module": ("from haskond.nothere import X", "haskond.nothere"),
    "read_text": ("from pathlib import Path\nx = Path('f').read_text()", ".read_text"),
    "write_text": ("def f(p):\n    p.write_text('x')", ".write_text"),
    "io.open": ("import io\nf = io.open('f')", "io.open"),
    "sys.stdout": ("import sys\nsys.stdout.write('x')", "sys.stdout.write"),
    "uuid4": ("import uuid\nx = uuid.uuid4()", "uuid.uuid4"),
    "exit": ("exit(1)", "builtins.exit"),
    "sys.exit": ("import sys\nsys.exit(1)", "sys.exit"),
    "logging.basicConfig": ("import logging\nlogging.basicConfig()", "logging.basicConfig"),
    "FileHandler": ("from logging import FileHandler", "logging.FileHandler"),
}

CLEAN = '''\
"""A pure module using only what pure code may.

[P] pure.
"""
import logging
import os
import io
import json
import math
import datetime
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from haskond.wifi import parse_scan
from haskond import dsk

if TYPE_CHECKING:
    from haskond.serialio import SerialReader

log = logging.getLogger(__name__)


def f(seed: int, open: bool, path: os.PathLike[str], text: str) -> float:
    rng = np.random.default_rng(seed)
    name = os.path.join(os.fspath(path), "x.json")
    t = datetime.datetime.fromtimestamp(0.0, tz=datetime.timezone.utc)
    rows = io.StringIO(text).readlines()
    log.info("%s %s %s %s", name, t, rows, json.dumps({}))
    return float(rng.normal()) + math.pi + (1.0 if open else 0.0)
'''


def _plant(tmp_path: Path, files: dict[str, str]) -> Report:
    for rel, text in {
        "haskond/__init__.py": '"""pkg"""\n',
        "haskond/wifi.py": '"""iw text.\n\n[P] pure.\n"""\n',
        "haskond/dsk.py": '"""frames.\n\n[P] pure.\n"""\n',
        "haskond/serialio.py": '"""link.\n\n[IO] shell.\n"""\nimport serial\n',
        "haskond/scanner.py": '"""iw.\n\n[IO] shell.\n"""\nimport subprocess\n',
        "haskond/recorder.py": '"""rec.\n\n[IO] shell.\n"""\n',
        "haskond/unmarked.py": '"""No marker."""\n',
        "sensdug/__init__.py": '"""pkg"""\n',
        **files,
    }.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return check_tree(tmp_path)


@pytest.mark.parametrize("case", sorted(PLANTED))
def test_planted_violation_is_caught(tmp_path: Path, case: str) -> None:
    body, expected = PLANTED[case]
    report = _plant(tmp_path, {"haskond/planted.py": f'"""Planted.\n\n[P] pure.\n"""\n{body}\n'})
    names = [v.name for v in unallowed(report.violations) if v.rel == "haskond/planted.py"]
    assert expected in names, f"{case!r} not caught; reported: {names}"


@pytest.mark.parametrize("case", ["open", "import socket", "from haskond import"])
def test_same_code_in_an_io_module_passes(tmp_path: Path, case: str) -> None:
    body, _ = PLANTED[case]
    report = _plant(tmp_path, {"haskond/shell.py": f'"""Shell.\n\n[IO] shell.\n"""\n{body}\n'})
    assert not report.violations


def test_clean_pure_module_has_no_violation(tmp_path: Path) -> None:
    report = _plant(tmp_path, {"haskond/clean.py": CLEAN})
    assert report.modules["haskond.clean"].pure
    assert not [str(v) for v in report.violations]


def test_allowed_exception_is_exact(tmp_path: Path) -> None:
    """radiomap may read bytes in RadioMap.load, and nowhere else."""
    src = textwrap.dedent('''\
        """Maps.

        [P] pure.
        """
        from pathlib import Path


        class RadioMap:
            def load(self, path):
                return Path(path).read_bytes()

            def peek(self, path):
                return Path(path).read_bytes()
        ''')
    report = _plant(tmp_path, {"haskond/radiomap.py": src})
    assert [(v.scope, v.name) for v in unallowed(report.violations)] == [
        ("RadioMap.peek", ".read_bytes")
    ]


@pytest.mark.parametrize(
    ("rel", "body", "fragment"),
    [
        ("haskond/bad.py", "import sensdug.protocol", "haskond imports sensdug.protocol"),
        ("haskond/bad.py", "from sensdug import agent", "haskond imports sensdug"),
        (
            "haskond/bad.py",
            "import importlib\nimportlib.import_module('sensdug')",
            "imports sensdug",
        ),
        ("sensdug/bad.py", "from haskond.serialio import SerialReader", "imports haskond.serialio"),
        ("sensdug/bad.py", "import haskond.filter", "sensdug imports haskond.filter"),
    ],
)
def test_planted_direction_violation_is_caught(
    tmp_path: Path, rel: str, body: str, fragment: str
) -> None:
    report = _plant(tmp_path, {rel: f'"""Shell.\n\n[IO] shell.\n"""\n{body}\n'})
    name = rel[:-3].replace("/", ".")
    bad = direction_violations(report, name)
    assert any(fragment in b for b in bad), bad


def test_sensdug_may_use_the_shared_modules(tmp_path: Path) -> None:
    body = "from haskond.wifi import parse_scan\nfrom haskond import scanner\nimport haskond.errors"
    report = _plant(tmp_path, {"sensdug/agent.py": f'"""Agent.\n\n[IO]\n"""\n{body}\n'})
    assert direction_violations(report, "sensdug.agent") == []
