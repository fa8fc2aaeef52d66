"""Drift alarms from fixed nodes (``sensdug.apchanges``, ``konsens aps changes``).

Crafted node histories (an AP replaced, one whose level drops 10 dB, a steady one with
ordinary scatter, a robot's scans that must not count), pure and through the real command
line against the real MongoDB wire server (tests/realparts_mongo.py).
"""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from realparts_mongo import MongoServer, free_port, mongo_db, mongo_server  # noqa: F401

from sensdug.apchanges import DAY_S, ChangeOptions, detect_changes

T0 = 1_700_000_000.0
STEADY, DROPS, OLD, NEW = (f"02:00:00:00:00:0{k}" for k in range(4))


def node_doc(t: float, readings: dict[str, float], node: str = "node-a", **pos: Any) -> dict:
    p = {"x": 1.0, "y": 2.0, "floor": 0, "map": "lab", **pos}
    return {
        "v": 1,
        "msg_id": f"{node}-{t}",
        "node": node,
        "tech": "wifi",
        "t": t,
        "pos": p,
        "readings": [{"mac": m, "rss": v} for m, v in readings.items()],
    }


def history(rng: np.random.Generator) -> list[dict]:
    """Three days of a node scanning every 10 min: on day 2 OLD is replaced by NEW and
    DROPS loses 10 dB; STEADY scatters by 2 dB throughout."""
    docs = []
    for day in range(3):
        for k in range(144):
            t = T0 + day * DAY_S + k * 600.0
            r = {STEADY: -60 + rng.normal(0, 2), DROPS: -55 + rng.normal(0, 2)}
            if day >= 2:
                r[DROPS] -= 10.0
                r[NEW] = -70 + rng.normal(0, 2)
            else:
                r[OLD] = -65 + rng.normal(0, 2)
            docs.append(node_doc(t, r))
    return docs


def test_replaced_and_shifted_aps_are_listed_with_when() -> None:
    changes, skipped = detect_changes(history(np.random.default_rng(0)))
    assert skipped == 0
    got = {(c.mac, c.change) for c in changes}
    assert got == {(OLD, "vanished"), (NEW, "appeared"), (DROPS, "shifted")}
    assert all(c.t_s == T0 + 2 * DAY_S for c in changes)
    drop = next(c for c in changes if c.change == "shifted")
    assert drop.shift_db == pytest.approx(-10.0, abs=1.0)


def test_since_lists_only_later_changes_but_uses_earlier_scans_as_reference() -> None:
    docs = history(np.random.default_rng(1))
    assert len(detect_changes(docs, since=T0 + 2 * DAY_S)[0]) == 3
    assert detect_changes(docs, since=T0 + 2 * DAY_S + 1)[0] == []


def test_robot_scans_and_malformed_documents_are_not_references() -> None:
    docs = history(np.random.default_rng(2))
    robot = node_doc(T0 + 2 * DAY_S, {STEADY: -20.0}, node="robot", cov=[0.1, 0.0, 0.1])
    broken = {"node": "node-a", "t": "yesterday", "pos": {"x": 1}, "readings": []}
    changes, skipped = detect_changes([*docs, *[robot] * 50, broken])
    assert skipped == 51
    assert STEADY not in {c.mac for c in changes}


def test_a_moved_node_is_a_new_reference() -> None:
    """Scans of one node at another position are compared among themselves only."""
    day0 = [node_doc(T0 + k * 600.0, {OLD: -50.0}) for k in range(10)]
    day1 = [node_doc(T0 + DAY_S + k * 600.0, {NEW: -50.0}, x=9.0) for k in range(10)]
    assert detect_changes([*day0, *day1])[0] == []


def test_bad_options_are_refused() -> None:
    with pytest.raises(ValueError):
        ChangeOptions(rate_low=0.6, rate_high=0.5)


def konsens(*args: str) -> subprocess.CompletedProcess[str]:
    code = "import sys; from sensdug.cli import konsens_main; sys.exit(konsens_main())"
    return subprocess.run(
        [sys.executable, "-c", code, "aps", "changes", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_lists_changes_from_mongo(mongo_server: MongoServer, mongo_db: str) -> None:  # noqa: F811
    with mongo_server.client() as client:
        client[mongo_db]["RFKON_MB_WiFi"].insert_many(history(np.random.default_rng(3)))
    out = konsens("--mongo", mongo_server.uri, "--db", mongo_db, "--json")
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert {(r["mac"], r["change"]) for r in rows} == {
        (OLD, "vanished"),
        (NEW, "appeared"),
        (DROPS, "shifted"),
    }
    assert "3 changes" in out.stderr
    text = konsens("--mongo", mongo_server.uri, "--db", mongo_db, "--since", "2100-01-01")
    assert text.returncode == 0 and text.stdout == ""


def test_cli_unreachable_is_one_line_exit_1() -> None:
    uri = f"mongodb://127.0.0.1:{free_port()}/?serverSelectionTimeoutMS=300"
    out = konsens("--mongo", uri)
    assert out.returncode == 1
    assert out.stderr.count("\n") == 1 and "konsens aps changes: error" in out.stderr
