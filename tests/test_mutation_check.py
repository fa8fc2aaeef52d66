"""scripts/mutation_check.py's mechanics: a rewrite touches only the copy, a regex that
matches nothing is reported as such, and pytest's failures are read back."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent


def load_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "mutation_check", ROOT / "scripts" / "mutation_check.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["mutation_check"] = mod  # dataclasses look the module up
    spec.loader.exec_module(mod)
    return mod


mc = load_script()


def test_apply_rewrites_the_copy_and_reports_no_match(tmp_path: Path) -> None:
    pkg = tmp_path / "haskond"
    pkg.mkdir()
    (pkg / "a.py").write_text("x = 1.5 * cell\ny = 1.5 * cell\n", encoding="utf-8")
    hit = mc.Mutation("m", "haskond/**/*.py", r"1\.5 \* cell", "3.0 * cell", "d", ())
    changed = mc.apply(hit, tmp_path)
    assert {p.name: n for p, (_, n) in changed.items()} == {"a.py": 2}
    assert (pkg / "a.py").read_text(encoding="utf-8") == "x = 3.0 * cell\ny = 3.0 * cell\n"
    assert changed[pkg / "a.py"][0] == "x = 1.5 * cell\ny = 1.5 * cell\n"  # to restore
    miss = mc.Mutation("n", "haskond/**/*.py", r"no such code", "", "d", ())
    assert mc.apply(miss, tmp_path) == {}


def test_failures_are_read_from_the_pytest_summary() -> None:
    out = "....F\nFAILED tests/t.py::test_a[1] - AssertionError: x\nFAILED tests/t.py::test_b\n"
    assert mc.failures(out) == ["tests/t.py::test_a[1]", "tests/t.py::test_b"]
    assert mc.failures("5 passed") == []


@pytest.fixture
def tiny_tree(tmp_path: Path) -> Path:
    """A package ``haskond`` of one function and a test that pins it, in a fresh tree."""
    (tmp_path / "haskond").mkdir()
    (tmp_path / "haskond" / "__init__.py").write_text("", encoding="utf-8")
    (tmp_path / "haskond" / "calc.py").write_text(
        "def double(x):\n    return 2 * x\n\n\ndef unused():\n    return 7\n", encoding="utf-8"
    )
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_calc.py").write_text(
        "from haskond.calc import double\n\n\ndef test_double():\n    assert double(3) == 6\n",
        encoding="utf-8",
    )
    return tmp_path


@pytest.mark.parametrize(
    ("regex", "replacement", "status"),
    [
        (r"return 2 \* x", "return 3 * x", "caught"),
        (r"return 7", "return 8", "NOT caught"),
        (r"return 4 \* x", "return 5 * x", "pattern not found"),
    ],
)
def test_check_runs_the_tests_in_the_copy(
    tiny_tree: Path, regex: str, replacement: str, status: str
) -> None:
    before = (tiny_tree / "haskond" / "calc.py").read_text(encoding="utf-8")
    m = mc.Mutation("m", "haskond/**/*.py", regex, replacement, "d", ("tests/test_calc.py",))
    o = mc.check(m, sys.executable, tiny_tree, golden=False, timeout_s=120.0)
    assert o.status == status, o
    if status == "caught":
        assert o.caught_by == "tests/test_calc.py::test_double"
    assert o.files == ({} if status == "pattern not found" else {"haskond/calc.py": 1})
    assert (tiny_tree / "haskond" / "calc.py").read_text(encoding="utf-8") == before  # restored


@pytest.mark.parametrize("m", mc.MUTATIONS, ids=lambda m: m.name)
def test_every_mutation_still_applies_to_the_tree(m: object) -> None:
    # a refactor that moves the mutated code makes the check report "pattern not found"
    # (never "caught"); this says so at once, without running the mutation
    assert isinstance(m, mc.Mutation)
    hits = {
        str(p.relative_to(ROOT)): len(re.findall(m.regex, p.read_text(encoding="utf-8")))
        for p in sorted(ROOT.glob(m.glob))
    }
    assert sum(hits.values()) > 0, f"{m.name}: its regex matches nothing under {m.glob}"
    assert m.tests and all((ROOT / t.split("::")[0]).is_file() for t in m.tests), m.tests


def test_the_golden_tests_are_set_aside_unless_asked(tmp_path: Path) -> None:
    # a tree whose only failing tests are the golden ones, under their real ids
    (tmp_path / "tests").mkdir()
    names = {node.split("::")[1] for node in mc.GOLDEN_TESTS}
    body = "".join(f"def {name}():\n    assert False\n\n\n" for name in sorted(names))
    (tmp_path / "tests" / "test_replay.py").write_text(
        body + "def test_other():\n    assert True\n", encoding="utf-8"
    )
    tests = ("tests/test_replay.py",)
    rc, out = mc.run_pytest(sys.executable, tmp_path, tests, False, 120.0, stop_first=False)
    assert rc == 0, out
    rc, out = mc.run_pytest(sys.executable, tmp_path, tests, True, 120.0, stop_first=False)
    assert rc == 1 and sorted(mc.failures(out)) == sorted(mc.GOLDEN_TESTS)


def test_the_golden_tests_exist() -> None:
    # a renamed golden test would silently come back into every mutation run
    assert len(mc.GOLDEN_TESTS) == 2
    for node in mc.GOLDEN_TESTS:
        path, name = node.split("::")
        assert f"def {name}(" in (ROOT / path).read_text(encoding="utf-8"), node
