"""The recovery stage alone: its calibrated trigger and its injection."""

from __future__ import annotations

import numpy as np
import pytest

from haskond.recovery import Recovery

PROBES_XY = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
SPACING_M = 10.0


def recovery(n: int = 1000, **kw: float) -> Recovery:
    opts = dict(gap_lo=4.0, gap_hi=8.0, max_fraction=0.25, memory=0.7)
    opts.update(kw)
    return Recovery(n, PROBES_XY, SPACING_M, np.random.default_rng(0), enabled=True, **opts)


def feed(rec: Recovery, gaps: np.ndarray, moved_m: float = 1.0) -> list[int]:
    """One scan per gap: the best probe scores ``gap`` nats above the belief's evidence."""
    out = []
    for g in gaps:
        probe = np.array([-10.0 + g, -30.0, -30.0, -30.0], np.float32)
        out.append(rec.count(probe, -10.0, moved_m))
    return out


def test_a_building_whose_correct_gap_is_large_is_learnt_not_flagged() -> None:
    # A correct belief on a real floor: the best landmark beats it by 3 +- 1.5 nats per
    # scan (WiFine-like). After the prior phase the trigger learns that as normal.
    rng = np.random.default_rng(1)
    rec = recovery()
    counts = feed(rec, 3.0 + 1.5 * rng.standard_normal(400))
    late = np.array(counts[50:])
    assert np.count_nonzero(late) <= 0.02 * late.size  # false alarms: at most 2 %
    assert rec.mean > 2.0


def test_a_belief_that_goes_wrong_is_flagged_and_injection_grows_with_the_gap() -> None:
    rng = np.random.default_rng(2)
    rec = recovery()
    feed(rec, 3.0 + 1.5 * rng.standard_normal(200))
    lost = feed(rec, np.full(5, 25.0))
    assert lost[0] > 0 and max(lost) == rec.max_count  # saturates at max_fraction * n
    rec2 = recovery()
    feed(rec2, 3.0 + 1.5 * np.random.default_rng(2).standard_normal(200))
    mild = feed(rec2, np.full(1, 3.0 + 1.5 * 6.0))  # about 6 standard deviations
    assert 0 < mild[0] < rec2.max_count


def test_a_lost_spell_is_not_learnt_as_normal_quickly() -> None:
    rng = np.random.default_rng(3)
    rec = recovery()
    feed(rec, 3.0 + 1.5 * rng.standard_normal(200))
    lost = feed(rec, np.full(20, 25.0))
    assert all(c > 0 for c in lost)  # still flagged after 20 lost scans


def test_a_wrong_lock_right_after_a_reset_is_judged_against_the_prior() -> None:
    # Global localisation that locks onto a wrong place at once: there is no correct spell
    # to learn from; the prior (gap 0 +- gap_floor) flags a persistent 5-nat gap.
    rec = recovery(gap_floor=0.75)
    counts = feed(rec, np.full(5, 5.0), moved_m=0.0)
    assert any(counts)
    rec.reset()
    assert rec.scans == 0 and rec.mean == 0.0


def test_disabled_recovery_never_injects() -> None:
    rec = Recovery(
        100, PROBES_XY, SPACING_M, np.random.default_rng(0), enabled=False,
        gap_lo=4.0, gap_hi=8.0, max_fraction=0.25, memory=0.7,
    )  # fmt: skip
    assert feed(rec, np.full(10, 50.0)) == [0] * 10


def test_invalid_thresholds_raise() -> None:
    with pytest.raises(ValueError, match="gap_hi"):
        recovery(gap_lo=5.0, gap_hi=5.0)


def test_injection_moves_particles_to_the_likely_landmark_and_keeps_headings() -> None:
    n = 1000
    rec = recovery(n)
    state = np.zeros((3, n), np.float32)
    state[0], state[1], state[2] = 5.0, 5.0, 0.25
    probe = np.array([-50.0, -50.0, -50.0, 0.0], np.float32)  # landmark (10, 10) explains it
    count = 0
    while count == 0:
        count = rec.count(probe, -40.0, 1.0)
    rec.inject(state, count, np.random.default_rng(4))
    moved = (state[0] != 5.0) | (state[1] != 5.0)
    assert np.count_nonzero(moved) == count
    xy = state[:2, moved]
    # around (10, 10) with sigma spacing / 2 = 5 m
    assert np.hypot(xy[0].mean() - 10.0, xy[1].mean() - 10.0) < 1.5
    assert np.all(state[2] == np.float32(0.25))


def test_the_memory_of_earlier_scans_decays_with_the_distance_travelled() -> None:
    # scan 1: the best probe 10 nat above the belief's evidence (-5 vs -15): gap 10.
    # scan 2 adds nothing (all zero): the gap is scan 1's, kept by memory^(1 + moved /
    # spacing): standing still 0.7 -> 7.0 nat; after 10 spacings (100 m) 0.7^11 =
    # 0.0197733 -> 0.198 nat (without the distance term it would stay 7.0).
    for moved_m, want in [(0.0, 10.0 * 0.7), (10 * SPACING_M, 10.0 * 0.7**11)]:
        rec = recovery(memory=0.7)
        rec.count(np.array([-5.0, -15.0, -15.0, -15.0], np.float32), -15.0, 0.0)
        assert rec.gap == pytest.approx(10.0)
        rec.count(np.zeros(4, np.float32), 0.0, moved_m)
        assert rec.gap == pytest.approx(want, rel=1e-5)
