"""Mutation check: do the tests catch small deliberate bugs? (``scripts/mutation-check``)

Copies the tree (git's tracked and untracked-but-not-ignored files; never ``.venv``) to a
temporary directory once, then for each mutation below: rewrites the matching files of the
copy with a regular expression, runs pytest on the mutation's test files (``-x -q``) with
the copy first on ``PYTHONPATH``, records ``caught`` (pytest exit 1: a test failed),
``NOT caught`` (exit 0), ``pattern not found`` (the regex matched nothing: the code moved;
update the mutation) or ``error`` (any other exit: collection or usage error, timeout), and
restores the files. The working tree is never written. The tests that compare with a replay
golden exactly (``GOLDEN_TESTS``) are left out unless ``--golden``: the point is whether
behaviour tests catch the bug. A baseline run of
the unmutated copy comes first; if it fails, nothing is reported as caught.

    scripts/mutation-check [--only NAME ...] [--golden] [--exclude FILE ...] [--json]
                           [--timeout S] [--list]

Each mutation is (name, file glob, regex, replacement, description, test files).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Tests that compare with a replay golden exactly: any change of the filter's numbers
# fails them, so they say nothing about whether behaviour tests catch a slip.
GOLDEN_TESTS = (
    "tests/test_replay.py::test_replay_matches_golden",
    "tests/test_replay.py::test_cli_out_dash_writes_json_lines_to_stdout",
)
BEHAVIOUR = "tests/test_filter_behaviour.py"
FILTER_TESTS = ("tests/test_filter.py",)
MEAS_TESTS = ("tests/test_measurement.py",)
DEMO_TESTS = ("tests/test_demo_seeds.py", "tests/test_replay.py")
ESTIMATE_TESTS = ("tests/test_estimate.py",)
RECOVERY_TESTS = ("tests/test_recovery.py",)


@dataclass(frozen=True, slots=True)
class Mutation:
    """A small deliberate bug: ``regex`` -> ``replacement`` in every file matching ``glob``."""

    name: str
    glob: str
    regex: str
    replacement: str
    description: str
    tests: tuple[str, ...]


MUTATIONS = (
    Mutation(
        "converged-heading-off",
        "haskond/**/*.py",
        r"return travel_m < self\.converged_heading_after_m or resultant >= "
        r"self\.converged_heading_r",
        "return True",
        "the heading rule of `converged` switched off",
        (BEHAVIOUR, *ESTIMATE_TESTS, *FILTER_TESTS),
    ),
    Mutation(
        "sigma-max-clip-removed",
        "haskond/**/*.py",
        r"np\.clip\(sigma, o\.sigma_min_dbm, o\.sigma_max_dbm\)",
        "np.clip(sigma, o.sigma_min_dbm, None)",
        "the sigma_max_dbm clip of the map's std removed",
        (BEHAVIOUR, *MEAS_TESTS, *FILTER_TESTS),
    ),
    Mutation(
        "paper-dy-sign",
        "haskond/**/*.py",
        r"(np\.multiply\(cs\[1\], float\(dy_m\), out=tmp\)\n\s*xy\[0\]) -= tmp"
        r"(\n\s*np\.multiply\(cs\[0\], float\(dy_m\), out=tmp\)\n\s*xy\[1\]) \+= tmp",
        r"\1 += tmp\2 -= tmp",
        "the sign of the paper preset's lateral (dy) motion flipped",
        (BEHAVIOUR, *FILTER_TESTS),
    ),
    Mutation(
        "heading-atan2-swapped",
        "haskond/**/*.py",
        r"math\.atan2\(float\(mom\[4\]\), float\(mom\[3\]\)\)",
        "math.atan2(float(mom[3]), float(mom[4]))",
        "the heading estimate's atan2 arguments swapped (whole set and cluster)",
        (BEHAVIOUR, *FILTER_TESTS),
    ),
    Mutation(
        "cluster-heading-atan2-swapped",
        "haskond/**/*.py",
        r"cth = math\.atan2\(float\(mom\[4\]\), float\(mom\[3\]\)\)",
        "cth = math.atan2(float(mom[3]), float(mom[4]))",
        "the cluster (mean-shift) heading's atan2 arguments swapped, only there",
        (BEHAVIOUR, *FILTER_TESTS),
    ),
    Mutation(
        "cluster-radius-doubled",
        "haskond/**/*.py",
        r"F32\(\(1\.5 \* cell\) \*\* 2\)",
        "F32((3.0 * cell) ** 2)",
        "the cluster radius doubled (1.5 -> 3 cells)",
        (BEHAVIOUR, *FILTER_TESTS),
    ),
    Mutation(
        "matern12-length-doubled",
        "haskond/**/*.py",
        r"return np\.exp\(-d / length_m\)",
        "return np.exp(-d / (2.0 * length_m))",
        "the Matérn-1/2 kernel's length doubled",
        (BEHAVIOUR, *MEAS_TESTS),
    ),
    Mutation(
        "motion-noise-x10",
        "haskond/**/*.py",
        r"a1, a2, a3, a4 = self\.alpha\n",
        "a1, a2, a3, a4 = (100.0 * a for a in self.alpha)  # sd x 10\n",
        "the AMCL motion noise x 10 (variances x 100)",
        (BEHAVIOUR, *FILTER_TESTS),
    ),
    Mutation(
        "recovery-gap-x3",
        "haskond/**/*.py",
        r"frac = \(z - self\.gap_lo\) / \(self\.gap_hi - self\.gap_lo\)",
        "frac = (z - 3 * self.gap_lo) / (3 * self.gap_hi - 3 * self.gap_lo)",
        "the sensor-resetting gap thresholds x 3 (a slow recovery)",
        (*RECOVERY_TESTS, *FILTER_TESTS),
    ),
    Mutation(
        "converged-weight-ignored",
        "haskond/**/*.py",
        r"if not weight > 0\.0 or weight < self\.converged_weight \* total:",
        "if not weight > 0.0:",
        "`converged` no longer asks for the weight within the promised radius",
        (BEHAVIOUR, *ESTIMATE_TESTS, *FILTER_TESTS, *DEMO_TESTS),
    ),
    Mutation(
        "converged-support-ignored",
        "haskond/**/*.py",
        r"if int\(np\.count_nonzero\(mask\)\) < self\.converged_support \* self\.n:",
        "if False:",
        "`converged` no longer asks for the particles' (unweighted) support within the radius",
        (*ESTIMATE_TESTS, "tests/test_demo_seeds.py"),
    ),
    Mutation(
        "cov-spread-factor-ignored",
        "haskond/**/*.py",
        r"cov\[:2, :2\] \*= a\n",
        "pass\n",
        "the reported covariance no longer multiplies the particles' x-y spread",
        (*ESTIMATE_TESTS, *FILTER_TESTS),
    ),
    Mutation(
        "cov-still-scans-ignored",
        "haskond/**/*.py",
        r"a = self\.spread_factor \* math\.sqrt\("
        r"min\(max\(still_scans, 1\), self\.still_scans_cap\)\)",
        "a = self.spread_factor",
        "the reported spread of a robot standing still no longer widens with its scans there",
        (BEHAVIOUR, *ESTIMATE_TESTS),
    ),
    Mutation(
        "reset-gaussian-map-term-kept",
        "haskond/**/*.py",
        r"if map_var > 0\.0 or spread != 1\.0:",
        "if False:",
        "`reset_gaussian` no longer takes the map term and the spread factor out of the "
        "covariance handed back",
        FILTER_TESTS,
    ),
    Mutation(
        "detection-term-sign",
        "haskond/**/*.py",
        r"c_obs = c_obs \+ np\.log\(p_det\) - miss",
        "c_obs = c_obs - np.log(p_det) - miss",
        "the sign of a detected AP's detection-rate term log(p_det) flipped",
        (*MEAS_TESTS, BEHAVIOUR),
    ),
    Mutation(
        "detection-beta-prior-dropped",
        "haskond/**/*.py",
        r"return \(c \+ prior_scans \* p_ap\) / \(n \+ prior_scans\)",
        "return c / n",
        "the Beta prior of the landmarks' detection rates dropped (raw c / n)",
        (*MEAS_TESTS, BEHAVIOUR),
    ),
    Mutation(
        "recovery-outliers-learnt",
        "haskond/**/*.py",
        r"if d > self\.learn_z \* std:",
        "if False:",
        "the recovery trigger learns an outlying gap at full weight (a lost spell becomes normal)",
        (*RECOVERY_TESTS, *FILTER_TESTS),
    ),
    # --- cli ---
    Mutation(
        "radiomap-negative-count-accepted",
        "haskond/radiomap.py",
        r"or np\.any\(c < 0\) ",
        "",
        "RadioMap accepts negative detection counts",
        ("tests/test_radiomap.py",),
    ),
    # --- sensdug ---
    Mutation(
        "outbox-duplicate-bytes-counted",
        "haskond/outbox.py",
        r"if trim is None:  # already queued\n(\s*)return True",
        r"if trim is None:  # already queued\n\1self._bytes += len(line)\n\1return True",
        "the outbox counts the bytes of an ignored duplicate msg_id (drops an old line early)",
        ("tests/test_sensdug.py",),
    ),
    # --- daemon ---
    Mutation(
        "will-not-retained",
        "haskond/mqtt.py",
        r"c\.will_set\(will\.topic, will\.payload, qos=will\.qos, retain=True\)",
        "c.will_set(will.topic, will.payload, qos=will.qos, retain=False)",
        "the last will published with retain=False (a later subscriber never sees offline)",
        ("tests/test_mqtt.py",),
    ),
    Mutation(
        "status-not-retained",
        "haskond/publisher.py",
        r"self\.link\.publish\(self\.topics\.status, dumps\(msg\), qos=1, retain=True\)",
        "self.link.publish(self.topics.status, dumps(msg), qos=1, retain=False)",
        "the online status published with retain=False (a later subscriber waits for it)",
        ("tests/test_daemon_rooms.py",),
    ),
    Mutation(
        "persist-unconverged",
        "haskond/daemon.py",
        r"if rec\.pose\.converged:\n(\s+)self\._last_converged = rec",
        r"if True:\n\1self._last_converged = rec",
        "every pose record persisted, not only converged ones",
        ("tests/test_daemon_rooms.py",),
    ),
    Mutation(
        "initialpose-keeps-converged-memory",
        "haskond/daemon.py",
        r"\n\s+self\.localization\.reset\(\)",
        "",
        "an initial pose no longer clears the 'was converged' memory (the next pose says lost)",
        ("tests/test_daemon_rooms.py",),
    ),
    # --- small ---
    Mutation(
        "dsk-overlong-line-gt",
        "haskond/dsk.py",
        r"if len\(line\) - i >= MAX_LINE_BYTES:",
        "if len(line) - i > MAX_LINE_BYTES:",
        "a whole line's overlong check >= -> > (a 129-byte sentence read as malformed)",
        ("tests/test_dsk.py",),
    ),
    Mutation(
        "dsk-overlong-partial-gt",
        "haskond/dsk.py",
        r"if len\(rest\) - i >= MAX_LINE_BYTES:",
        "if len(rest) - i > MAX_LINE_BYTES:",
        "a partial line's overlong check >= -> > (128 bytes held back, over the bound)",
        ("tests/test_dsk.py",),
    ),
    Mutation(
        "iw-stale-age-ge",
        "haskond/wifi.py",
        r"b\.last_seen_ms > max_age_ms",
        "b.last_seen_ms >= max_age_ms",
        "the iw stale-reading boundary > -> >= (an age equal to the limit dropped)",
        ("tests/test_wifi.py", "tests/test_scanner.py"),
    ),
    Mutation(
        "iw-wps-reach-ignored",
        "haskond/wifi.py",
        r"if not _in_wps_string\(text, head\[0\]\) or not _forged\(text, head, hi\):",
        "if True:",
        "a BSS line inside an unescaped WPS string taken as a header (a forged AP)",
        ("tests/test_wifi.py",),
    ),
    Mutation(
        "iw-wps-walk-unchecked",
        "haskond/wifi.py",
        r"if wps_at != -1 and at > wps_at and _in_wps_string\(text, at\):",
        "if False:",
        "the line walk takes a field from an AP's WPS string (a record lacking it)",
        ("tests/test_wifi.py",),
    ),
    Mutation(
        "gp-variance-times-sigma",
        "haskond/measurement.py",
        r"return mean, var \* o\.gp_sigma_db\*\*2",
        "return mean, var * o.gp_sigma_db",
        "the kriging variance multiplied by gp_sigma_db instead of its square",
        MEAS_TESTS,
    ),
    Mutation(
        "recovery-distance-decay-dropped",
        "haskond/recovery.py",
        r"keep = self\.memory \*\* \(1\.0 \+ moved_m / self\.spacing_m\)",
        "keep = self.memory",
        "the recovery memory's per-distance discount dropped (per scan only)",
        RECOVERY_TESTS,
    ),
    Mutation(
        "var-max-correlation-dropped",
        "haskond/estimate.py",
        r"math\.sqrt\(0\.25 \* \(a - d\) \*\* 2 \+ b \* b\)",
        "math.sqrt(0.25 * (a - d) ** 2)",
        "the x-y correlation left out of the largest variance (`converged`'s ellipse test)",
        ESTIMATE_TESTS,
    ),
    Mutation(
        "densest-block-ix-iy-swapped",
        "haskond/estimate.py",
        r"iy, ix = divmod\(int\(np\.argmax\(box\)\), nx\)",
        "ix, iy = divmod(int(np.argmax(box)), nx)",
        "the densest block's column and row swapped (the search starts at the transposed place)",
        ESTIMATE_TESTS,
    ),
    Mutation(
        "increment-fraction-inverted",
        "haskond/core.py",
        r"f = \(t_s - t_f\) / \(t1 - t_f\)",
        "f = (t1 - t_s) / (t1 - t_f)",
        "the share of an odometry increment before a scan inside it inverted (f -> 1 - f)",
        ("tests/test_scan_timing.py",),
    ),
    Mutation(
        "ahead-x-theta-sign",
        "haskond/core.py",
        r"jac\[0, 2\] = -s \* dx - c \* dy",
        "jac[0, 2] = s * dx + c * dy",
        "the sign of ahead()'s dx'/dtheta Jacobian term flipped",
        ("tests/test_scan_timing.py",),
    ),
    Mutation(
        "ahead-y-theta-sign",
        "haskond/core.py",
        r"jac\[1, 2\] = c \* dx - s \* dy",
        "jac[1, 2] = -c * dx + s * dy",
        "the sign of ahead()'s dy'/dtheta Jacobian term flipped",
        ("tests/test_scan_timing.py",),
    ),
    # --- lead ---
    Mutation(
        "krige-big-blocks",
        "haskond/measurement.py",
        r"chunk = max\(1, 250_000 //",
        "chunk = max(1, 2_000_000 //",
        "kriging in blocks of 2,000,000 elements again (a 5x transient peak)",
        ("tests/test_memory.py",),
    ),
    Mutation(
        "view-tls-want-write-drops",
        "haskond/view/server.py",
        r"except \(BlockingIOError, ssl\.SSLWantWriteError, ssl\.SSLWantReadError\):",
        "except BlockingIOError:",
        "a TLS event stream whose socket is full is dropped instead of keeping its backlog",
        ("tests/test_view.py",),
    ),
    # --- failure modes (issue 16 §1) ---
    Mutation(
        "thin-scan-keeps-misses",
        "haskond/filter.py",
        r"ll_all = model\.loglik\(k, self\._ll, heard_only=thin\)",
        "ll_all = model.loglik(k, self._ll)",
        "a thin scan scored with the detection terms of the APs it lacks",
        ("tests/test_failure_modes.py",),
    ),
    Mutation(
        "thin-scan-own-temper",
        "haskond/filter.py",
        r"if full < t:",
        "if False:",
        "a thin scan tempered by its own AP count, not as a full scan of the expected size",
        ("tests/test_failure_modes.py",),
    ),
    # --- jsontext ---
    Mutation(
        "jsontext-recursion-escapes",
        "haskond/jsontext.py",
        r"except RecursionError:",
        "except ZeroDivisionError:",
        "a text nested too deeply escapes as a RecursionError",
        ("tests/test_jsontext.py",),
    ),
    Mutation(
        "jsontext-surrogate-kept",
        "haskond/jsontext.py",
        r'text\.encode\("utf-8"\)',
        "pass",
        "a str holding a lone surrogate decoded as if it were text",
        ("tests/test_jsontext.py",),
    ),
    # --- covariance honesty (issue 16 §2) ---
    Mutation(
        "cov-jump-off-by-default",
        "haskond/filter.py",
        r"cov_jump_factor: float = [0-9.]+",
        "cov_jump_factor: float = 0.0",
        "the jump memory off by default: a divergence is reported with the particles' spread",
        ("tests/test_cov_honesty.py",),
    ),
    Mutation(
        "cov-jump-whole-jump",
        "haskond/filter.py",
        r"allow = self\.options\.cov_jump_allow",
        "allow = 0.0",
        "every jump counted whole, also the part the reported spread already allows",
        ("tests/test_cov_honesty.py",),
    ),
    Mutation(
        "cov-jump-no-memory",
        "haskond/filter.py",
        r"j = self\.options\.cov_jump_memory \* self\._jump_var_m2",
        "j = 0.0",
        "a jump widens only the scan it is made on, not the divergence that follows it",
        ("tests/test_cov_honesty.py",),
    ),
    # --- rec ---
    Mutation(
        "recovery-evidence-drop-ignored",
        "haskond/recovery.py",
        r"if z <= self\.gap_lo and drop > self\.drop_z and z_r > z:",
        "if False:",
        "the evidence-drop trigger (recovery_drop_z) never takes over from the plain gap",
        ("tests/test_failure_modes.py",),
    ),
    Mutation(
        "recovery-never-fires",
        "haskond/recovery.py",
        r"if not self\.enabled or self\.max_count == 0:",
        "if True:",
        "sensor resetting never injects (a start the survey did not cover is locked onto)",
        ("tests/test_failure_modes.py",),
    ),
    # --- acc ---
    Mutation(
        "estimate-from-last-only",
        "haskond/estimate.py",
        r"if self\.start_from_mean and self\._have_center:",
        "if False:",
        "the mean shift starts from the last estimate only: the estimate lags a moving belief",
        ("tests/test_estimate.py",),
    ),
    # --- scan lag ---
    Mutation(
        "scan-lag-forward",
        "haskond/scanlag.py",
        r"np\.subtract\(self\._prev, state\[:2\], out=at\)",
        "np.subtract(state[:2], self._prev, out=at)",
        "each particle scored ahead of itself, not back along its path",
        ("tests/test_scan_lag.py",),
    ),
    Mutation(
        "scan-lag-scored-at-particles",
        "haskond/filter.py",
        r"model\.units_of\(lagged\)",
        "model.units_of(self._buf[:2])",
        "a lagging scan scored where the particles are after all",
        ("tests/test_scan_lag.py",),
    ),
    Mutation(
        "scan-lag-units-kept",
        "haskond/filter.py",
        r"model\.units_of\(lagged\)  # the particles' own units stay stale \(they moved\)\n",
        "model.units_of(lagged)\n            self._units_stale = False\n",
        "the next scan without motion scored at the lagged points",
        ("tests/test_scan_lag.py",),
    ),
    Mutation(
        "scan-lag-kept-over-reset",
        "haskond/filter.py",
        r"        self\.scan_lag\.clear\(\)\n",
        "        pass\n",
        "a reset keeps the motion before it: its first scan scored towards the old belief",
        ("tests/test_scan_lag.py",),
    ),
    Mutation(
        "scan-lag-after-a-stop",
        "haskond/scanlag.py",
        r"not \(moved and moved_before\)",
        "not moved",
        "a scan after a stop (a stop-and-go survey) scored behind the particles",
        ("tests/test_scan_lag.py",),
    ),
    Mutation(
        "scan-lag-not-kept",
        "haskond/filter.py",
        r"        self\.scan_lag\.keep\(self\._buf\)\n",
        "        pass\n",
        "where the particles were after the previous scan is never recorded",
        ("tests/test_scan_lag.py",),
    ),
    Mutation(
        "scan-lag-in-localizer",
        "haskond/core.py",
        r'"scan_lag_fraction": 0\.0\}',
        "}",
        "the Localizer's filter lags scans it has already placed in time",
        ("tests/test_scan_lag.py",),
    ),
)


@dataclass(slots=True)
class Outcome:
    """One mutation's result."""

    name: str
    description: str
    status: str  # caught | NOT caught | pattern not found | error | baseline failed
    files: dict[str, int] = field(default_factory=dict)  # file -> replacements
    caught_by: str = ""  # the first failing test
    failed: list[str] = field(default_factory=list)  # all of them (with --all)
    seconds: float = 0.0


def tree_files(root: Path) -> list[str]:
    """Tracked plus untracked, not ignored files (what the next commit could hold)."""
    out = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"],
        cwd=root,
        check=True,
        capture_output=True,
    ).stdout.decode()
    return [p for p in out.split("\0") if p and not p.startswith(".venv/")]


def copy_tree(root: Path, dest: Path) -> None:
    for rel in tree_files(root):
        src = root / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def run_pytest(
    python: str,
    copy: Path,
    tests: tuple[str, ...],
    golden: bool,
    timeout_s: float,
    stop_first: bool = True,
) -> tuple[int, str]:
    """pytest's exit status and output, in the copy, the copy first on the import path."""
    cmd = [python, "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider", *tests]
    if stop_first:
        cmd.insert(3, "-x")
    if not golden:
        for node in GOLDEN_TESTS:
            cmd += ["--deselect", node]
    env = {**os.environ, "PYTHONPATH": str(copy), "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        p = subprocess.run(
            cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        return -1, f"timeout after {timeout_s} s"
    return p.returncode, p.stdout + p.stderr


def failures(output: str) -> list[str]:
    """The node ids pytest's ``-rf`` summary lists as failed."""
    return [
        line.removeprefix("FAILED ").split(" - ")[0]
        for line in output.splitlines()
        if line.startswith("FAILED ")
    ]


def apply(m: Mutation, copy: Path) -> dict[Path, tuple[str, int]]:
    """Rewrite the copy's matching files; returns path -> (original text, replacements)."""
    changed: dict[Path, tuple[str, int]] = {}
    for path in sorted(copy.glob(m.glob)):
        text = path.read_text(encoding="utf-8")
        new, n = re.subn(m.regex, m.replacement, text)
        if n:
            path.write_text(new, encoding="utf-8")
            changed[path] = (text, n)
    return changed


def check_imports_copy(python: str, copy: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(copy)}
    where = subprocess.run(
        [python, "-c", "import haskond, bench; print(haskond.__file__); print(bench.__file__)"],
        cwd=copy,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    if not all(Path(w).resolve().is_relative_to(copy.resolve()) for w in where):
        raise SystemExit(f"mutation-check: the copy's packages are not imported: {where}")


def check(
    m: Mutation,
    python: str,
    copy: Path,
    golden: bool,
    timeout_s: float,
    stop_first: bool = True,
    baseline_ok: bool = True,
) -> Outcome:
    """Apply one mutation to the copy, run its tests, restore the files: the outcome."""
    t0 = time.monotonic()
    changed = apply(m, copy)
    o = Outcome(m.name, m.description, "pattern not found")
    o.files = {str(p.relative_to(copy)): n for p, (_, n) in changed.items()}
    if changed and not m.tests:
        o.status = "no tests left"
    elif changed:
        try:
            rc, out = run_pytest(python, copy, m.tests, golden, timeout_s, stop_first)
        finally:
            for p, (text, _) in changed.items():
                p.write_text(text, encoding="utf-8")
        if not baseline_ok:
            o.status = "baseline failed"
        elif rc == 1:
            o.status, o.failed = "caught", failures(out)
            o.caught_by = o.failed[0] if o.failed else ""
        elif rc == 0:
            o.status = "NOT caught"
        else:
            o.status = f"error (pytest exit {rc})"
            o.caught_by = out.strip().splitlines()[-1] if out.strip() else ""
    o.seconds = time.monotonic() - t0
    return o


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mutation-check", description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutations")
    ap.add_argument("--golden", action="store_true", help="also run the golden replay tests")
    ap.add_argument(
        "--exclude", nargs="+", default=[], metavar="FILE", help="leave these test files out"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--timeout", type=float, default=600.0, help="per pytest run, seconds")
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    ap.add_argument("--all", action="store_true", help="run every test (no -x): list all that fail")
    args = ap.parse_args(argv)
    if args.list:
        for m in MUTATIONS:
            print(f"{m.name:32} {m.glob:14} {m.description}")
        return 0
    chosen = [
        replace(m, tests=tuple(t for t in m.tests if t not in args.exclude))
        for m in MUTATIONS
        if not args.only or m.name in args.only
    ]
    unknown = sorted(set(args.only or ()) - {m.name for m in MUTATIONS})
    if unknown:
        ap.error(f"unknown mutation(s): {', '.join(unknown)}")
    python = str(ROOT / ".venv" / "bin" / "python")
    if not Path(python).exists():
        python = sys.executable
    outcomes: list[Outcome] = []
    with tempfile.TemporaryDirectory(prefix="rfkon-mutation-") as tmp:
        copy = Path(tmp) / "tree"
        copy_tree(ROOT, copy)
        check_imports_copy(python, copy)
        all_tests = tuple(sorted({t for m in chosen for t in m.tests}))
        t0 = time.monotonic()
        rc, out = run_pytest(python, copy, all_tests, args.golden, args.timeout)
        baseline_ok = rc == 0
        baseline = Outcome("baseline", "no mutation", "passed" if baseline_ok else "FAILED")
        baseline.failed, baseline.seconds = failures(out), time.monotonic() - t0
        for m in chosen:
            outcomes.append(
                check(m, python, copy, args.golden, args.timeout, not args.all, baseline_ok)
            )
    if args.json:
        doc = {"golden": args.golden, "excluded": args.exclude, "baseline": asdict(baseline)}
        doc["mutations"] = [asdict(o) for o in outcomes]
        print(json.dumps(doc, indent=1))
    else:
        print(f"baseline ({len(all_tests)} test files): {baseline.status} "
              f"in {baseline.seconds:.0f} s {' '.join(baseline.failed)}")  # fmt: skip
        print(f"{'mutation':32} {'result':18} {'s':>4}  first failing test")
        for o in outcomes:
            more = f" (+{len(o.failed) - 1} more)" if len(o.failed) > 1 else ""
            print(f"{o.name:32} {o.status:18} {o.seconds:4.0f}  {o.caught_by}{more}")
            if args.all:
                for node in o.failed[1:]:
                    print(f"{'':57}{node}")
    if not baseline_ok:
        return 1
    return 0 if all(o.status == "caught" for o in outcomes) else 3


if __name__ == "__main__":
    sys.exit(main())
