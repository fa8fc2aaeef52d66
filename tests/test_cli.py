"""The ``haskond`` command line as a whole: help, version, logging flags, error paths."""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from haskond import __version__
from haskond.cli import build_parser
from haskond.cli_args import log_level
from haskond.cli_run import _run_overrides

ROOT = Path(__file__).resolve().parent.parent
NO_HELP_NEEDED = (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)


def _parsers(
    parser: argparse.ArgumentParser, name: str = "haskond"
) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


def _options() -> list[tuple[str, argparse.Action]]:
    return [
        (f"{name} {'/'.join(a.option_strings) or a.dest}", a)
        for name, parser in _parsers(build_parser())
        for a in parser._actions
        if not isinstance(a, NO_HELP_NEEDED)
    ]


OPTIONS = _options()


@pytest.mark.parametrize(("where", "action"), OPTIONS, ids=[w for w, _ in OPTIONS])
def test_every_option_has_help_with_its_default(where: str, action: argparse.Action) -> None:
    """Before: ``--floor``, ``--ticks-per-rev``, ... had no help text, others no default."""
    assert action.help and action.help.strip(), f"{where}: no help text"
    if action.option_strings and not action.required:
        assert "default" in action.help, f"{where}: the help does not say the default"


def test_every_subcommand_has_a_description() -> None:
    for name, parser in _parsers(build_parser()):
        assert parser.description, f"{name}: no description"
        assert "the only module" not in parser.description  # no code comment as help


def test_help_version_and_log_flags(run_haskond: Any) -> None:
    top = run_haskond("--help")
    assert top.returncode == 0 and "--log-level" in top.stdout and "--verbose" in top.stdout
    assert "the only module" not in top.stdout
    version = run_haskond("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"haskond {__version__}"
    bad = run_haskond("--log-level", "loud", "config", "check", "x.toml")
    assert bad.returncode == 2 and "invalid choice: 'loud'" in bad.stderr


@pytest.mark.parametrize(
    ("flags", "level", "run_level"),
    [
        ([], None, None),
        (["--log-level", "error"], logging.ERROR, "error"),
        (["-v"], logging.DEBUG, "debug"),
        (["-vv"], logging.DEBUG, "debug"),  # the old spelling still works
        (["--verbose", "--log-level", "warning"], logging.DEBUG, "debug"),
    ],
)
def test_log_flags_set_the_level(flags: list[str], level: int | None, run_level: str) -> None:
    """One convention: ``--log-level`` or ``-v`` (= debug), top level; for ``run`` they
    override the config's ``log.level``."""
    args = build_parser().parse_args([*flags, "run", "--map", "m.json"])
    assert log_level(args) == level
    assert _run_overrides(args)["log.level"] == run_level


def test_readme_python_snippet_runs_and_its_scan_is_used(monkeypatch: pytest.MonkeyPatch) -> None:
    """README's "Using the filter" block, run as written from the repository root. Before:
    its BSSIDs were not in any bundled map, so ``update()`` quietly returned False."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Using the filter") :]
    code = section[section.index("```python\n") + len("```python\n") :]
    code = code[: code.index("```")]
    monkeypatch.chdir(ROOT)
    scope: dict[str, Any] = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["used"] is True
    assert scope["pose"].n_particles == 1000


def test_docs_point_at_nothing_outside_the_repository() -> None:
    """README, tests/README.md and docs/ pointed at ../shared/DESIGN.md, not in a clone."""
    for path in [ROOT / "README.md", ROOT / "tests" / "README.md", *(ROOT / "docs").glob("*.md")]:
        if path.name == "helpers-contract.md":
            continue  # the internal API list (not this part's file) names the design notes
        text = path.read_text(encoding="utf-8")
        assert "../shared" not in text and "DESIGN.md" not in text, path


MAP = ROOT / "tests" / "data" / "maps" / "paper_synthetic.json"
LOG = ROOT / "tests" / "data" / "sessions" / "demo.jsonl"


def _files(tmp: Path) -> dict[str, Path]:
    deep = tmp / "deep.json"
    deep.write_text("[" * 100_000)
    doc = json.loads(MAP.read_text(encoding="utf-8"))
    doc["landmarks"][0]["x"] = 10**400
    huge = tmp / "huge.json"
    huge.write_text(json.dumps(doc))
    latin = tmp / "latin.csv"
    latin.write_bytes(b"x_m,y_m,bssid,rss_dbm\n0,0,\xff,-40\n")
    return {"deep": deep, "huge": huge, "latin": latin}


@pytest.mark.parametrize(
    ("argv", "code", "needle"),
    [
        (["map", "report", "{deep}"], 1, "deep.json: not valid JSON: nested too deeply"),
        (["map", "report", "{huge}"], 1, "huge.json: landmark 0 is malformed"),
        (["map", "import", "{tmp}/none.csv", "--out", "{tmp}/m.json"], 1, "none.csv: cannot read"),
        (["map", "import", "{latin}", "--out", "{tmp}/m.json"], 1, "latin.csv: cannot read"),
        (["map", "import", str(LOG), "--out", "{tmp}/m.json"], 1, "needs the columns"),
        (["config", "check", "{tmp}"], 2, "Is a directory"),
        (["replay", "{tmp}", "--map", str(MAP)], 1, "Is a directory"),
        (["replay", str(LOG), "--map", "{deep}"], 1, "nested too deeply"),
        (["replay", str(LOG), "--map", str(MAP), "--out", "{tmp}/no/p.jsonl"], 1, "No such file"),
        (["record", "--serial", "/dev/null", "--baud", "0", "-o", "x"], 2, "must be >= 1: 0"),
        (["record", "--serial", "x", "--wheel-base", "nan", "-o", "x"], 2, "must be > 0"),
        (["listen", "--mqtt", "mqtt://h", "--password-file", "{tmp}/nope"], 2, "cannot read"),
        (["listen", "--mqtt", "http://h"], 2, "--mqtt: 'http://h' is not mqtt://"),
        ([], 2, "the following arguments are required: COMMAND"),
    ],
)
def test_error_paths_are_one_line_without_a_traceback(
    run_haskond: Any, tmp_path: Path, argv: list[str], code: int, needle: str
) -> None:
    """Before: deeply nested JSON and huge numbers in a map gave a RecursionError /
    OverflowError traceback."""
    files = {k: str(v) for k, v in _files(tmp_path).items()}
    proc = run_haskond(*(a.format(tmp=tmp_path, **files) for a in argv), timeout_s=60)
    assert proc.returncode == code, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert needle in last, proc.stderr
    if code == 1:  # the command's own error: exactly one line
        assert proc.stderr.count("\n") == 1 and last.startswith("haskond "), proc.stderr
