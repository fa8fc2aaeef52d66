"""The radio map quality report (haskond.mapreport) and `haskond map report` (text, JSON, PNG)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from haskond.cli import main
from haskond.errors import RadioMapError
from haskond.mapreport import report_map
from haskond.radiomap import RadioMap

A, B, C = "02:00:00:00:00:01", "02:00:00:00:00:02", "02:00:00:00:00:03"
NAN = np.nan


def grid_map(hole: tuple[int, int] | None = None) -> RadioMap:
    """A 5 x 4 grid, 1.5 m apart; AP A heard everywhere, B on the left half, C at (0, 0)
    only; ``hole`` (column, row) removes that landmark."""
    pos, rss, n_scans = [], [], []
    for i in range(5):
        for j in range(4):
            if (i, j) == hole:
                continue
            pos.append((1.5 * i, 1.5 * j))
            rss.append([-50.0 - i, -60.0 if i < 2 else NAN, -70.0 if (i, j) == (0, 0) else NAN])
            n_scans.append(3 + i)
    rss_a = np.array(rss)
    count = np.where(np.isnan(rss_a), 0, 2)
    return RadioMap(pos, [A, B, C], rss_a, count=count, n_scans=n_scans, margin_m=0.75)


def test_report_figures() -> None:
    r = report_map(grid_map())
    assert (r.n_landmarks, r.n_aps) == (20, 3)
    assert r.median_spacing_m == pytest.approx(1.5)
    assert r.samples_known == "n_scans"
    assert r.samples_per_landmark == tuple(3 + i for i in range(5) for _ in range(4))
    assert r.aps_per_landmark[0] == 3 and r.aps_per_landmark[-1] == 1
    assert r.landmarks_per_ap == (20, 8, 1)
    assert r.single_landmark_aps == (C,)
    assert r.most_heard_ap == A
    assert (r.grid.nx, r.grid.ny) == (5, 4)
    assert r.grid.empty == ()  # the grid tiles the bounds, one landmark per cell


def test_a_missing_landmark_is_an_empty_cell() -> None:
    r = report_map(grid_map(hole=(2, 1)))
    assert r.n_landmarks == 19
    assert len(r.grid.empty) == 1
    x, y = r.grid.empty[0]
    assert (x, y) == pytest.approx((3.0, 1.5))  # the centre of the hole's cell
    assert "cells without data: 1 of 20" in r.text()


def test_samples_from_count_without_n_scans_and_unknown_without_either() -> None:
    m = RadioMap([(0, 0), (2, 0)], [A], [[-50.0], [-60.0]], count=[[4], [2]])
    assert report_map(m).samples_per_landmark == (4, 2)
    bare = report_map(RadioMap([(0, 0), (2, 0)], [A], [[-50.0], [-60.0]]))
    assert bare.samples_per_landmark is None and bare.samples_known == "none"
    assert "samples per landmark: unknown" in bare.text()


def test_choose_ap() -> None:
    r = report_map(grid_map())
    assert r.choose_ap(None) == A
    assert r.choose_ap(B.upper()) == B
    with pytest.raises(RadioMapError, match="no AP 02:00:00:00:00:09"):
        r.choose_ap("02:00:00:00:00:09")


def test_cli_report_text_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "map.json"
    grid_map(hole=(4, 3)).save(path)
    assert main(["map", "report", str(path)]) == 0
    out = capsys.readouterr().out
    assert "landmarks: 19, APs: 3" in out
    assert f"APs heard at only one landmark: 1: {C}" in out
    assert main(["map", "report", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["grid"]["empty_cells"] == 1 and doc["single_landmark_aps"] == [C]
    assert doc["samples_per_landmark"] == {"min": 3.0, "median": 5.0, "max": 7.0}
    assert main(["map", "report", str(tmp_path / "missing.json")]) == 1
    assert "cannot read" in capsys.readouterr().err


def test_cli_report_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib", reason="the plot extra (matplotlib) is not installed")
    path, png = tmp_path / "map.json", tmp_path / "map.png"
    grid_map(hole=(2, 1)).save(path)
    assert main(["map", "report", str(path), "--png", str(png), "--ap", B]) == 0
    assert f"AP {B}" in capsys.readouterr().err
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert main(["map", "report", str(path), "--png", str(png), "--ap", "02:00:00:00:00:77"]) == 1


def test_without_matplotlib_a_clear_message(tmp_path: Path) -> None:
    """A child interpreter where `import matplotlib` fails (sys.modules entry None)."""
    path = tmp_path / "map.json"
    grid_map().save(path)
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "from haskond.cli import main\n"
        "sys.exit(main(sys.argv[1:]))"
    )

    def run(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-c", code, "map", "report", str(path), *extra],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    plain = run()
    assert plain.returncode == 0 and "landmarks: 20" in plain.stdout
    asked = run("--png", str(tmp_path / "x.png"))
    assert asked.returncode == 2
    assert "matplotlib is not installed" in asked.stderr and "rfkon[plot]" in asked.stderr
    assert "landmarks: 20" in asked.stdout  # the report itself is still given
