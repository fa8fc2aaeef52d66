"""The drift section of `haskond map report --changes` (issue 14 part 4).

A crafted changes file (a map AP shifted, a map AP vanished at two nodes, an AP the map
does not know appeared, and hostile lines) through the real command line on the bundled
map; each hostile line alone through the pure reader; and end to end: the real
`konsens aps changes --json` against nx-27017 piped into `haskond map report --changes -`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from realparts_mongo import MongoServer, mongo_db, mongo_server  # noqa: F401

from haskond.mapreport import MAX_CHANGE_LINE_BYTES, ChangeReadStats, read_changes

MAP = Path(__file__).parent / "data" / "maps" / "paper_synthetic.json"  # 81 landmarks, 5 APs
AP1, AP2, AP3 = "02:00:00:00:00:01", "02:00:00:00:00:02", "02:00:00:00:00:03"
UNKNOWN = "02:00:00:00:00:99"
T0 = 1_700_000_000.0  # 2023-11-14T22:13:20Z
DAY_S = 86400.0
Run = Callable[..., subprocess.CompletedProcess[str]]


def change(mac: str, kind: str, before: float | None, after: float | None, **kw: Any) -> dict:
    doc = {
        "t": T0,
        "node": "node-a",
        "pos": {"x": 1.0, "y": 2.0, "floor": 0, "map": "lab"},
        "mac": mac,
        "change": kind,
        "before_dbm": before,
        "after_dbm": after,
        "shift_db": None if before is None or after is None else after - before,
        "rate_before": 1.0,
        "rate_after": 1.0,
    }
    return doc | kw


GOOD = [
    change(AP1.upper(), "shifted", -55.0, -65.0),
    change(AP2, "vanished", -60.0, None, node="node-b", t=T0 + 60),
    change(AP2, "vanished", -62.0, None),
    change(UNKNOWN, "appeared", None, -70.0),
]

# (line bytes, what the one-line reason says)
HOSTILE: list[tuple[bytes, str]] = [
    (b"not json", "not JSON"),
    (b"[" * 30_000 + b"]" * 30_000, "not JSON: nested too deeply"),
    (b"1" * 5000, "not JSON"),  # an integer over Python's 4,300-digit limit
    (json.dumps(change(AP3, "appeared", None, -60.0, t=10**400)).encode(), "'t' is out of range"),
    (json.dumps(change(AP3, "appeared", None, -60.0, t=1e300)).encode(), "'t' must be a finite"),
    (b'{"t": Infinity}', "'t' must be a finite"),
    (json.dumps(change(AP3, "appeared", None, -60.0, node="\ud800")).encode(), "lone surrogate"),
    (b'{"node": "\xff\xfe"}', "not UTF-8"),
    (b'{"node": "a\x00b"}', "not JSON"),  # a raw NUL inside a string
    (json.dumps(change(AP3, "appeared", None, -60.0, node="a\x1b[2Jb")).encode(), "control"),
    (json.dumps(change("not-a-mac", "appeared", None, -60.0)).encode(), "'mac' must be a MAC"),
    (json.dumps(change(AP3, "exploded", None, -60.0)).encode(), "'change' must be one of"),
    (json.dumps(change(AP3, "shifted", -50.0, None)).encode(), "needs 'before_dbm'"),
    (json.dumps(change(AP3, "shifted", -50.0, 40.0)).encode(), "'after_dbm' must be a finite"),
    (json.dumps(change(AP3, "appeared", None, -60.0, pos=[1, 2])).encode(), "'pos' must be"),
    (json.dumps(change(AP3, "appeared", None, -60.0, pos={"x": 1, "y": 2})).encode(), "floor"),
    (b"[1, 2, 3]", "must be a JSON object"),
    (b" " * (MAX_CHANGE_LINE_BYTES + 10) + b"{}", f"longer than {MAX_CHANGE_LINE_BYTES} bytes"),
]


@pytest.mark.parametrize(("line", "why"), HOSTILE, ids=[w for _, w in HOSTILE])
def test_each_hostile_line_is_a_counted_one_line_skip(line: bytes, why: str) -> None:
    stats = ChangeReadStats()
    assert read_changes([b"\n", line], stats, where="f line") == []
    assert (stats.lines, stats.skipped) == (1, 1)
    (reason,) = stats.errors
    assert reason.startswith("f line 2: ") and why in reason, reason
    assert "\n" not in reason and len(reason) < 200


def write_changes(path: Path, docs: list[dict], hostile: list[bytes]) -> None:
    """Good lines first, then a blank line, then the hostile ones, then an overlong line of
    1 MiB without JSON (the reader must not hold it), then the good lines again."""
    good = b"".join(json.dumps(d).encode() + b"\n" for d in docs)
    path.write_bytes(good + b"\n" + b"\n".join(hostile) + b"\n" + b"x" * 2**20 + b"\n" + good)


def test_report_lists_changes_per_map_ap_and_unknown_ap(tmp_path: Path, run_haskond: Run) -> None:
    path = tmp_path / "changes.jsonl"
    write_changes(path, GOOD, [line for line, _ in HOSTILE])
    out = run_haskond("map", "report", str(MAP), "--changes", str(path), "--json")
    assert out.returncode == 0, out.stderr
    drift = json.loads(out.stdout)["drift"]
    n_bad = len(HOSTILE) + 1
    assert (drift["lines"], drift["lines_skipped"]) == (2 * len(GOOD) + n_bad, n_bad)
    assert (drift["changes"], drift["duplicates"]) == (len(GOOD), len(GOOD))  # listed once
    assert [(a["mac"], a["landmarks"]) for a in drift["map_aps"]] == [(AP1, 81), (AP2, 81)]
    ap1, ap2 = drift["map_aps"]
    shift = ap1["changes"][0]
    assert (shift["change"], shift["shift_db"], shift["node"]) == ("shifted", -10.0, "node-a")
    assert shift["t"] == "2023-11-14T22:13:20Z" and shift["t_s"] == T0
    assert shift["pos"] == {"x": 1.0, "y": 2.0, "floor": 0, "map": "lab"}
    # by time: node-a's vanishing at T0 before node-b's at T0 + 60
    assert [(c["node"], c["t"]) for c in ap2["changes"]] == [
        ("node-a", "2023-11-14T22:13:20Z"),
        ("node-b", "2023-11-14T22:14:20Z"),
    ]
    (unknown,) = drift["unknown_aps"]
    assert unknown["mac"] == UNKNOWN and "landmarks" not in unknown
    assert unknown["changes"][0]["change"] == "appeared"
    # the skipped lines by number on stderr, one line each, then the count of the rest
    err = out.stderr.splitlines()
    first_bad = len(GOOD) + 2  # after the good lines and the blank one
    assert err[0].startswith(f"haskond map report: skipped {path} line {first_bad}: not JSON")
    assert err[1] == (
        f"haskond map report: skipped {path} line {first_bad + 1}: not JSON: nested too deeply"
    )
    assert err[-1] == f"haskond map report: skipped {n_bad - 10} more lines"
    assert len(err) == 11

    text = run_haskond("map", "report", str(MAP), "--changes", str(path))
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    assert (
        f"drift alarms: {len(GOOD)} changes of 2 map APs and 1 AP not in the map; "
        f"{n_bad} of {2 * len(GOOD) + n_bad} lines skipped"
    ) in lines
    assert (
        f"  map AP {AP1} (heard at 81 of 81 landmarks): shifted -10.0 dB at node-a "
        "2023-11-14T22:13:20Z"
    ) in lines
    assert (
        f"  map AP {AP2} (heard at 81 of 81 landmarks): vanished at node-a "
        "2023-11-14T22:13:20Z, vanished at node-b 2023-11-14T22:14:20Z"
    ) in lines
    assert f"  AP not in the map {UNKNOWN}: appeared at node-a 2023-11-14T22:13:20Z" in lines


def test_without_changes_no_drift_section(run_haskond: Run) -> None:
    out = run_haskond("map", "report", str(MAP), "--json")
    assert out.returncode == 0 and "drift" not in json.loads(out.stdout)
    assert "drift" not in run_haskond("map", "report", str(MAP)).stdout


def test_an_unreadable_changes_file_is_one_line_exit_1(tmp_path: Path, run_haskond: Run) -> None:
    out = run_haskond("map", "report", str(MAP), "--changes", str(tmp_path / "missing.jsonl"))
    assert out.returncode == 1 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and "haskond map report: error:" in out.stderr


def node_history(rng: np.random.Generator) -> list[dict]:
    """Three days of node-a scanning every 10 min at (1, 2): on day 2 AP1 loses 10 dB, AP2
    is gone and UNKNOWN appears; AP3 scatters by 2 dB throughout."""
    docs = []
    for day in range(3):
        for k in range(144):
            t = T0 + day * DAY_S + k * 600.0
            r = {AP3: -60 + rng.normal(0, 2), AP1: -55 + rng.normal(0, 2)}
            if day >= 2:
                r[AP1] -= 10.0
                r[UNKNOWN] = -70 + rng.normal(0, 2)
            else:
                r[AP2] = -65 + rng.normal(0, 2)
            docs.append(
                {
                    "v": 1,
                    "msg_id": f"node-a-{t}",
                    "node": "node-a",
                    "tech": "wifi",
                    "t": t,
                    "pos": {"x": 1.0, "y": 2.0, "floor": 0, "map": "lab"},
                    "readings": [{"mac": m, "rss": v} for m, v in r.items()],
                }
            )
    return docs


def test_konsens_aps_changes_piped_into_map_report(
    mongo_server: MongoServer,  # noqa: F811
    mongo_db: str,  # noqa: F811
) -> None:
    with mongo_server.client() as client:
        client[mongo_db]["RFKON_MB_WiFi"].insert_many(node_history(np.random.default_rng(4)))
    konsens_code = "import sys; from sensdug.cli import konsens_main; sys.exit(konsens_main())"
    konsens_argv = ["aps", "changes", "--mongo", mongo_server.uri, "--db", mongo_db, "--json"]
    report_argv = ["-m", "haskond", "map", "report", str(MAP), "--changes", "-", "--json"]
    with subprocess.Popen(
        [sys.executable, "-c", konsens_code, *konsens_argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=os.environ,
    ) as konsens:
        assert konsens.stdout is not None
        report = subprocess.run(
            [sys.executable, *report_argv],
            stdin=konsens.stdout,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        konsens.stdout.close()
        _, konsens_err = konsens.communicate(timeout=120)
    assert konsens.returncode == 0, konsens_err
    assert b"3 changes" in konsens_err
    assert report.returncode == 0 and report.stderr == "", report.stderr
    drift = json.loads(report.stdout)["drift"]
    assert (drift["lines"], drift["lines_skipped"]) == (3, 0)
    got = {
        (a["mac"], a.get("landmarks"), c["change"], c["node"], c["t"])
        for a in drift["map_aps"] + drift["unknown_aps"]
        for c in a["changes"]
    }
    day2 = "2023-11-16T22:13:20Z"
    assert got == {
        (AP1, 81, "shifted", "node-a", day2),
        (AP2, 81, "vanished", "node-a", day2),
        (UNKNOWN, None, "appeared", "node-a", day2),
    }
    assert drift["map_aps"][0]["changes"][0]["shift_db"] == pytest.approx(-10.0, abs=1.0)


def test_long_lists_are_cut_and_counted() -> None:
    from haskond.mapreport import report_map
    from haskond.radiomap import RadioMap

    docs = [change(AP1, "vanished", -60.0, None, node=f"n{k}") for k in range(3)]
    docs += [change(AP2, "vanished", -60.0, None), change(UNKNOWN, "appeared", None, -70.0)]
    changes = read_changes(json.dumps(d) for d in docs)
    text = report_map(RadioMap.load(MAP), changes).text(max_listed=1).splitlines()
    assert text[-4:] == [
        "drift alarms: 5 changes of 2 map APs and 1 AP not in the map",
        f"  map AP {AP1} (heard at 81 of 81 landmarks): vanished at n0 2023-11-14T22:13:20Z"
        " and 2 more",
        "  and 1 more map APs",
        f"  AP not in the map {UNKNOWN}: appeared at node-a 2023-11-14T22:13:20Z",
    ]
