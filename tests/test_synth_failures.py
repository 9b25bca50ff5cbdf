"""Misplaced-limb failures of `skeljax.synth` (issue #15): each kind plants what it says."""

import dataclasses

import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax.synth import NoiseModel

# Every mechanism off (no jitter either), to switch the failure kinds on one at a time.
QUIET = NoiseModel(jitter_sigma=0.0, breathing_sigma=0.0, breathing_mean=0.0, outlier_rate=0.0,
                   swap_rate=0.0, occlusion_rate=0.0)


@pytest.fixture(scope="module")
def clean():
    return synth.place_in_camera(synth.demo_motion(seconds=20.0, fps=30.0, seed=2), distance=2.5)


def _corrupt(clean, seed=0, **rates):
    return synth.corrupt(clean, dataclasses.replace(QUIET, **rates), seed)


def _arm(topo, side):
    wrist = topo.index[f"Wrist{side}"]
    return [j for j in range(topo.n_joints) if j == wrist or topo.parents[j] == wrist
            or (topo.parents[j] >= 0 and topo.parents[topo.parents[j]] == wrist)]


def test_presets_have_no_failures_and_failures_preset_has_all_kinds(clean):
    for severity in synth.SEVERITIES:
        c = synth.corrupt(clean.frames(slice(0, 300)), severity, 3)
        assert not c.failure_kind.any() and not c.misplaced.any()
    c = synth.corrupt(clean, "failures", 0)
    assert synth.noise_model("failures") is synth.FAILURES
    kinds = set(np.unique(c.failure_kind)) - {0}
    assert kinds == {1, 2, 3}
    assert (c.states[c.misplaced] == skeljax.TRACKED).all()  # reported tracked
    assert (c.gross >= c.misplaced).all()
    with pytest.raises(ValueError, match="failures"):
        synth.noise_model("nope")


def test_collapse_puts_one_hand_on_the_other(clean):
    c = _corrupt(clean, collapse_rate=1.0)
    topo = clean.topology
    hit = c.failure_kind == 1
    assert hit.any() and set(np.unique(c.failure_kind)) == {0, 1}
    mirror = synth._mirror_of(topo)
    for side in ("Left", "Right"):
        chain = _arm(topo, side)
        frames = np.nonzero(hit[:, chain[0]])[0]
        if not len(frames):
            continue
        # Only wrists, hands (and below) are ever moved.
        assert set(np.nonzero(hit.any(0))[0]) <= set(_arm(topo, "Left") + _arm(topo, "Right"))
        d = c.clip.positions[frames][:, chain] - clean.positions[frames][:, mirror[chain]]
        size = np.linalg.norm(d, axis=-1)
        assert (size >= 0.02 - 1e-9).all() and (size <= 0.08 + 1e-9).all()  # beside the other hand
    # Untouched joint-frames are exact (every other mechanism is off).
    np.testing.assert_allclose(c.clip.positions[~hit], clean.positions[~hit], atol=1e-12)


def test_snap_drops_the_hand_onto_the_hip_rigidly(clean):
    c = _corrupt(clean, snap_rate=1.0)
    topo = clean.topology
    hit = c.failure_kind == 2
    assert hit.any() and set(np.unique(c.failure_kind)) == {0, 2}
    for side in ("Left", "Right"):
        chain = _arm(topo, side)
        frames = np.nonzero(hit[:, chain[0]])[0]
        if not len(frames):
            continue
        hip = clean.positions[frames, topo.index[f"Hip{side}"]]
        gap = np.linalg.norm(c.clip.positions[frames, chain[0]] - hip, axis=-1)
        assert (gap <= 0.10 + 1e-9).all() and (gap >= 0.02 - 1e-9).all()
        # The wrist chain moved rigidly (its own bones keep their vectors).
        rel_noisy = c.clip.positions[frames][:, chain[1:]] - c.clip.positions[frames][:, [chain[0]]]
        rel_true = clean.positions[frames][:, chain[1:]] - clean.positions[frames][:, [chain[0]]]
        np.testing.assert_allclose(rel_noisy, rel_true, atol=1e-12)
        far = np.linalg.norm(c.clip.positions[frames, chain[0]] - clean.positions[frames, chain[0]], axis=-1)
        assert far.max() > 0.2


def test_mirror_reflects_a_limb_across_the_sagittal_plane(clean):
    c = _corrupt(clean, mirror_rate=1.0)
    topo = clean.topology
    hit = c.failure_kind == 3
    assert hit.any() and set(np.unique(c.failure_kind)) == {0, 3}
    idx = topo.index
    for side, top in (("Left", "Shoulder"), ("Left", "Hip"), ("Right", "Shoulder"), ("Right", "Hip")):
        head = idx[("Elbow" if top == "Shoulder" else "Knee") + side]
        frames = np.nonzero(hit[:, head])[0]
        if not len(frames):
            continue
        a, b = clean.positions[frames, idx[top + "Left"]], clean.positions[frames, idx[top + "Right"]]
        n = (a - b) / np.linalg.norm(a - b, axis=-1, keepdims=True)
        mid = (a + b) / 2
        h_true = np.sum((clean.positions[frames, head] - mid) * n, -1)
        h_noisy = np.sum((c.clip.positions[frames, head] - mid) * n, -1)
        np.testing.assert_allclose(h_noisy, -h_true, atol=1e-9)  # on the other side of the plane
    # A reflection keeps the bone lengths below the limb's top.
    hit_any = hit.any(1)
    child = idx["WristLeft"]
    lengths = np.linalg.norm(c.clip.positions[:, child] - c.clip.positions[:, idx["ElbowLeft"]], axis=-1)
    np.testing.assert_allclose(lengths[hit_any], 0.255, atol=1e-9)


def test_stretch_lengths_span_1_to_60_frames(clean):
    lengths = []
    for seed in range(3):
        c = _corrupt(clean, seed, collapse_rate=1.0, snap_rate=1.0, mirror_rate=1.0)
        assert c.stretch_length.max() <= 3 * 60  # overlapping events may merge
        for j in range(clean.topology.n_joints):
            m = np.concatenate([[False], c.misplaced[:, j], [False]])
            e = np.flatnonzero(m[1:] != m[:-1])
            lengths += list(e[1::2] - e[0::2])
    lengths = np.array(lengths)
    assert lengths.min() >= 1
    assert ((lengths >= 1) & (lengths <= 4)).mean() > 0.1  # log-uniform: short ones are common
    assert (lengths >= 16).mean() > 0.2


def test_run_lengths():
    mask = np.array([[1, 0], [1, 1], [0, 1], [1, 1]], bool)
    np.testing.assert_array_equal(synth.run_lengths(mask), [[2, 0], [2, 3], [0, 3], [1, 3]])


def test_failure_draws_leave_other_mechanisms_unchanged(clean):
    seg = clean.frames(slice(0, 300))
    base = synth.corrupt(seg, "moderate", 5)
    more = synth.corrupt(seg, dataclasses.replace(synth.SEVERITIES["moderate"], mirror_rate=0.3), 5)
    np.testing.assert_array_equal(base.outlier & ~more.gross, more.outlier & ~more.gross)
    np.testing.assert_array_equal(base.states, more.states)
    keep = ~more.misplaced
    np.testing.assert_allclose(np.nan_to_num(base.clip.positions[keep]), np.nan_to_num(more.clip.positions[keep]))
