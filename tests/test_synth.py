"""The built-in motion, the virtual camera and the Kinect-like corruption model."""

import dataclasses
import math

import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax.synth import NoiseModel

# A model with every mechanism off, to switch them on one at a time.
QUIET = NoiseModel(jitter_sigma=0.0, breathing_sigma=0.0, breathing_mean=0.0, outlier_rate=0.0,
                   swap_rate=0.0, occlusion_rate=0.0)


@pytest.fixture(scope="module")
def clean():
    return synth.place_in_camera(synth.demo_motion(seconds=60.0, fps=30.0, seed=1), distance=3.0)


def _speeds(clip):
    return np.linalg.norm(np.diff(clip.positions, axis=0), axis=-1) * clip.fps


def test_demo_motion_is_a_rigid_plausible_human():
    clip = synth.demo_motion(seconds=20.0, fps=30.0, seed=0)
    assert clip.topology.name == "kinect_v2_21" and clip.n_frames == 600 and clip.fps == 30.0
    assert (clip.states == skeljax.TRACKED).all()
    lengths = clip.bone_length_series()
    assert (lengths.std(0) / lengths.mean(0)).max() < 1e-12
    np.testing.assert_allclose(lengths[0, clip.topology.bone_names.index("ElbowLeft-WristLeft")], 0.255)
    idx = clip.topology.index
    y = clip.positions[..., 1]
    assert 0.0 < y.min() < 0.05  # feet on the floor at y = 0
    assert 1.55 < y[:, idx["Head"]].mean() < 1.7
    v = _speeds(clip)
    hands = max(v[:, idx["HandLeft"]].max(), v[:, idx["HandRight"]].max())
    assert 3.0 < hands < 5.5
    assert v[:, idx["SpineBase"]].max() < 0.5 and v[:, idx["Head"]].max() < 1.0
    # Smooth: accelerations of a human, not of noise (m/s²).
    acc = np.linalg.norm(np.diff(clip.positions, 2, axis=0), axis=-1) * clip.fps**2
    assert acc.max() < 120 and np.median(acc) < 5
    # The wave lifts the right hand above the right shoulder; facing +z on average.
    assert (y[:, idx["HandRight"]] > y[:, idx["ShoulderRight"]] + 0.2).mean() > 0.1
    assert abs(synth.facing_angle(clip)) < math.radians(20)


def test_demo_motion_seeds():
    a = synth.demo_motion(seconds=5.0, seed=3)
    b = synth.demo_motion(seconds=5.0, seed=3)
    c = synth.demo_motion(seconds=5.0, seed=4)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert np.abs(a.positions - c.positions).max() > 0.05
    assert synth.demo_motion(seconds=2.0, fps=60.0).n_frames == 120


def test_place_in_camera():
    world = synth.demo_motion(seconds=10.0, seed=2)
    cam = synth.place_in_camera(world, distance=2.0, height=1.0, lateral=0.3)
    idx = cam.topology.index
    x = cam.positions
    np.testing.assert_allclose(x[:, idx["SpineBase"]][:, [0, 2]].mean(0), [0.3, 2.0], atol=1e-9)
    # Floor (lowest joints) 1 m below the camera; the person faces the camera: left side at smaller x.
    assert np.percentile(x[..., 1].min(axis=1), 1) == pytest.approx(-1.0, abs=1e-9)
    assert (x[:, idx["HipLeft"], 0] < x[:, idx["HipRight"], 0]).mean() > 0.9
    np.testing.assert_allclose(cam.bone_length_series(), world.bone_length_series(), atol=1e-12)
    # yaw=90: the right side faces the camera.
    side = synth.place_in_camera(world, yaw=90.0).positions
    assert (side[:, idx["HipRight"], 2] < side[:, idx["HipLeft"], 2]).mean() > 0.9
    # Tilted down by 10°: a point at camera height straight ahead appears above the optical axis.
    tilted = synth.place_in_camera(world, tilt=10.0).positions
    flat = synth.place_in_camera(world).positions
    j = idx["SpineBase"]
    expect = flat[:, j] @ np.array([[1, 0, 0], [0, math.cos(0.1745329), -math.sin(0.1745329)],
                                    [0, math.sin(0.1745329), math.cos(0.1745329)]])
    np.testing.assert_allclose(tilted[:, j], expect, atol=1e-6)


def test_resample():
    t = np.arange(120) / 120.0
    pos = np.zeros((120, 21, 3))
    pos[..., 0] = t[:, None]
    clip = skeljax.Clip(pos, topology="kinect_v2_21", fps=120.0)
    down = synth.resample(clip, 30.0)
    assert down.fps == 30.0 and down.n_frames == 30
    np.testing.assert_array_equal(down.positions, pos[::4])
    odd = synth.resample(clip, 50.0)
    assert odd.n_frames == 50
    np.testing.assert_allclose(odd.positions[:, 0, 0], np.arange(50) / 50.0, atol=1e-12)


def test_determinism_by_seed(clean):
    a = synth.corrupt(clean, "severe", seed=7)
    b = synth.corrupt(clean, "severe", seed=7)
    c = synth.corrupt(clean, "severe", seed=8)
    np.testing.assert_array_equal(a.clip.positions, b.clip.positions)  # NaNs in the same places
    np.testing.assert_array_equal(a.clip.states, b.clip.states)
    for name in ("outlier", "swapped", "inferred", "not_tracked"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.clip.states, c.clip.states)
    assert np.nanmax(np.abs(a.jitter - c.jitter)) > 0
    # Each mechanism has its own stream: switching outliers off leaves the jitter unchanged.
    d = synth.corrupt(clean, dataclasses.replace(synth.SEVERITIES["severe"], outlier_rate=0.0), seed=7)
    np.testing.assert_array_equal(d.jitter, a.jitter)
    np.testing.assert_array_equal(d.clip.states, a.clip.states)
    assert not d.outlier.any()


@pytest.mark.parametrize("severity", list(synth.SEVERITIES))
def test_masks_consistent_with_states(clean, severity):
    noisy = synth.corrupt(clean, severity, seed=2)
    states = noisy.clip.states
    np.testing.assert_array_equal(noisy.inferred, states == skeljax.INFERRED)
    np.testing.assert_array_equal(noisy.not_tracked, states == skeljax.NOT_TRACKED)
    assert (states[noisy.outlier | noisy.swapped] == skeljax.TRACKED).all()
    nan = np.isnan(noisy.clip.positions).any(-1)
    assert not (nan & ~noisy.not_tracked).any()
    # Outside the gross masks a joint is exactly clean + breathing + jitter.
    ok = ~noisy.gross
    expect = clean.positions + noisy.breathing + noisy.jitter
    np.testing.assert_allclose(noisy.clip.positions[ok], expect[ok], atol=1e-12)
    assert noisy.gross.any() and ok.mean() > 0.8


def test_severity_ordering_and_calibrated_ranges(clean):
    cv, inferred = {}, {}
    for name in synth.SEVERITIES:
        noisy = synth.corrupt(clean, name, seed=3)
        lengths = noisy.clip.bone_length_series()
        bones = np.array(clean.topology.bones)
        ok = ~noisy.gross[:, bones[:, 0]] & ~noisy.gross[:, bones[:, 1]]
        cv[name] = np.median([lengths[ok[:, b], b].std() / lengths[ok[:, b], b].mean() for b in range(len(bones))])
        inferred[name] = noisy.inferred.mean()
    # Documented in SEVERITIES: ≈ 3 %, 6 %, 10 % (NTU RGB+D Kinect v2 clips: 1.6–7.5 %).
    assert 0.015 < cv["mild"] < 0.045 < cv["moderate"] < 0.08 < cv["severe"] < 0.15
    assert inferred["mild"] < inferred["moderate"] < inferred["severe"]


@pytest.mark.parametrize("severity", list(synth.SEVERITIES))
def test_jitter_magnitude_as_documented(severity):
    model = synth.SEVERITIES[severity]
    world = synth.demo_motion(seconds=60.0, seed=5)
    clip = synth.place_in_camera(world, distance=2.5)
    noisy = synth.corrupt(clip, dataclasses.replace(QUIET, **{
        f.name: getattr(model, f.name) for f in dataclasses.fields(NoiseModel) if f.name.startswith("jitter")}), seed=4)
    z = clip.positions[..., 2]
    factor = np.array([model.role_factor(skeljax._topology._role(n)) for n in clip.topology.joints])
    expected_z = model.jitter_sigma * z**2 * factor
    ratio_z = noisy.jitter[..., 2] / expected_z
    ratio_x = noisy.jitter[..., 0] / (model.jitter_lateral * expected_z)
    assert np.std(ratio_z) == pytest.approx(1.0, rel=0.05)
    assert np.std(ratio_x) == pytest.approx(1.0, rel=0.05)
    # Documented σ_z at 2.5 m for a torso joint.
    assert model.jitter_sigma * 2.5**2 == pytest.approx({"mild": 0.0019, "moderate": 0.00375, "severe": 0.0069}[severity], rel=0.02)
    # Temporally coloured: lag-one correlation (1 − white) · exp(−1 / (fps τ)), not white noise.
    rho = np.mean(ratio_z[1:] * ratio_z[:-1]) / np.mean(ratio_z**2)
    expect = (1 - model.jitter_white) * math.exp(-1 / (30 * model.jitter_tau))
    assert rho == pytest.approx(expect, abs=0.03) and rho > 0.3
    assert not (noisy.gross.any() or np.abs(noisy.breathing).max() > 0)


def test_jitter_grows_with_depth():
    world = synth.demo_motion(seconds=60.0, seed=6)
    model = dataclasses.replace(QUIET, jitter_sigma=0.001)
    near = synth.corrupt(synth.place_in_camera(world, distance=1.5), model, seed=1).jitter
    far = synth.corrupt(synth.place_in_camera(world, distance=3.5), model, seed=2).jitter
    torso = [0, 1, 20]  # SpineBase, SpineMid, SpineShoulder: depth ≈ the placement distance
    ratio = far[:, torso, 2].std() / near[:, torso, 2].std()
    assert ratio == pytest.approx((3.5 / 1.5) ** 2, rel=0.15)
    assert far[:, torso, 2].std() > 2 * far[:, torso, 0].std()  # mostly along the optical axis


def _static_arms_clip(frames=900):
    """One pose held still: the left forearm points at the camera, the right one sideways."""
    pose = synth.place_in_camera(synth.demo_motion(seconds=1.0, seed=0)).positions[0].copy()
    idx = skeljax.get_topology("kinect_v2_21").index
    pose[idx["WristLeft"]] = pose[idx["ElbowLeft"]] + [0.0, 0.0, -0.255]
    pose[idx["HandLeft"]] = pose[idx["WristLeft"]] + [0.0, 0.0, -0.075]
    pose[idx["WristRight"]] = pose[idx["ElbowRight"]] + [0.255, 0.0, 0.0]
    pose[idx["HandRight"]] = pose[idx["WristRight"]] + [0.075, 0.0, 0.0]
    return skeljax.Clip(np.repeat(pose[None], frames, axis=0), topology="kinect_v2_21", fps=30.0), idx


def test_breathing_along_optical_axis_only():
    clip, idx = _static_arms_clip(9000)
    model = dataclasses.replace(QUIET, breathing_sigma=0.1, breathing_mean=-0.05, breathing_tau=0.5)
    b = synth.corrupt(clip, model, seed=3).breathing
    along, across = b[:, idx["WristLeft"]], b[:, idx["WristRight"]]
    np.testing.assert_allclose(across, 0.0, atol=1e-15)  # perpendicular bone: |cos θ| = 0
    # Along the bone (z), length 0.255 m · (−0.05 + 0.1 s(t)).
    np.testing.assert_allclose(along[:, :2], 0.0, atol=1e-15)
    dz = -along[:, 2]  # the bone points to −z: lengthening moves the wrist to −z
    assert dz.mean() == pytest.approx(0.255 * -0.05, abs=0.004)
    assert dz.std() == pytest.approx(0.255 * 0.1, rel=0.15)
    # Slow: lag-one correlation exp(−1 / (30 · 0.5)).
    s = dz - dz.mean()
    assert np.mean(s[1:] * s[:-1]) / np.mean(s * s) == pytest.approx(math.exp(-1 / 15), abs=0.03)
    lengths = synth.corrupt(clip, model, seed=3).clip.bone_length_series()
    forearm_l = clip.topology.bone_names.index("ElbowLeft-WristLeft")
    forearm_r = clip.topology.bone_names.index("ElbowRight-WristRight")
    # The right forearm only changes through the elbow's own (upper-arm) breathing.
    assert lengths[:, forearm_l].std() > 0.01 > 10 * lengths[:, forearm_r].std()


def test_outlier_bursts_and_swaps():
    clip, idx = _static_arms_clip(3000)
    noisy = synth.corrupt(clip, dataclasses.replace(QUIET, outlier_rate=0.02), seed=5)
    offset = np.linalg.norm(noisy.clip.positions - clip.positions, axis=-1)
    assert noisy.outlier.sum() > 20 and (noisy.clip.states == 2).all()
    assert (offset[~noisy.outlier] == 0).all()
    runs = []
    for j in range(clip.n_joints):
        m = np.concatenate([[False], noisy.outlier[:, j], [False]])
        starts, stops = np.nonzero(np.diff(m.astype(int)) == 1)[0], np.nonzero(np.diff(m.astype(int)) == -1)[0]
        for a, b in zip(starts, stops):
            runs.append(b - a)
            seg = offset[a:b, j]
            if np.ptp(seg) < 1e-12:  # one burst (not two overlapping)
                assert 0.10 <= seg[0] <= 0.40
    assert 1 <= min(runs) and max(runs) <= 8 and np.median(runs) <= 4

    swaps = synth.corrupt(clip, dataclasses.replace(QUIET, swap_rate=0.05), seed=5)
    assert swaps.swapped.any() and (swaps.clip.states == 2).all()
    hit = swaps.swapped[:, idx["WristLeft"]]
    np.testing.assert_allclose(swaps.clip.positions[hit, idx["WristLeft"]], clip.positions[hit, idx["WristRight"]])
    assert not swaps.swapped[:, [idx["SpineBase"], idx["Head"], idx["ShoulderLeft"]]].any()


def test_occlusions():
    clip, idx = _static_arms_clip(3000)
    model = dataclasses.replace(QUIET, occlusion_rate=0.1, untracked_prob=1.0, nan_prob=0.5)
    noisy = synth.corrupt(clip, model, seed=9)
    assert noisy.inferred.any() and noisy.not_tracked.any()
    # Only limb joints below elbows and knees; not-tracked only for the two distal ones.
    limb = [idx[n + s] for n in ("Elbow", "Wrist", "Hand", "Knee", "Ankle", "Foot") for s in ("Left", "Right")]
    others = [j for j in range(clip.n_joints) if j not in limb]
    assert not (noisy.inferred | noisy.not_tracked)[:, others].any()
    assert not noisy.not_tracked[:, [idx["ElbowLeft"], idx["ElbowRight"], idx["KneeLeft"], idx["KneeRight"]]].any()
    nan = np.isnan(noisy.clip.positions).any(-1)
    assert nan.any() and (nan <= noisy.not_tracked).all()
    garbage = noisy.not_tracked & ~nan
    err = np.linalg.norm(noisy.clip.positions - clip.positions, axis=-1)
    assert garbage.any() and (err[garbage] > 0.19).all()


def test_kinect_like_demo():
    clean, noisy = synth.kinect_like_demo(seed=0, severity="moderate", seconds=5.0)
    assert clean.n_frames == noisy.clip.n_frames == 150
    assert np.mean(clean.positions[:, 0, 2]) == pytest.approx(2.5, abs=1e-9)
    assert noisy.model == synth.SEVERITIES["moderate"] and noisy.seed == 0
    again = synth.kinect_like_demo(seed=0, severity="moderate", seconds=5.0)[1]
    np.testing.assert_array_equal(noisy.clip.positions, again.clip.positions)


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown severity 'wild'"):
        synth.noise_model("wild")
    with pytest.raises(ValueError, match="jitter_tau must be > 0"):
        NoiseModel(jitter_tau=0.0)
    with pytest.raises(ValueError, match="outlier_frames"):
        NoiseModel(outlier_frames=(3, 1))
    clip = synth.demo_motion(seconds=1.0)
    pos = clip.positions.copy()
    pos[3, 4] = np.nan
    with pytest.raises(ValueError, match="every joint present"):
        synth.corrupt(clip.replace(positions=pos), "mild")


def test_bvh_clip_through_the_pipeline(shared_data):
    world = skeljax.read(shared_data / "mocap" / "cmu" / "01_01.bvh")[0]
    clip = synth.place_in_camera(synth.resample(world, 30.0))
    assert clip.fps == 30.0 and clip.n_frames == 688
    assert 2.0 < np.median(clip.positions[..., 2]) < 3.0
    noisy = synth.corrupt(clip, "moderate", seed=0)
    assert noisy.clip.positions.shape == clip.positions.shape


def _kinect_v1_real_statistics(clean, cor):
    """Gross rates (> 100 mm) of arms and legs and the per-axis std of the non-gross residual
    (de-meaned per joint) at the 12 joints of `benchmarks/kinect_error_model.py`."""
    idx = clean.topology.index
    arms = [idx[f"{j}{s}"] for j in ("Shoulder", "Elbow", "Wrist") for s in ("Left", "Right")]
    legs = [idx[f"{j}{s}"] for j in ("Hip", "Knee", "Ankle") for s in ("Left", "Right")]
    res = cor.clip.positions - clean.positions
    gross = np.linalg.norm(res, axis=-1) > 0.1
    parts = [res[~gross[:, j], j] - res[~gross[:, j], j].mean(0) for j in arms + legs]
    return gross[:, arms].mean(), gross[:, legs].mean(), np.concatenate(parts).std(0)


def test_kinect_v1_real_reproduces_its_target_statistics():
    # The preset's documented targets, measured on real Kinect v1 residuals (kinect_error_model.py):
    # gross rate arms 3.0 %, legs 16.2 %; non-gross residual std x 15.6, y 27.5, z 20.0 mm. Failures
    # are rare, long events: pooled over six 60 s clips (the script's calibration set).
    assert synth.noise_model("kinect_v1_real") is synth.KINECT_V1_REAL
    stats = []
    for seed in range(6):
        clean = synth.place_in_camera(synth.demo_motion(seconds=60.0, fps=30.0, seed=seed), distance=2.66)
        cor = synth.corrupt(clean, "kinect_v1_real", seed=seed)
        stats.append(_kinect_v1_real_statistics(clean, cor))
        # Every failure is reported tracked (the real recordings have no states): rotated limbs
        # (kind 4) and whole-limb swaps; no outliers, occlusions or NaN.
        assert (cor.clip.states == skeljax.TRACKED).all() and np.isfinite(cor.clip.positions).all()
        assert set(np.unique(cor.failure_kind)) <= {0, 4} and not cor.outlier.any()
    again = synth.corrupt(clean, "kinect_v1_real", seed=5)
    np.testing.assert_array_equal(cor.clip.positions, again.clip.positions)
    np.testing.assert_array_equal(cor.failure_kind, again.failure_kind)
    assert not np.array_equal(synth.corrupt(clean, "kinect_v1_real", seed=6).clip.positions, cor.clip.positions)
    arms = np.mean([a for a, _, _ in stats])
    legs = np.mean([b for _, b, _ in stats])
    std = np.mean([c for _, _, c in stats], axis=0)
    assert arms == pytest.approx(0.030, abs=0.01)
    assert legs == pytest.approx(0.162, abs=0.04)
    np.testing.assert_allclose(std, [0.0156, 0.0275, 0.0200], rtol=0.1)
    assert std[1] > std[2] > std[0]  # Kinect v1: vertical > depth > lateral


def test_rotated_limbs_keep_bone_lengths_and_new_fields_default_off(clean):
    clip = clean.frames(slice(0, 900))
    model = dataclasses.replace(QUIET, rotate_leg_rate=0.5, rotate_leg_frames=(5, 40))
    cor = synth.corrupt(clip, model, seed=3)
    hit = cor.failure_kind == 4
    assert hit.any() and (cor.gross >= hit).all() and (cor.clip.states == skeljax.TRACKED).all()
    idx = clip.topology.index
    legs = {idx[f"{j}{s}"] for j in ("Knee", "Ankle", "Foot") for s in ("Left", "Right")}
    assert set(np.nonzero(hit.any(0))[0]) <= legs  # hips are pivots, never moved
    np.testing.assert_allclose(cor.clip.bone_length_series(), clip.bone_length_series(), atol=1e-9)
    moved = np.linalg.norm(cor.clip.positions - clip.positions, axis=-1)
    assert (moved[~hit] == 0).all() and moved[hit].max() > 0.1
    # The new fields at their defaults leave a preset's output unchanged.
    base = synth.corrupt(clip, "moderate", seed=4)
    same = synth.corrupt(clip, dataclasses.replace(synth.SEVERITIES["moderate"], jitter_vertical=0.35,
                                                   jitter_parent_corr=0.0, jitter_length_factor=1.0), seed=4)
    np.testing.assert_array_equal(base.clip.positions, same.clip.positions)
    # Spatially correlated jitter: the bone's two ends move together, each with the same variance.
    corr = synth.corrupt(clip, dataclasses.replace(QUIET, jitter_sigma=0.001, jitter_parent_corr=0.8), seed=5).jitter
    e, w = idx["ElbowLeft"], idx["WristLeft"]
    assert np.corrcoef(corr[:, e, 2], corr[:, w, 2])[0, 1] > 0.6


def test_turned_away_reads_the_body_mirrored():
    # heading: 0 facing the camera, ±180° the back to it; place_in_camera's yaw turns the person.
    facing = synth.place_in_camera(synth.demo_motion(seconds=10.0, seed=1))
    back = synth.place_in_camera(synth.demo_motion(seconds=10.0, seed=1), yaw=140.0)  # turns in and out
    assert np.abs(np.degrees(synth.heading(facing))).max() < 90
    assert np.abs(np.degrees(synth.heading(back))).min() > 80
    model = dataclasses.replace(QUIET, turned_away_heading=100.0)
    assert not synth.corrupt(facing, model, seed=2).swapped.any()  # no turn, no mirror: no random draw
    cor = synth.corrupt(back, model, seed=2)
    turned = np.abs(np.degrees(synth.heading(back))) > 100.0
    assert 0 < turned.sum() < back.n_frames
    idx = back.topology.index
    for a, b in back.topology.symmetric:  # every left/right pair exchanged exactly where turned
        assert (cor.swapped[:, idx[a]] == turned).all() and (cor.swap_kind[turned, idx[a]] == 4).all()
        np.testing.assert_allclose(cor.clip.positions[turned, idx[a]], back.positions[turned, idx[b]])
    assert not cor.swapped[:, idx["SpineBase"]].any()
    with pytest.raises(ValueError, match="turned_away_heading"):
        NoiseModel(turned_away_heading=0.0)
