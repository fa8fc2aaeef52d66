"""Smoke test of ``bench/map_aging.py``: a tiny run gives every policy's figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "uji_longterm"


@pytest.mark.skipif(not (DATA / "01").is_dir(), reason=f"{DATA} is not here")
def test_tiny_run_gives_every_block() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "map_aging.py"), "--json", "--months", "2", "3",
         "--floors", "5", "--particles", "200", "--max-steps", "40"],
        capture_output=True, text=True, timeout=600, check=True,
    )  # fmt: skip
    r = json.loads(out.stdout)
    for group in ("floor5", "both"):
        for policy in ("stale", "fresh", "self", "self_no_nodes"):
            block = r[group][policy]
            assert block["mean_m"] > 0 and block["p95_m"] > 0
            assert [m["month"] for m in block["per_month"]] == [2, 3]
        assert set(r[group]["control"]) == {"stale02", "self02"}
        assert r[group]["stale_calibrated"]["mean_m"] > 0  # the default offset option
    assert r["params"]["offset_opts"] == {"rss_offset": "estimate"}
    assert r["offset8db"]["with_estimate"]["mean_m"] > 0
    assert r["offset8db"]["without_estimate"]["mean_m"] > 0
    assert {u["month"] for u in r["updates"]["self"]} == {2, 3}
