"""The real-ground-truth benchmark's alignment (`benchmarks/real_gt.py`) on the shared lifting pairs:
it must find the lag and the transform, so that every method is scored against the right target."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
real_gt = pytest.importorskip("real_gt")


@pytest.fixture
def lifting(shared_data):
    root = shared_data / real_gt.LIFTING
    if not (root / "kinect" / "3w.csv").exists():
        pytest.skip(f"{root} not found")
    return root


def _markers(root, name):
    """The marker joint centres on the benchmark's 12 joints, and their validity."""
    q, names, rate = real_gt.read_qualisys(root / "qualisys" / f"{name}c.csv")
    ok = real_gt.clean_ground_truth(q, names, rate)
    keep = [names.index(n) for n in real_gt.GT_JOINTS]
    return q[:, keep], ok[:, keep]


def test_a_well_tracked_trial_aligns(lifting):
    t = real_gt.Trial("3w", lifting / "kinect" / "3w.csv", lifting / "qualisys" / "3wc.csv")
    assert abs(t.lag - 2.56) < 0.05 and t.lag_corr > 0.95
    # Cross-fitted offsets: the raw Kinect within a few cm of the markers, the folds agreeing.
    assert 0.02 < np.nanmean(t.raw_error) < 0.05
    assert np.nanmean(np.where(t.ok, t.offset_spread, np.nan)) < 0.02
    # The lag is a sharp optimum: half a second off, the distance signals correlate much less.
    q, ok = _markers(lifting, "3w")
    index = {n: i for i, n in enumerate(real_gt.GT_JOINTS)}
    tk = np.asarray(t.clip.timestamps) - t.clip.timestamps[0]
    dk, vk = real_gt.distance_signals(t.raw, np.isfinite(t.raw).all(-1), index)
    dq, vq = real_gt.distance_signals(q, ok, index)
    off = real_gt.pooled_correlation(dk, vk, *real_gt._interp(tk + t.lag + 0.5, 60.0, dq, vq))
    assert off < t.lag_corr - 0.05  # 0.88 against 0.98


def test_quoted_export_and_missing_legs_are_read(lifting):
    q, names, rate = real_gt.read_qualisys(lifting / "qualisys" / "2uc.csv")
    assert rate == 60.0 and names == ["Lsh", "Leb", "Lw", "Rsh", "Reb", "Rw"] and q.shape[1:] == (6, 3)
    t = real_gt.Trial("2u", lifting / "kinect" / "2u.csv", lifting / "qualisys" / "2uc.csv")
    legs = [t.gt_names.index(n) for n in ("Lknee", "Lank", "Rknee", "Rank")]
    assert not t.ok[:, legs].any() and t.ok[:, :3].mean() > 0.8


def test_glitches_are_removed_from_the_ground_truth(lifting):
    # Subject 1's thigh flies off metres away: its hips are not usable; 3u's hips are 63 mm apart.
    for name in ("1l", "3u"):
        q, names, rate = real_gt.read_qualisys(lifting / "qualisys" / f"{name}c.csv")
        ok = real_gt.clean_ground_truth(q, names, rate)
        hips = [names.index("Lhip"), names.index("Rhip")]
        assert not ok[:, hips].any()
        assert ok[:, names.index("Lsh")].mean() > 0.9
