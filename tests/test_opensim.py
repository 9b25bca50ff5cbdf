"""The OpenSim joint-centre model for Kinect skeletons (skeljax._opensim, the `opensim` extra).

The model-file tests need no OpenSim and always run; the rest skip when `opensim` is absent."""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from skeljax import synth
from skeljax import _opensim as so
from skeljax._clip import Clip
from skeljax._errors import InputError
from skeljax._io.trc import R_CAMERA_TO_OPENSIM, write_trc


@pytest.fixture(scope="module")
def demo():
    return synth.place_in_camera(synth.demo_motion(seconds=1), distance=2.5)


# ---- the shipped files (no OpenSim needed) -------------------------------------------------


def test_shipped_files_are_the_generated_model():
    # `write_generic_model` wrote them; a change to the builder must be followed by rewriting them.
    assert so.MODEL_FILE.read_text() == so.model_xml(markers=False)
    assert so.MARKERS_FILE.read_text() == so.markers_xml()
    assert so.MODEL_FILE.parent.name == "opensim" and so.MODEL_FILE.parent.parent.name == "_data"


def test_model_file_structure():
    model = ET.parse(so.MODEL_FILE).getroot().find("Model")
    bodies = [b.get("name") for b in model.iter("Body")]
    assert len(bodies) == 15 and len(set(bodies)) == 15
    coords = [c.get("name") for c in model.iter("Coordinate")]
    assert len(coords) == 35 and len(set(coords)) == 35
    assert model.find("MarkerSet") is None  # the markers are a file of their own
    for right, left in so.ANGLES.values():
        assert right in coords and left in coords
    clamped = {c.get("name"): c.findtext("clamped") for c in model.iter("Coordinate")}
    assert {n for n, v in clamped.items() if v == "true"} == {"knee_angle_r", "knee_angle_l",
                                                              "elbow_flex_r", "elbow_flex_l", "ankle_rotation_r",
                                                              "ankle_rotation_l", "hip_rotation_r", "hip_rotation_l"}
    markers = ET.parse(so.MARKERS_FILE).getroot().find("MarkerSet")
    names = [m.get("name") for m in markers.iter("Marker")]
    assert set(names) == set(so.MARKERS) and len(names) == 21
    for m in markers.iter("Marker"):
        assert m.findtext("socket_parent_frame").removeprefix("/bodyset/") in bodies


def test_clip_dimensions_measure_the_clip(demo):
    d = so.clip_dimensions(demo)
    assert set(so.GENERIC) <= set(d)
    names = list(demo.topology.joints)
    p = demo.positions
    thigh = np.median(np.linalg.norm(p[:, names.index("KneeLeft")] - p[:, names.index("HipLeft")], axis=-1))
    assert d["thigh"] == pytest.approx(thigh, rel=0.05)
    assert d["hip_width"] == pytest.approx(
        np.median(np.linalg.norm(p[:, names.index("HipLeft")] - p[:, names.index("HipRight")], axis=-1)))
    f = so.scale_factors(so.GENERIC)
    assert all(v == pytest.approx(1.0) for xyz in f.values() for v in xyz)


def kinect_v1_clip(clip: Clip) -> Clip:
    """`clip` (kinect_v2_21) as a Kinect v1 skeleton: renamed joints, no Neck."""
    from skeljax._topology import get_topology

    v1 = get_topology("kinect_v1")
    back = {v: k for k, v in so.KINECT_V1.items()}
    names = list(clip.topology.joints)
    idx = [names.index(back.get(n, n) if n not in so.KINECT_V1 else so.KINECT_V1[n]) for n in v1.joints]
    return Clip(positions=clip.positions[:, idx], topology=v1, fps=clip.fps)


def test_kinect_v1_maps_onto_the_model(demo):
    v1 = kinect_v1_clip(demo)
    m = so.model_clip(v1)
    assert m.topology.name == "kinect_v2_21" and tuple(m.topology.joints) == so.MARKERS
    assert np.isnan(m.positions[:, so.MARKERS.index("Neck")]).all()
    np.testing.assert_allclose(m.positions[:, so.MARKERS.index("SpineBase")],
                               demo.positions[:, list(demo.topology.joints).index("SpineBase")])
    d, d2 = so.clip_dimensions(v1), so.clip_dimensions(demo)
    assert d["thigh"] == pytest.approx(d2["thigh"])
    assert d["neck"] + d["head"] == pytest.approx(np.median(np.linalg.norm(
        demo.positions[:, so.MARKERS.index("Head")] - demo.positions[:, so.MARKERS.index("SpineShoulder")], axis=-1)))


def test_other_topologies_are_refused():
    from skeljax._topology import get_topology

    t = get_topology("azure_kinect")
    clip = Clip(positions=np.zeros((3, t.n_joints, 3)), topology=t)
    with pytest.raises(InputError, match="lacks the joints"):
        so.model_clip(clip)


def test_second_difference_rms():
    t = np.arange(10.0)
    assert so.second_difference_rms(t**2) == pytest.approx(2.0)
    assert so.second_difference_rms(3 * t + 1) == pytest.approx(0.0)
    x = t**2
    x[4] = np.nan
    assert so.second_difference_rms(x) == pytest.approx(2.0)


def test_missing_opensim_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "opensim", None)
    with pytest.raises(InputError, match=r"skeljax\[opensim\]"):
        so.load_model()


# ---- with OpenSim -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def osim():
    return pytest.importorskip("opensim")  # the skeljax[opensim] extra


def test_shipped_model_loads(osim):
    model = so.load_model()
    assert model.getMarkerSet().getSize() == 21
    assert model.getCoordinateSet().getSize() == 35
    assert model.getBodySet().getSize() == 15
    model.initSystem()


def test_scaled_model_has_the_clips_distances(osim, demo):
    d = so.clip_dimensions(demo)
    model = so.scale_model(demo)
    pairs = [("SpineBase", "SpineMid"), ("SpineMid", "SpineShoulder"), ("HipLeft", "HipRight"),
             ("KneeRight", "AnkleRight"), ("ShoulderLeft", "ElbowLeft"), ("ElbowRight", "WristRight")]
    got = so.model_distances(model, pairs)
    want = [d["spine_lower"], d["spine_upper"], d["hip_width"], d["shank"], d["upper_arm"], d["forearm"]]
    np.testing.assert_allclose(got, want, atol=1e-9)


def _model_markers(osim, model, poses: list[dict[str, float]]) -> np.ndarray:
    """Marker positions `[frames, 21, 3]` (OpenSim axes, m) of `model` at coordinate values (degrees)."""
    state = model.initSystem()
    cs, ms = model.getCoordinateSet(), model.getMarkerSet()
    out = []
    for pose in poses:
        for name, deg in pose.items():
            value = deg if name.startswith("pelvis_t") else np.radians(deg)
            cs.get(name).setValue(state, float(value), False)
        model.assemble(state)
        model.realizePosition(state)
        row = []
        for m in so.MARKERS:
            p = ms.get(m).getLocationInGround(state)
            row.append([p.get(0), p.get(1), p.get(2)])
        out.append(row)
    return np.asarray(out)


def test_ik_recovers_known_angles(osim, tmp_path):
    model = so.load_model()
    t = np.linspace(0, 1, 20)
    poses = [{"pelvis_tx": 2.5, "pelvis_ty": 0.9, "pelvis_rotation": 20 * s,
              "knee_angle_r": 10 + 60 * s, "knee_angle_l": 40 - 30 * s, "hip_flexion_r": 30 * s,
              "hip_adduction_l": 5.0, "elbow_flex_r": 20 + 80 * s, "elbow_flex_l": 50.0,
              "arm_flex_r": 40 * s, "arm_add_l": -20.0, "lumbar_extension": 10 * s} for s in t]
    markers = _model_markers(osim, model, poses)
    cam = markers @ R_CAMERA_TO_OPENSIM  # (R.T @ p) for each point: back to camera axes
    clip = Clip(positions=cam, topology="kinect_v2_21", fps=30.0)
    result = so.joint_angles(clip, tmp_path)
    assert not result.warnings
    assert result.marker_rms.max() < 2e-3  # measured: 0.35–0.7 mm (IK accuracy 1e-5, 6-decimal mm)
    # Knee, elbow and shoulder come back within 0.5° (measured: ≤ 0.36°). The pelvis is three
    # markers 6 cm apart, so pelvis tilt, lumbar extension and hip flexion trade against each
    # other at sub-millimetre marker cost (measured: up to 3.1° each): a looser bound there.
    for name, tol in (("knee_angle_r", 0.5), ("knee_angle_l", 0.5), ("elbow_flex_r", 0.5), ("elbow_flex_l", 0.5),
                      ("arm_flex_r", 0.5), ("arm_add_l", 0.5), ("hip_flexion_r", 4.0), ("pelvis_tilt", 4.0)):
        np.testing.assert_allclose(result.coordinates[name], [p.get(name, 0.0) for p in poses], atol=tol,
                                   err_msg=name)
    assert result.centre_disagreement == {c: 0 for c in so.CENTRE_FLEXION}
    idx = [so.MARKERS.index(j) for j in so.CENTRE_FLEXION["knee_angle_r"]]
    np.testing.assert_allclose(so.centre_flexion(markers, *idx), [p["knee_angle_r"] for p in poses], atol=1e-6)
    assert (tmp_path / "ik.mot").is_file() and (tmp_path / "model_scaled.osim").is_file()
    # The TRC file the IK read opens in OpenSim's own reader with the clip's frames and markers.
    table = osim.TRCFileAdapter().read(str(tmp_path / "markers.trc"))["markers"]
    assert (table.getNumRows(), table.getNumColumns()) == (20, 21)


def test_ik_skips_a_gap_without_warnings(osim, demo):
    pos = demo.positions.copy()
    pos[5:9, list(demo.topology.joints).index("KneeRight")] = np.nan  # a gap
    result = so.joint_angles(demo.replace(positions=pos))
    assert not result.warnings
    assert len(result.times) == demo.n_frames and result.marker_frames["KneeRight"] == demo.n_frames - 4
    assert np.isfinite(result.coordinates["knee_angle_r"]).all()


def test_ik_names_markers_it_leaves_out(osim, demo, tmp_path):
    from skeljax._topology import get_topology

    pos = demo.positions.copy()
    pos[:, list(demo.topology.joints).index("HandLeft")] = np.nan  # never seen: generic hand length
    result = so.joint_angles(demo.replace(positions=pos))
    assert result.warnings == [
        "[skeljax warning] model marker HandLeft is empty in every frame of markers.trc"]
    keep = [n for n in so.MARKERS if n != "HandRight"]
    clip = so.model_clip(demo)
    sub = clip.replace(positions=clip.positions[:, [so.MARKERS.index(n) for n in keep]],
                       states=None, topology=get_topology("kinect_v2_21").subset(keep))
    trc = write_trc(tmp_path / "sub.trc", sub)[0]
    result = so.inverse_kinematics(trc, so.scale_model(demo))
    assert result.warnings == ["[skeljax warning] model marker HandRight is not in sub.trc: IK leaves it out"]
    assert result.marker_frames["HandRight"] == 0 and np.isfinite(result.marker_rms).all()
