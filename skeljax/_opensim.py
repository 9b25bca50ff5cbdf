"""Joint angles through OpenSim inverse kinematics (`pip install skeljax[opensim]`).

A Kinect v2 skeleton is a set of joint centres, so the model here is a small one built for
them: 15 rigid segments (pelvis, torso, head, and per side femur, tibia, foot, humerus, ulna,
hand), 35 coordinates, and one marker per Kinect v2 joint (the first 21, `kinect_v2_21`; hand
tips and thumbs have no segment) placed at that joint's centre. It ships with the package:
`skeljax/_data/opensim/kinect_v2.osim` (the model without markers) and
`skeljax/_data/opensim/kinect_v2_markers.xml` (its `MarkerSet`), as Pose2Sim ships its models
and marker sets apart; `model_xml` and `markers_xml` make their text (`write_generic_model`
rewrites the files), `load_model` loads them. Segments have no geometry (no mesh files). Axes are OpenSim's (x forward, y up, z to the person's right), as `skeljax._io.trc`
writes them; with every coordinate 0 the person stands upright facing +x, arms hanging.

**Segments, joints and markers** (marker → segment; the joint that moves the segment; its
coordinates, in the order of rotation, all in degrees in the results):

| segment | joint (parent) | coordinates (axis) | markers |
|---|---|---|---|
| pelvis | ground_pelvis (ground), 6 DOF | pelvis_tilt (z), pelvis_list (x), pelvis_rotation (y), pelvis_tx/ty/tz | SpineBase, HipLeft, HipRight |
| torso | lumbar (pelvis, at SpineBase) | lumbar_extension (z), lumbar_bending (x), lumbar_rotation (y) | SpineMid, SpineShoulder, ShoulderLeft, ShoulderRight |
| head | neck (torso, at SpineShoulder) | neck_flexion (z), neck_bending (x) | Neck, Head |
| femur_r / _l | hip_r / _l (pelvis, at HipRight / HipLeft) | hip_flexion (z), hip_adduction (±x), hip_rotation (±y, clamped) | KneeRight / KneeLeft |
| tibia_r / _l | knee_r / _l (femur, at the knee) | knee_angle (−z: positive = flexion) | AnkleRight / AnkleLeft |
| foot_r / _l | ankle_r / _l (tibia, at the ankle) | ankle_rotation (±y: toe-in positive, clamped ±60°), ankle_angle (z: positive = dorsiflexion) | FootRight / FootLeft |
| humerus_r / _l | shoulder_r / _l (torso, at ShoulderRight / ShoulderLeft) | arm_flex (z), arm_add (±x), arm_rot (±y) | ElbowRight / ElbowLeft |
| ulna_r / _l | elbow_r / _l (humerus, at the elbow) | elbow_flex (z: positive = flexion) | WristRight / WristLeft |
| hand_r / _l | wrist_r / _l (ulna, at the wrist) | wrist_flex (z), wrist_dev (±x) | HandRight / HandLeft |

Knee and elbow are clamped to −20…170° (`HINGE_RANGE`), hip rotation to ±90°
(`AXIAL_ROTATION`) and the foot's rotation to ±60° (`FOOT_ROTATION`); IK respects clamps. With
joint-centre markers a bent knee fits as well hyperextended with the thigh turned 180°, and IK,
warm-started from the previous frame, can settle there; the shoulder's arm_rot stays free (see
the constants' comments and docs/biomechanics.md). Coordinates end in `_r` or `_l`. Left-side x and y axes are negated, so a coordinate means the
same anatomical motion on both sides (adduction toward the midline, rotation internal,
flexion forward). Flexion of hip and shoulder moves the limb forward; 0 is hanging straight.

**Kinect v1** (`model_clip`): its 20 joints map onto the markers by `KINECT_V1` (HipCenter →
SpineBase, Spine → SpineMid, ShoulderCenter → SpineShoulder, the rest by name); it has no Neck,
so that marker is empty (IK leaves it out; `IKResult.warnings` says so) and the head segment's
neck/head split is the generic one.

**Scaling** (`scale_model`): the model is made at the clip's own distances between joint
centres (`clip_dimensions`: the median over the frames where both joints are present, so that
the raw and the refined skeleton each get a model of their own lengths): hip width and the hip
centres' drop below SpineBase, SpineBase→SpineMid, SpineMid→SpineShoulder, shoulder width and
drop, SpineShoulder→Neck→Head, and per limb bone the mean of left and right. Every marker is a
joint centre, so this is what scaling by measured marker distances plus marker placement does;
OpenSim's own `Model.scale` with a `ScaleSet` (`scale_model_opensim`, the last step of
`ScaleTool`) gives a segment only three factors, which cannot fit SpineMid and the shoulders'
height within the one torso segment (measured on `synth.demo_motion`: SpineBase–SpineMid 0.280 m
in the model against 0.270 m in the clip; `scale_model` fits it). `model_distances` measures a
model.

**Inverse kinematics** (`inverse_kinematics`): OpenSim's `InverseKinematicsTool` on a TRC file
(every model marker weighted 1, accuracy 1e-5); missing markers (empty TRC fields) are left out
of their frame, as OpenSim does; a model marker that the file lacks or leaves empty in every
frame is skipped silently by OpenSim, so skeljax adds a warning line for it. Returns the coordinates of every frame in degrees (metres for
the pelvis translations), OpenSim's per-frame marker RMS and max error, and the warnings
OpenSim logged while it ran.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ._clip import Clip
from ._errors import InputError

DATA = Path(__file__).parent / "_data" / "opensim"
MODEL_FILE = DATA / "kinect_v2.osim"
MARKERS_FILE = DATA / "kinect_v2_markers.xml"

# The generic adult's segment dimensions (m): distances between Kinect v2 joint centres, about
# the medians of the shared NTU recordings' refined skeletons; scaling replaces them per clip.
GENERIC: dict[str, float] = {
    "hip_width": 0.16,  # HipLeft–HipRight
    "hip_drop": 0.06,  # hip centres below SpineBase
    "spine_lower": 0.28,  # SpineBase–SpineMid
    "spine_upper": 0.20,  # SpineMid–SpineShoulder
    "shoulder_width": 0.34,  # ShoulderLeft–ShoulderRight
    "shoulder_drop": 0.05,  # shoulder centres below SpineShoulder
    "neck": 0.07,  # SpineShoulder–Neck
    "head": 0.15,  # Neck–Head
    "thigh": 0.40,  # Hip–Knee
    "shank": 0.38,  # Knee–Ankle
    "foot_forward": 0.12,  # Ankle–Foot, forward part
    "foot_down": 0.05,  # Ankle–Foot, downward part
    "upper_arm": 0.27,  # Shoulder–Elbow
    "forearm": 0.24,  # Elbow–Wrist
    "hand": 0.08,  # Wrist–Hand
}

# The joints with a marker, in the order of `kinect_v2_21`.
MARKERS = ("SpineBase", "SpineMid", "Neck", "Head", "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
           "ShoulderRight", "ElbowRight", "WristRight", "HandRight", "HipLeft", "KneeLeft", "AnkleLeft",
           "FootLeft", "HipRight", "KneeRight", "AnkleRight", "FootRight", "SpineShoulder")

# Segment: (mass kg, the y extent for the centre of mass, m) — rough adult values; IK uses none.
_MASS = {"pelvis": 11.0, "torso": 26.0, "head": 5.0, "femur": 8.0, "tibia": 3.5, "foot": 1.2,
         "humerus": 2.0, "ulna": 1.2, "hand": 0.5}

# Knee and elbow are hinges clamped to this range (degrees), which IK respects: with joint-centre
# markers a bent knee fits as well flexed (+) as hyperextended (−) with the hip turned 180°, and
# unclamped IK picks the wrong one on some frames (measured: a 90° RMS error against the marker
# ground truth on one real trial's left knee). The lower bound lets a straight, noisy limb read
# slightly negative.
HINGES = ("knee_angle", "elbow_flex", "ankle_rotation", "hip_rotation")
HINGE_RANGE = (-20.0, 170.0)
# The foot turns about the shank's long axis too (toe-out), clamped to this range: with the ankle
# a hinge parallel to the knee, the Foot marker had to lie in the leg's plane and IK bent the knee
# to reach it (measured on the refined 3r lifting trial: left knee flexion 23.9° RMS from the
# marker ground truth with the hinge alone, against 12.0° for the flexion of the joint centres).
FOOT_ROTATION = (-60.0, 60.0)
# Hip axial rotation, clamped: the leg's mirror solution (knee bent the other way, the thigh
# turned 180° about its axis) lies outside, so IK, which starts each frame from the last one,
# cannot settle in it (measured on the 3r lifting trial, 900 frames: left knee flexion 9.2° RMS
# from the ground truth against 14.3° unclamped). The shoulder's arm_rot is not clamped: ±90°
# and ±120° made the refined NTU elbows jitter 2–4× more (arms raised sideways, where arm_flex
# and arm_rot share an axis), and neither kept raw 3r's right elbow out of its mirror solution
# in every setting (see docs/biomechanics.md).
AXIAL_ROTATION = (-90.0, 90.0)

ANGLES = {  # the angles the notebook and the docs show: label → (right, left) coordinate
    "knee flexion": ("knee_angle_r", "knee_angle_l"),
    "elbow flexion": ("elbow_flex_r", "elbow_flex_l"),
    "shoulder flexion": ("arm_flex_r", "arm_flex_l"),
    "shoulder adduction": ("arm_add_r", "arm_add_l"),
    "hip flexion": ("hip_flexion_r", "hip_flexion_l"),
}


def _opensim():
    """The `opensim` module, or an `InputError` naming the extra."""
    global _LOG_FILE_OFF
    try:
        import opensim
    except ImportError:
        raise InputError("joint angles need OpenSim: pip install 'skeljax[opensim]' (or pip install opensim)") from None
    if not _LOG_FILE_OFF:
        # OpenSim opens `opensim.log` at its first message in the working directory of that
        # moment, which is the model file's folder while a model loads (it changes directory
        # there): inside the installed package. Its messages still reach the console.
        opensim.Logger.removeFileSink()
        _LOG_FILE_OFF = True
    return opensim


_LOG_FILE_OFF = False


# ---- the model ------------------------------------------------------------------------------


def _marker_places(d: dict[str, float]) -> dict[str, tuple[str, tuple[float, float, float]]]:
    """Marker → (segment, location in the segment's frame) for dimensions `d`."""
    hw, sw = d["hip_width"] / 2, d["shoulder_width"] / 2
    spine = d["spine_lower"] + d["spine_upper"]
    places = {
        "SpineBase": ("pelvis", (0.0, 0.0, 0.0)),
        "SpineMid": ("torso", (0.0, d["spine_lower"], 0.0)),
        "SpineShoulder": ("torso", (0.0, spine, 0.0)),
        "Neck": ("head", (0.0, d["neck"], 0.0)),
        "Head": ("head", (0.0, d["neck"] + d["head"], 0.0)),
    }
    for side, name, z in (("r", "Right", 1.0), ("l", "Left", -1.0)):
        places[f"Hip{name}"] = ("pelvis", (0.0, -d["hip_drop"], z * hw))
        places[f"Knee{name}"] = (f"femur_{side}", (0.0, -d["thigh"], 0.0))
        places[f"Ankle{name}"] = (f"tibia_{side}", (0.0, -d["shank"], 0.0))
        places[f"Foot{name}"] = (f"foot_{side}", (d["foot_forward"], -d["foot_down"], 0.0))
        places[f"Shoulder{name}"] = ("torso", (0.0, spine - d["shoulder_drop"], z * sw))
        places[f"Elbow{name}"] = (f"humerus_{side}", (0.0, -d["upper_arm"], 0.0))
        places[f"Wrist{name}"] = (f"ulna_{side}", (0.0, -d["forearm"], 0.0))
        places[f"Hand{name}"] = (f"hand_{side}", (0.0, -d["hand"], 0.0))
    return places


def _v(x) -> str:
    return " ".join(format(float(c), ".10g") for c in x)


def _joint_xml(name: str, parent: str, child: str, location, axes) -> str:
    """A `CustomJoint` at `location` in `parent`'s frame (the child's origin there): `axes` lists
    (coordinate, axis, (min, max)) rotations in order, then (coordinate, None, (min, max))
    translations along x, y, z (degrees or metres)."""
    rotations = [a for a in axes if a[1] is not None]
    translations = [a for a in axes if a[1] is None]
    used = [tuple(abs(v) for v in a[1]) for a in rotations]
    spare = [v for v in ((1, 0, 0), (0, 1, 0), (0, 0, 1)) if v not in used]
    coords, transform = [], []
    for coord, _, (lo, hi) in rotations:
        coords.append((coord, math.radians(lo), math.radians(hi)))
    for coord, _, (lo, hi) in translations:
        coords.append((coord, lo, hi))
    for i in range(3):
        if i < len(rotations):
            coord, axis = rotations[i][0], rotations[i][1]
            fn = '<LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction>'
        else:
            coord, axis = "", spare.pop(0)
            fn = '<Constant name="function"><value>0</value></Constant>'
        transform.append(f'<TransformAxis name="rotation{i + 1}"><coordinates>{coord}</coordinates>'
                         f"<axis>{_v(axis)}</axis>{fn}</TransformAxis>")
    for i in range(3):
        axis = [0, 0, 0]
        axis[i] = 1
        if i < len(translations):
            coord = translations[i][0]
            fn = '<LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction>'
        else:
            coord, fn = "", '<Constant name="function"><value>0</value></Constant>'
        transform.append(f'<TransformAxis name="translation{i + 1}"><coordinates>{coord}</coordinates>'
                         f"<axis>{_v(axis)}</axis>{fn}</TransformAxis>")
    coord_xml = "".join(
        f'<Coordinate name="{c}"><default_value>0</default_value><range>{_v((lo, hi))}</range>'
        f"<clamped>{'true' if c.startswith(HINGES) else 'false'}</clamped><locked>false</locked></Coordinate>"
        for c, lo, hi in coords)
    parent_path = "/ground" if parent == "ground" else f"/bodyset/{parent}"
    return (
        f'<CustomJoint name="{name}"><socket_parent_frame>{parent}_offset</socket_parent_frame>'
        f"<socket_child_frame>{child}_offset</socket_child_frame><coordinates>{coord_xml}</coordinates>"
        f'<frames><PhysicalOffsetFrame name="{parent}_offset"><socket_parent>{parent_path}</socket_parent>'
        f"<translation>{_v(location)}</translation><orientation>0 0 0</orientation></PhysicalOffsetFrame>"
        f'<PhysicalOffsetFrame name="{child}_offset"><socket_parent>/bodyset/{child}</socket_parent>'
        f"<translation>0 0 0</translation><orientation>0 0 0</orientation></PhysicalOffsetFrame></frames>"
        f"<SpatialTransform>{''.join(transform)}</SpatialTransform></CustomJoint>"
    )


def _model_parts(d: dict[str, float]) -> tuple[list[tuple[str, str, float]], list[str]]:
    """The bodies (name, mass kind, length below the origin) and joints' XML of the model."""
    spine = d["spine_lower"] + d["spine_upper"]
    full = (-180, 180)
    trunk = (-120, 120)
    bodies = [("pelvis", "pelvis", 0.0), ("torso", "torso", -spine), ("head", "head", -(d["neck"] + d["head"]))]
    joints = [
        _joint_xml("ground_pelvis", "ground", "pelvis", (0, 0, 0), [
            ("pelvis_tilt", (0, 0, 1), full), ("pelvis_list", (1, 0, 0), full), ("pelvis_rotation", (0, 1, 0), full),
            ("pelvis_tx", None, (-20, 20)), ("pelvis_ty", None, (-20, 20)), ("pelvis_tz", None, (-20, 20))]),
        _joint_xml("lumbar", "pelvis", "torso", (0, 0, 0), [
            ("lumbar_extension", (0, 0, 1), trunk), ("lumbar_bending", (1, 0, 0), trunk),
            ("lumbar_rotation", (0, 1, 0), trunk)]),
        _joint_xml("neck", "torso", "head", (0, spine, 0), [
            ("neck_flexion", (0, 0, 1), trunk), ("neck_bending", (1, 0, 0), trunk)]),
    ]
    for side, z in (("r", 1), ("l", -1)):
        bodies += [(f"femur_{side}", "femur", d["thigh"]), (f"tibia_{side}", "tibia", d["shank"]),
                   (f"foot_{side}", "foot", 0.0), (f"humerus_{side}", "humerus", d["upper_arm"]),
                   (f"ulna_{side}", "ulna", d["forearm"]), (f"hand_{side}", "hand", d["hand"])]
        joints += [
            _joint_xml(f"hip_{side}", "pelvis", f"femur_{side}", (0, -d["hip_drop"], z * d["hip_width"] / 2), [
                (f"hip_flexion_{side}", (0, 0, 1), full), (f"hip_adduction_{side}", (z, 0, 0), full),
                (f"hip_rotation_{side}", (0, z, 0), AXIAL_ROTATION)]),
            _joint_xml(f"knee_{side}", f"femur_{side}", f"tibia_{side}", (0, -d["thigh"], 0), [
                (f"knee_angle_{side}", (0, 0, -1), HINGE_RANGE)]),
            _joint_xml(f"ankle_{side}", f"tibia_{side}", f"foot_{side}", (0, -d["shank"], 0), [
                (f"ankle_rotation_{side}", (0, z, 0), FOOT_ROTATION), (f"ankle_angle_{side}", (0, 0, 1), full)]),
            _joint_xml(f"shoulder_{side}", "torso", f"humerus_{side}",
                       (0, spine - d["shoulder_drop"], z * d["shoulder_width"] / 2), [
                (f"arm_flex_{side}", (0, 0, 1), full), (f"arm_add_{side}", (z, 0, 0), full),
                (f"arm_rot_{side}", (0, z, 0), full)]),
            _joint_xml(f"elbow_{side}", f"humerus_{side}", f"ulna_{side}", (0, -d["upper_arm"], 0), [
                (f"elbow_flex_{side}", (0, 0, 1), HINGE_RANGE)]),
            _joint_xml(f"wrist_{side}", f"ulna_{side}", f"hand_{side}", (0, -d["forearm"], 0), [
                (f"wrist_flex_{side}", (0, 0, 1), full), (f"wrist_dev_{side}", (z, 0, 0), full)]),
        ]
    return bodies, joints


def _markers_xml(d: dict[str, float]) -> str:
    return "".join(
        f'<Marker name="{name}"><socket_parent_frame>/bodyset/{segment}</socket_parent_frame>'
        f"<location>{_v(loc)}</location><fixed>false</fixed></Marker>"
        for name, (segment, loc) in _marker_places(d).items())


_CREDITS = ("skeljax (MIT licence): a joint-centre model for Kinect v2 skeletons, generated by "
            "skeljax._opensim.write_generic_model; see docs/biomechanics.md")


def model_xml(dims: dict[str, float] | None = None, *, markers: bool = True) -> str:
    """The model's `.osim` text for the dimensions `dims` (default `GENERIC`), with its
    markers unless `markers=False`."""
    d = dict(GENERIC, **(dims or {}))
    bodies, joints = _model_parts(d)
    body_xml = []
    for name, kind, length in bodies:
        m = _MASS[kind]
        com = (0, -length / 2, 0)
        body_xml.append(f'<Body name="{name}"><mass>{m:g}</mass><mass_center>{_v(com)}</mass_center>'
                        f"<inertia>{_v((m * 0.01, m * 0.002, m * 0.01, 0, 0, 0))}</inertia></Body>")
    marker_set = (f'<MarkerSet name="markerset"><objects>{_markers_xml(d)}</objects><groups /></MarkerSet>'
                  if markers else "")
    text = (
        '<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000">'
        f'<Model name="skeljax_kinect_v2"><credits>{_CREDITS}</credits>'
        "<length_units>meters</length_units><force_units>N</force_units><gravity>0 -9.80665 0</gravity>"
        f'<BodySet name="bodyset"><objects>{"".join(body_xml)}</objects><groups /></BodySet>'
        f'<JointSet name="jointset"><objects>{"".join(joints)}</objects><groups /></JointSet>'
        f"{marker_set}</Model></OpenSimDocument>\n"
    )
    return _indent(text)


def markers_xml(dims: dict[str, float] | None = None) -> str:
    """The model's marker set as a standalone `MarkerSet` file's text."""
    d = dict(GENERIC, **(dims or {}))
    return _indent('<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000">'
                   f'<MarkerSet name="kinect_v2_markers"><objects>{_markers_xml(d)}</objects><groups />'
                   "</MarkerSet></OpenSimDocument>\n")


def _indent(text: str) -> str:
    import xml.dom.minidom

    pretty = xml.dom.minidom.parseString(text.encode()).toprettyxml(indent="  ", encoding="UTF-8").decode()
    return "\n".join(ln for ln in pretty.splitlines() if ln.strip()) + "\n"


def build_generic_model(dims: dict[str, float] | None = None):
    """The model (`opensim.Model`, markers included) for the dimensions `dims` (default `GENERIC`)."""
    osim = _opensim()
    level = osim.Logger.getLevelString()
    osim.Logger.setLevelString("Warn")  # not its "Loaded model …" lines for a temporary file
    try:
        with tempfile.TemporaryDirectory(prefix="skeljax_osim_") as tmp:
            path = Path(tmp) / "model.osim"
            path.write_text(model_xml(dims))
            model = osim.Model(str(path))
        model.finalizeConnections()
    finally:
        osim.Logger.setLevelString(level)
    return model


def write_generic_model(folder: str | os.PathLike = DATA) -> tuple[Path, Path]:
    """Write the generic model (`kinect_v2.osim`, without markers) and its marker set
    (`kinect_v2_markers.xml`) into `folder`: what `MODEL_FILE` and `MARKERS_FILE` hold. Needs
    no OpenSim (the files are XML text)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MODEL_FILE.name).write_text(model_xml(markers=False))
    (folder / MARKERS_FILE.name).write_text(markers_xml())
    return folder / MODEL_FILE.name, folder / MARKERS_FILE.name


def load_model(model_file: str | os.PathLike = MODEL_FILE, markers_file: str | os.PathLike | None = MARKERS_FILE):
    """The shipped generic model with its marker set (an `opensim.Model`, system not built)."""
    osim = _opensim()
    model = osim.Model(str(model_file))
    if markers_file is not None:
        model.updateMarkerSet(osim.MarkerSet(str(markers_file)))
    model.finalizeConnections()
    return model


# ---- scaling ---------------------------------------------------------------------------------


def _distance(pos: np.ndarray, names: list[str], a: str, b: str, need: bool = True) -> float | None:
    d = np.linalg.norm(pos[:, names.index(a)] - pos[:, names.index(b)], axis=-1)
    d = d[np.isfinite(d)]
    if d.size == 0:
        if not need:
            return None
        raise InputError(f"no frame has both {a} and {b}: cannot scale the model")
    return float(np.median(d))


def clip_dimensions(clip: Clip) -> dict[str, float]:
    """The `GENERIC` dimensions measured on `clip` (medians over frames, metres). A limb bone
    is the mean of its left and right lengths, or the one side seen, or `GENERIC`'s where neither
    is; the trunk's distances must be measurable (an `InputError` otherwise)."""
    clip = model_clip(clip)
    names = list(clip.topology.joints)
    pos = np.asarray(clip.positions, dtype=np.float64)

    def dist(a, b):
        return _distance(pos, names, a, b)

    d: dict[str, float] = {}
    d["hip_width"] = dist("HipLeft", "HipRight")
    to_hip = (dist("SpineBase", "HipLeft") + dist("SpineBase", "HipRight")) / 2
    d["hip_drop"] = math.sqrt(max(to_hip**2 - (d["hip_width"] / 2) ** 2, (0.1 * to_hip) ** 2))
    d["spine_lower"] = dist("SpineBase", "SpineMid")
    d["spine_upper"] = dist("SpineMid", "SpineShoulder")
    d["shoulder_width"] = dist("ShoulderLeft", "ShoulderRight")
    to_sh = (dist("SpineShoulder", "ShoulderLeft") + dist("SpineShoulder", "ShoulderRight")) / 2
    d["shoulder_drop"] = math.sqrt(max(to_sh**2 - (d["shoulder_width"] / 2) ** 2, (0.1 * to_sh) ** 2))
    if np.isfinite(pos[:, names.index("Neck")]).any():
        d["neck"] = dist("SpineShoulder", "Neck")
        d["head"] = dist("Neck", "Head")
    else:  # Kinect v1: no Neck joint; SpineShoulder→Head split in the generic proportion
        up = dist("SpineShoulder", "Head")
        d["neck"] = up * GENERIC["neck"] / (GENERIC["neck"] + GENERIC["head"])
        d["head"] = up - d["neck"]
    for key, (a, b) in {"thigh": ("Hip", "Knee"), "shank": ("Knee", "Ankle"), "upper_arm": ("Shoulder", "Elbow"),
                        "forearm": ("Elbow", "Wrist"), "hand": ("Wrist", "Hand"), "foot": ("Ankle", "Foot")}.items():
        sides = [_distance(pos, names, a + side, b + side, need=False) for side in ("Left", "Right")]
        sides = [v for v in sides if v is not None]
        # A bone seen on one side only takes that side's length; on neither, the generic one.
        d[key] = sum(sides) / len(sides) if sides else (
            GENERIC[key] if key != "foot" else math.hypot(GENERIC["foot_forward"], GENERIC["foot_down"]))
    # The foot marker's direction from the ankle is the ankle angle's: keep the generic split.
    foot_generic = math.hypot(GENERIC["foot_forward"], GENERIC["foot_down"])
    d["foot_forward"] = d["foot"] * GENERIC["foot_forward"] / foot_generic
    d["foot_down"] = d["foot"] * GENERIC["foot_down"] / foot_generic
    return d


def scale_factors(dims: dict[str, float]) -> dict[str, tuple[float, float, float]]:
    """Segment → (x, y, z) scale factors that take `GENERIC` to `dims` (`clip_dimensions`)."""
    g = GENERIC
    foot_generic = math.hypot(g["foot_forward"], g["foot_down"])
    f = {
        "pelvis": (1.0, dims["hip_drop"] / g["hip_drop"], dims["hip_width"] / g["hip_width"]),
        "torso": (1.0, (dims["spine_lower"] + dims["spine_upper"]) / (g["spine_lower"] + g["spine_upper"]),
                  dims["shoulder_width"] / g["shoulder_width"]),
        "head": (1.0, (dims["neck"] + dims["head"]) / (g["neck"] + g["head"]), 1.0),
    }
    for side in "rl":
        f[f"femur_{side}"] = (1.0, dims["thigh"] / g["thigh"], 1.0)
        f[f"tibia_{side}"] = (1.0, dims["shank"] / g["shank"], 1.0)
        s = dims.get("foot", math.hypot(dims["foot_forward"], dims["foot_down"])) / foot_generic
        f[f"foot_{side}"] = (s, s, 1.0)
        f[f"humerus_{side}"] = (1.0, dims["upper_arm"] / g["upper_arm"], 1.0)
        f[f"ulna_{side}"] = (1.0, dims["forearm"] / g["forearm"], 1.0)
        f[f"hand_{side}"] = (1.0, dims["hand"] / g["hand"], 1.0)
    return f


def scale_model(clip: Clip):
    """The model at `clip`'s joint-centre distances (`clip_dimensions`): the generic model's
    text (`model_xml`) with the measured lengths, loaded by OpenSim (an `opensim.Model`)."""
    return build_generic_model(clip_dimensions(clip))


def scale_model_opensim(clip: Clip, model=None):
    """The generic model (or `model`) scaled by OpenSim's `Model.scale` (a `ScaleSet` of
    `scale_factors`, the last step of `ScaleTool`). One torso segment has three factors, so
    SpineMid and the shoulders' height stay where the generic proportions put them; `scale_model`
    fits every distance. Returns the scaled `opensim.Model`."""
    osim = _opensim()
    model = load_model() if model is None else model.clone()
    factors = scale_factors(clip_dimensions(clip))
    scale_set = osim.ScaleSet()
    for segment, xyz in factors.items():
        s = osim.Scale()
        s.setName(segment)
        s.setSegmentName(segment)
        s.setScaleFactors(osim.Vec3(*xyz))
        s.setApply(True)
        scale_set.cloneAndAppend(s)
    state = model.initSystem()
    model.scale(state, scale_set, True)
    model.setName(f"{model.getName()}_scaled")
    model.finalizeConnections()
    return model


def model_distances(model, pairs: list[tuple[str, str]]) -> list[float]:
    """Distances (m) between model markers in the default pose."""
    state = model.initSystem()
    ms = model.getMarkerSet()

    def where(name):
        p = ms.get(name).getLocationInGround(state)
        return np.array([p.get(0), p.get(1), p.get(2)])

    return [float(np.linalg.norm(where(a) - where(b))) for a, b in pairs]


# ---- inverse kinematics --------------------------------------------------------------------


@dataclasses.dataclass
class IKResult:
    """What `inverse_kinematics` gives: `times` (s, `[F]`), `coordinates` (name → `[F]`; degrees
    for rotations, metres for the pelvis translations), `marker_rms` and `marker_max` (m, `[F]`:
    OpenSim's per-frame error over the markers it used), `warnings` (the lines OpenSim logged at
    level warning or above, and one line per model marker that the TRC file lacks or leaves
    empty in every frame: OpenSim skips those silently), `model` (the scaled model's file) and
    `marker_frames` (model marker → the number of frames where the file has it). `joint_angles`
    also sets `centre_disagreement`: knee and elbow coordinate → the frames where IK's flexion
    differs from the flexion at the input's joint centres (`centre_flexion`) by more than
    `DISAGREE_DEG` (20°): a mirror solution, or markers the rigid model cannot follow."""

    times: np.ndarray
    coordinates: dict[str, np.ndarray]
    marker_rms: np.ndarray
    marker_max: np.ndarray
    warnings: list[str]
    model: Path | None = None
    marker_frames: dict[str, int] = dataclasses.field(default_factory=dict)
    centre_disagreement: dict[str, int] = dataclasses.field(default_factory=dict)

    def angle(self, label: str) -> tuple[np.ndarray, np.ndarray]:
        """The (right, left) series of one of `ANGLES` (degrees)."""
        right, left = ANGLES[label]
        return self.coordinates[right], self.coordinates[left]


def _table_columns(table) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    times = np.array(list(table.getIndependentColumn()), dtype=np.float64)
    cols = {}
    for name in table.getColumnLabels():
        col = table.getDependentColumn(name)
        cols[str(name)] = np.array([col[i] for i in range(col.size())], dtype=np.float64)
    return times, cols


def inverse_kinematics(trc: str | os.PathLike, model, out_dir: str | os.PathLike | None = None,
                       *, accuracy: float = 1e-5, weights: dict[str, float] | None = None,
                       log_level: str = "Warn") -> IKResult:
    """Run OpenSim's `InverseKinematicsTool` with `model` (an `opensim.Model`, e.g.
    `scale_model(clip)`) on the markers of the TRC file `trc`; the tool's files (`ik.mot`,
    `ik_ik_marker_errors.sto`, the scaled model) go to `out_dir` (default: a temporary folder,
    removed). Every model marker is weighted 1 unless `weights` says otherwise. OpenSim logs at
    `log_level` while it runs (default `"Warn"`: its progress lines left out; the level is put
    back after)."""
    osim = _opensim()
    trc = Path(trc)
    if not trc.is_file():
        raise InputError("no such TRC file", path=trc)
    keep = out_dir is not None
    tmp = None if keep else tempfile.TemporaryDirectory(prefix="skeljax_ik_")
    folder = Path(out_dir if keep else tmp.name)
    folder.mkdir(parents=True, exist_ok=True)
    sink = osim.StringLogSink()
    osim.Logger.addSink(sink)
    level = osim.Logger.getLevelString()
    osim.Logger.setLevelString(log_level)
    try:
        model = model.clone()
        model_file = folder / "model_scaled.osim"
        model.printToXML(str(model_file))
        model = osim.Model(str(model_file))
        markers = osim.TimeSeriesTableVec3(str(trc))
        times = list(markers.getIndependentColumn())
        labels = [str(n) for n in markers.getColumnLabels()]
        marker_frames, absent = {}, []
        for i in range(model.getMarkerSet().getSize()):
            name = model.getMarkerSet().get(i).getName()
            if name not in labels:
                marker_frames[name] = 0
                absent.append(f"[skeljax warning] model marker {name} is not in {trc.name}: IK leaves it out")
                continue
            col = markers.getDependentColumn(name)
            marker_frames[name] = int(sum(np.isfinite(col[k][0]) for k in range(col.size())))
            if marker_frames[name] == 0:
                absent.append(f"[skeljax warning] model marker {name} is empty in every frame of {trc.name}")
        ik = osim.InverseKinematicsTool()
        ik.setName("ik")
        ik.setModel(model)
        ik.setMarkerDataFileName(str(trc))
        ik.setStartTime(times[0])
        ik.setEndTime(times[-1])
        ik.set_accuracy(accuracy)
        ik.set_report_errors(True)
        ik.setResultsDir(str(folder))
        ik.setOutputMotionFileName(str(folder / "ik.mot"))
        tasks = ik.getIKTaskSet()
        ms = model.getMarkerSet()
        for i in range(ms.getSize()):
            name = ms.get(i).getName()
            task = osim.IKMarkerTask()
            task.setName(name)
            task.setWeight(float((weights or {}).get(name, 1.0)))
            task.setApply(True)
            tasks.cloneAndAppend(task)
        if not ik.run():
            raise InputError("OpenSim inverse kinematics failed: " + sink.getString().strip()[-300:], path=trc)
        motion = osim.TimeSeriesTable(str(folder / "ik.mot"))
        t, coords = _table_columns(motion)
        errors = osim.TimeSeriesTable(str(folder / "ik_ik_marker_errors.sto"))
        _, err = _table_columns(errors)
        log = sink.getString()
    finally:
        osim.Logger.setLevelString(level)
        osim.Logger.removeSink(sink)
        if tmp is not None:
            tmp.cleanup()
    warnings = [ln for ln in log.splitlines() if "[warning]" in ln.lower() or "[error]" in ln.lower()
                or "[critical]" in ln.lower()]
    return IKResult(times=t, coordinates=coords, marker_rms=err["marker_error_RMS"],
                    marker_max=err["marker_error_max"], warnings=absent + warnings,
                    model=(folder / "model_scaled.osim") if keep else None, marker_frames=marker_frames)


# Kinect v1 joint → model marker (`model_clip`): v1 has no Neck (that marker stays empty) and its
# ShoulderCenter is the base of the neck, where v2 puts SpineShoulder.
KINECT_V1 = {"HipCenter": "SpineBase", "Spine": "SpineMid", "ShoulderCenter": "SpineShoulder"}


def model_clip(clip: Clip) -> Clip:
    """`clip` reduced to the model's markers (`MARKERS`, topology `kinect_v2_21`): `kinect_v2`
    loses its hand tips and thumbs; `kinect_v1` is renamed by `KINECT_V1` (HipCenter →
    SpineBase, Spine → SpineMid, ShoulderCenter → SpineShoulder, the other 17 joints have the
    same names) and its Neck marker is left empty (NaN: OpenSim leaves it out of every frame)."""
    from ._topology import get_topology

    names = [KINECT_V1.get(n, n) for n in clip.topology.joints]
    missing = [m for m in MARKERS if m not in names and m != "Neck"]
    if missing or ("Neck" not in names and clip.topology.name != "kinect_v1"):
        missing = missing or ["Neck"]
        raise InputError(f"topology {clip.topology.name!r} lacks the joints {missing} the OpenSim model needs "
                         "(it is made for kinect_v2, kinect_v2_21 and kinect_v1)", path=clip.source)
    if list(clip.topology.joints) == list(MARKERS):
        return clip
    pos = np.asarray(clip.positions, dtype=np.float64)
    states = np.asarray(clip.states)
    out_pos = np.full((pos.shape[0], len(MARKERS), 3), np.nan)
    out_states = np.zeros((pos.shape[0], len(MARKERS)), dtype=states.dtype)
    for j, m in enumerate(MARKERS):
        if m in names:
            out_pos[:, j], out_states[:, j] = pos[:, names.index(m)], states[:, names.index(m)]
    return clip.replace(positions=out_pos, states=out_states, topology=get_topology("kinect_v2_21"),
                        confidence=None, reliable=None, swapped=None, bone_lengths=None)


def joint_angles(clip: Clip, out_dir: str | os.PathLike | None = None, *, units: str = "mm",
                 name: str = "markers") -> IKResult:
    """Scale the model to `clip` (`scale_model`), write it as TRC (`skeljax._io.trc`, OpenSim
    axes, `units`) and run `inverse_kinematics`; the files go to `out_dir` (default: a
    temporary folder, removed). One body: `clip` is one `Clip`."""
    from ._io.trc import write_trc

    _opensim()
    clip = model_clip(clip)
    keep = out_dir is not None
    tmp = None if keep else tempfile.TemporaryDirectory(prefix="skeljax_ik_")
    folder = Path(out_dir if keep else tmp.name)
    folder.mkdir(parents=True, exist_ok=True)
    try:
        trc = write_trc(folder / f"{name}.trc", clip, units=units)[0]
        model = scale_model(clip)
        result = inverse_kinematics(trc, model, folder if keep else None)
    finally:
        if tmp is not None:
            tmp.cleanup()
    # IK's knee and elbow flexion would equal the flexion at the joint centres (the hinge's plane
    # turns freely with the 3-DOF hip and shoulder) if the model could follow every marker; it
    # differs where IK settled in a mirror solution or where it cannot (the rigid torso carries
    # the shoulders; a raw skeleton's bones change length).
    pos = np.asarray(clip.positions, dtype=np.float64)
    for coord, (a, b, c) in CENTRE_FLEXION.items():
        centre = centre_flexion(pos, *(MARKERS.index(j) for j in (a, b, c)))
        ik = result.coordinates.get(coord)
        if ik is not None and len(ik) == len(centre):
            with np.errstate(invalid="ignore"):
                result.centre_disagreement[coord] = int((np.abs(ik - centre) > DISAGREE_DEG).sum())
    return result


# Knee and elbow flexion at the joint centres: coordinate → (proximal, joint, distal) marker.
CENTRE_FLEXION = {"knee_angle_r": ("HipRight", "KneeRight", "AnkleRight"),
                  "knee_angle_l": ("HipLeft", "KneeLeft", "AnkleLeft"),
                  "elbow_flex_r": ("ShoulderRight", "ElbowRight", "WristRight"),
                  "elbow_flex_l": ("ShoulderLeft", "ElbowLeft", "WristLeft")}
DISAGREE_DEG = 20.0


def centre_flexion(positions: np.ndarray, a: int, b: int, c: int) -> np.ndarray:
    """Flexion (degrees) at joint `b` of `positions` `[F, J, 3]`: 180° − ∠(a, b, c); NaN where a
    joint is missing."""
    u, v = positions[:, a] - positions[:, b], positions[:, c] - positions[:, b]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (u * v).sum(-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def second_difference_rms(series: np.ndarray) -> float:
    """RMS of the second difference of a series (its jitter; NaN frames dropped)."""
    d2 = np.diff(np.asarray(series, dtype=np.float64), n=2)
    d2 = d2[np.isfinite(d2)]
    return float(np.sqrt(np.mean(d2**2))) if d2.size else float("nan")


__all__ = ["ANGLES", "CENTRE_FLEXION", "GENERIC", "IKResult", "KINECT_V1", "MARKERS", "DISAGREE_DEG", "MARKERS_FILE", "MODEL_FILE", "build_generic_model",
           "centre_flexion", "clip_dimensions", "inverse_kinematics", "joint_angles", "load_model", "model_clip",
           "model_distances", "scale_factors", "scale_model", "second_difference_rms", "write_generic_model"]
