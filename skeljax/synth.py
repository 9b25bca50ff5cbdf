"""Synthetic data: a built-in human motion, a virtual Kinect placement, and a Kinect-like
corruption model.

The refinement is evaluated by corrupting clean motion (constant bone lengths by construction)
with the kinds of error a depth-camera skeleton tracker makes, refining, and comparing with the
clean motion:

- `demo_motion`: a procedural 21-joint human motion (marching in place while turning, arm swing,
  a wave and punches towards the camera), built by forward kinematics on a fixed adult skeleton.
  No external data, no licence question.
- `place_in_camera`: puts a world-frame clip (y up, metres; e.g. `skeljax.read("x.bvh")[0]`) in
  front of a virtual Kinect, in the camera's coordinates; `heading` is a placed clip's facing
  direction per frame (0 facing the camera).
- `NoiseModel` / `corrupt`: seeded, documented corruption (depth-dependent coloured jitter, bone
  "breathing" along the optical axis, tracked outlier bursts, occlusion episodes with inferred and
  not-tracked joints, left/right limb swaps, misplaced and rotated limbs, a person turned away
  read mirrored), with masks saying which mechanism hit which joint; presets `SEVERITIES`, `FAILURES` and `KINECT_V1_REAL` (fitted to real
  Kinect v1 residuals against marker joint centres).
- `kinect_like_demo`: both together.

Everything here is numpy; randomness comes from `numpy.random.Generator`s seeded by `seed`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._clip import INFERRED, NOT_TRACKED, TRACKED, Clip
from ._topology import Topology, _role, get_topology

__all__ = [
    "FAILURES",
    "FAILURE_KINDS",
    "KINECT_V1_REAL",
    "SEVERITIES",
    "SWAP_KINDS",
    "Corrupted",
    "NoiseModel",
    "corrupt",
    "demo_motion",
    "heading",
    "kinect_like_demo",
    "noise_model",
    "place_in_camera",
    "resample",
    "run_lengths",
]


# ---------------------------------------------------------------------------------------
# Rotations (batched over frames)
# ---------------------------------------------------------------------------------------

def _rot(axis: int, angle) -> np.ndarray:
    """Rotation matrices `[frames, 3, 3]` about coordinate `axis` by `angle` radians (right hand)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    r = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r[..., axis, axis] = 1.0
    r[..., i, i] = c
    r[..., j, j] = c
    r[..., i, j] = -s
    r[..., j, i] = s
    return r


def _rx(a):
    return _rot(0, a)


def _ry(a):
    return _rot(1, a)


def _rz(a):
    return _rot(2, a)


def _apply(r: np.ndarray, v) -> np.ndarray:
    return np.einsum("fij,j->fi", r, np.asarray(v, dtype=np.float64))


# ---------------------------------------------------------------------------------------
# The built-in motion
# ---------------------------------------------------------------------------------------

# Rest skeleton of `demo_motion`, metres, in the segment frames of a person standing with the
# arms down, facing +z, left = +x, y up (Kinect v2 proportions of an adult about 1.73 m tall:
# NTU RGB+D medians, with the Kinect's short thighs lengthened to anatomical ones).
DEMO_BONES: dict[str, tuple[float, float, float]] = {
    "SpineMid": (0.0, 0.27, -0.01),
    "SpineShoulder": (0.0, 0.21, -0.01),
    "Neck": (0.0, 0.07, 0.01),
    "Head": (0.0, 0.115, 0.02),
    "ShoulderLeft": (0.16, -0.02, -0.01),
    "ElbowLeft": (0.0, -0.28, 0.0),
    "WristLeft": (0.0, -0.255, 0.0),
    "HandLeft": (0.0, -0.075, 0.0),
    "HipLeft": (0.085, -0.06, 0.0),
    "KneeLeft": (0.0, -0.42, 0.0),
    "AnkleLeft": (0.0, -0.41, 0.0),
    "FootLeft": (0.0, -0.045, 0.11),
}
_ANKLE_HEIGHT = 0.075  # m, ankle joint above the floor when standing


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """Minimum-jerk ramp from 0 (x ≤ 0) to 1 (x ≥ 1), C2-continuous."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def _window(t: np.ndarray, start: float, stop: float, ramp: float) -> np.ndarray:
    """1 inside `[start, stop]`, 0 outside `[start - ramp, stop + ramp]`, smooth ramps."""
    return _smoothstep((t - start + ramp) / ramp) * _smoothstep((stop + ramp - t) / ramp)


def demo_motion(seconds: float | int = 10.0, fps: float | int = 30.0, seed: int = 0) -> Clip:
    """A built-in human motion on `kinect_v2_21`, in world coordinates.

    Marching in place (step cycle ≈ 1.1 s, knees up to ≈ 60°) while slowly turning (±55° about the
    vertical, period ≈ 9 s), with contralateral arm swing; every 10 s a right-hand wave above the
    shoulder (≈ 2 Hz) and two left-hand punches to the front, turned (mostly) towards +z (the
    camera, after `place_in_camera`). Built by forward kinematics on `DEMO_BONES`, so every bone length is
    constant (to rounding); hands peak at ≈ 4–5 m/s in the punches, ≈ 3–4 m/s in the wave.
    The seed varies timing, amplitudes and phases.

    **Arguments:**

    - `seconds`: duration in seconds.
    - `fps`: frame rate in Hz.
    - `seed`: random variation of the motion.

    **Returns:** a `Clip` in metres, +y up, floor at y = 0, the person near the origin facing +z
    on average (their left is +x), all states tracked.
    """
    if not (seconds > 0 and fps > 0):
        raise ValueError(f"seconds and fps must be positive, got {seconds}, {fps}")
    rng = np.random.default_rng(seed)
    n = max(int(round(seconds * fps)), 1)
    t = np.arange(n) / fps
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    deg = np.deg2rad

    # -- gait (marching in place) --------------------------------------------------------
    f_gait = u(0.82, 0.98)  # full left+right step cycles per second
    phase = 2 * np.pi * f_gait * t + u(0, 2 * np.pi)
    amp = 0.75 + 0.25 * np.sin(2 * np.pi * t / u(11, 15) + u(0, 2 * np.pi))  # 0.5 .. 1
    lift_l = np.maximum(np.sin(phase), 0.0) ** 2 * amp
    lift_r = np.maximum(-np.sin(phase), 0.0) ** 2 * amp
    hip_flex = {+1: deg(u(32, 40)) * lift_l, -1: deg(u(32, 40)) * lift_r}
    knee_flex = {s: 1.9 * hip_flex[s] for s in (+1, -1)}
    ankle_flex = {s: 0.45 * hip_flex[s] for s in (+1, -1)}
    sway = 0.025 * (lift_r - lift_l)  # pelvis shifts over the stance foot (+x = left)
    yaw_raw = deg(u(45, 60)) * np.sin(2 * np.pi * t / u(8, 10) + u(0, 2 * np.pi))
    drift = np.stack([0.05 * np.sin(2 * np.pi * t / 17 + u(0, 6)), np.zeros(n),
                      0.10 * np.sin(2 * np.pi * t / 13 + u(0, 6))], axis=-1)

    # -- arms: swing, then gestures blended in by smooth windows ---------------------------
    swing = np.sin(phase) * amp
    arm = {
        s: dict(
            abd=np.full(n, deg(10.0)),
            flex=-s * deg(u(18, 26)) * swing,
            twist=np.zeros(n),
            elbow=deg(25.0) + deg(12.0) * (1 - s * swing) / 2,
            wrist=np.full(n, deg(5.0)),
        )
        for s in (+1, -1)
    }
    wave = np.zeros(n)
    punch_w = np.zeros(n)
    punch_u = np.zeros(n)
    for block in range(int(math.ceil(seconds / 10.0)) + 1):
        t0 = 10.0 * block
        ws, we = t0 + u(2.8, 3.4), t0 + u(5.6, 6.2)
        wave = np.maximum(wave, _window(t, ws, we, 0.8))
        ps = t0 + u(6.8, 7.2)
        punch_w = np.maximum(punch_w, _window(t, ps, ps + 1.6, 0.4))
        for k in range(2):  # two punches: 0.32 s extension, 0.15 s hold, 0.35 s return
            p0 = ps + 0.1 + 0.8 * k
            punch_u += _smoothstep((t - p0) / 0.32) * (1 - _smoothstep((t - p0 - 0.47) / 0.35))
    wave_osc = np.sin(2 * np.pi * u(1.8, 2.2) * t)
    gesture = {
        -1: (wave, dict(abd=np.full(n, deg(95.0)), flex=np.full(n, deg(10.0)), twist=np.full(n, deg(90.0)),
                        elbow=deg(85.0) + deg(25.0) * wave_osc, wrist=deg(10.0) * wave_osc)),
        +1: (punch_w, dict(abd=np.full(n, deg(5.0)), flex=deg(45.0) + deg(45.0) * punch_u,
                           twist=np.zeros(n), elbow=deg(115.0) - deg(110.0) * punch_u,
                           wrist=np.zeros(n))),
    }
    for s, (w, target) in gesture.items():
        for key in arm[s]:
            arm[s][key] = (1 - w) * arm[s][key] + w * target[key]
    yaw = yaw_raw * (1 - 0.8 * punch_w)  # turn (mostly) towards the front to punch

    # -- forward kinematics ----------------------------------------------------------------
    joints = get_topology("kinect_v2_21")
    pos = {}
    r_pelvis = _ry(yaw) @ _rx(deg(2.0) * np.sin(2 * phase))
    twist = deg(6.0) * swing
    r_lumbar = r_pelvis @ _rx(-deg(3.0) - deg(2.0) * np.sin(2 * phase)) @ _ry(twist / 2)
    r_chest = r_lumbar @ _ry(twist / 2) @ _rx(-deg(4.0) * punch_w * punch_u)
    head_yaw = -0.4 * yaw - twist
    r_neck = r_chest @ _ry(head_yaw / 2) @ _rx(-deg(5.0))
    r_head = r_neck @ _ry(head_yaw / 2) @ _rx(deg(4.0) * np.sin(2 * np.pi * t / 3.1))
    leg_len = float(np.linalg.norm(DEMO_BONES["KneeLeft"]) + np.linalg.norm(DEMO_BONES["AnkleLeft"]))
    root_height = _ANKLE_HEIGHT - DEMO_BONES["HipLeft"][1] + leg_len
    root = drift + np.stack([np.zeros(n), np.full(n, root_height), np.zeros(n)], axis=-1)
    root += _apply(_ry(yaw), (1.0, 0.0, 0.0)) * sway[:, None]
    pos["SpineBase"] = root
    pos["SpineMid"] = root + _apply(r_lumbar, DEMO_BONES["SpineMid"])
    pos["SpineShoulder"] = pos["SpineMid"] + _apply(r_chest, DEMO_BONES["SpineShoulder"])
    pos["Neck"] = pos["SpineShoulder"] + _apply(r_neck, DEMO_BONES["Neck"])
    pos["Head"] = pos["Neck"] + _apply(r_head, DEMO_BONES["Head"])
    # Hip adduction that keeps the ankles under the hips while the pelvis sways.
    adduct = np.arcsin(np.clip(sway / leg_len, -1, 1))
    for s, side in ((+1, "Left"), (-1, "Right")):
        def bone(name):
            x, y, z = DEMO_BONES[name + "Left"]
            return (s * x, y, z)
        a = arm[s]
        r_upper = r_chest @ _rz(s * a["abd"]) @ _rx(-a["flex"]) @ _ry(s * a["twist"])
        r_fore = r_upper @ _rx(-a["elbow"])
        r_hand = r_fore @ _rx(-a["wrist"])
        pos["Shoulder" + side] = pos["SpineShoulder"] + _apply(r_chest, bone("Shoulder"))
        pos["Elbow" + side] = pos["Shoulder" + side] + _apply(r_upper, bone("Elbow"))
        pos["Wrist" + side] = pos["Elbow" + side] + _apply(r_fore, bone("Wrist"))
        pos["Hand" + side] = pos["Wrist" + side] + _apply(r_hand, bone("Hand"))
        r_thigh = r_pelvis @ _rz(-adduct) @ _rx(-hip_flex[s])
        r_shin = r_thigh @ _rx(knee_flex[s])
        r_foot = r_shin @ _rx(-knee_flex[s] + hip_flex[s] + ankle_flex[s])
        pos["Hip" + side] = root + _apply(r_pelvis, bone("Hip"))
        pos["Knee" + side] = pos["Hip" + side] + _apply(r_thigh, bone("Knee"))
        pos["Ankle" + side] = pos["Knee" + side] + _apply(r_shin, bone("Ankle"))
        pos["Foot" + side] = pos["Ankle" + side] + _apply(r_foot, bone("Foot"))
    positions = np.stack([pos[name] for name in joints.joints], axis=1)
    return Clip(positions=positions, topology=joints, fps=float(fps),
                source=f"skeljax.synth.demo_motion(seed={seed})")


# ---------------------------------------------------------------------------------------
# Virtual camera
# ---------------------------------------------------------------------------------------

def _lateral_axis(clip: Clip) -> np.ndarray | None:
    """Per-frame left-minus-right vector from hips and shoulders, or None without those joints."""
    idx = clip.topology.index
    pairs = [(a, b) for a, b in (("HipLeft", "HipRight"), ("ShoulderLeft", "ShoulderRight")) if a in idx and b in idx]
    if not pairs:
        pairs = [(a, b) for a, b in clip.topology.symmetric if _role(a) in ("hip", "shoulder")]
    if not pairs:
        return None
    return sum(clip.positions[:, idx[a]] - clip.positions[:, idx[b]] for a, b in pairs)


def _face_direction(clip: Clip) -> np.ndarray | None:
    """Per-frame facing direction `(left − right) × y` of a y-up clip (horizontal, not unit), or
    None without hips or shoulders."""
    lat = _lateral_axis(clip)
    return None if lat is None else np.cross(lat, np.array([0.0, 1.0, 0.0]))


def facing_angle(clip: Clip) -> float:
    """Mean horizontal facing direction of a y-up clip, radians: `atan2(x, z)` of
    `(left − right) × up`, averaged as unit vectors over frames (0 = facing +z)."""
    face = _face_direction(clip)
    if face is None:
        return 0.0
    norm = np.linalg.norm(face, axis=-1, keepdims=True)
    ok = np.isfinite(norm[:, 0]) & (norm[:, 0] > 1e-9)
    if not ok.any():
        return 0.0
    mean = np.mean(face[ok] / norm[ok], axis=0)
    return float(np.arctan2(mean[0], mean[2]))


def heading(clip: Clip) -> np.ndarray:
    """Per-frame heading of a clip in camera coordinates (y up, +z the optical axis; as from
    `place_in_camera`), radians in (−π, π]: the horizontal facing direction `(left − right) × y`
    measured from −z (0 = facing the camera; ±π = the back to it). NaN without hips or shoulders."""
    face = _face_direction(clip)
    return np.full(clip.n_frames, np.nan) if face is None else np.arctan2(face[:, 0], -face[:, 2])


def place_in_camera(
    clip: Clip,
    distance: float | int = 2.5,
    height: float | int = 0.9,
    yaw: float | int = 0.0,
    *,
    face_camera: bool = True,
    lateral: float | int = 0.0,
    tilt: float | int = 0.0,
    floor: float | int | None = None,
) -> Clip:
    """Put a world-frame clip in front of a virtual Kinect, in the camera's coordinates.

    The camera stands `height` above the floor looking horizontally (pitched down by `tilt`).
    Camera coordinates are Kinect v2's: origin at the sensor, +z along the optical axis, +y up,
    +x to the sensor's left (right-handed), so a person facing the camera has their left side at
    smaller x. The clip is rotated about the vertical so that the person faces the camera on
    average (when `face_camera`), then turned by `yaw`, and translated so that the mean
    horizontal position of its root joint is at `x = lateral`, `z = distance`.

    **Arguments:**

    - `clip`: positions in metres, +y up (e.g. `demo_motion()` or a BVH clip).
    - `distance`: depth of the person's mean root position, metres (Kinect v2 range 0.5–4.5 m).
    - `height`: camera height above the floor, metres.
    - `yaw`: extra turn of the person about the vertical, degrees, counter-clockwise seen from
      above (90 shows the camera the person's right side).
    - `face_camera`: rotate the mean facing direction (`facing_angle`) towards the camera first.
    - `lateral`: x offset of the person's mean root position, metres.
    - `tilt`: camera pitch, degrees, positive looking down.
    - `floor`: floor height in the clip's frame; default the 1st percentile over frames of the
      lowest joint (so the feet's joints stand on it).

    **Returns:** the clip with positions in camera coordinates (states and the rest unchanged).
    """
    x = clip.positions
    if floor is None:
        lowest = np.nanmin(x[..., 1], axis=1) if x.shape[0] else np.zeros(1)
        floor = float(np.nanpercentile(lowest, 1.0)) if np.isfinite(lowest).any() else 0.0
    root = clip.topology.parents.index(-1)
    centre = np.nanmean(x[:, root], axis=0) if x.shape[0] else np.zeros(3)
    psi = facing_angle(clip) if face_camera else 0.0
    alpha = np.pi - psi + np.deg2rad(float(yaw))
    r = _ry(np.array(alpha))
    shifted = x - np.array([centre[0], float(floor), centre[2]])
    world = shifted @ r.T + np.array([float(lateral), -float(height), float(distance)])
    # Camera pitched down by tilt: camera = R_x(tilt)ᵀ · world (R_x(tilt) maps +z to (0, −sin, cos)).
    cam = world @ _rx(np.array(np.deg2rad(float(tilt))))
    return clip.replace(positions=cam, source=clip.source)


def resample(clip: Clip, fps: float | int) -> Clip:
    """The clip at another frame rate: every k-th frame when `clip.fps / fps` is an integer k,
    else linear interpolation between the neighbouring frames (a joint is NaN, state 0, where
    either neighbour is; states are the smaller of the two). Per-frame extras are dropped."""
    fps = float(fps)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    ratio = clip.fps / fps
    if abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1:
        k = int(round(ratio))
        return clip.replace(positions=clip.positions[::k], states=clip.states[::k], fps=fps,
                            timestamps=None, confidence=None, reliable=None)
    n = clip.n_frames
    duration = (n - 1) / clip.fps if n else 0.0
    m = int(math.floor(duration * fps + 1e-9)) + 1 if n else 0
    src = np.arange(m) / fps * clip.fps
    i0 = np.clip(np.floor(src).astype(int), 0, max(n - 2, 0))
    i1 = np.minimum(i0 + 1, n - 1)
    w = (src - i0)[:, None, None]
    pos = (1 - w) * clip.positions[i0] + w * clip.positions[i1]
    states = np.minimum(clip.states[i0], clip.states[i1])
    return clip.replace(positions=pos, states=states, fps=fps, timestamps=None, confidence=None, reliable=None)


# ---------------------------------------------------------------------------------------
# Corruption model
# ---------------------------------------------------------------------------------------

ROLE_FACTORS: tuple[tuple[str, float], ...] = (
    ("torso", 1.0), ("head", 1.0), ("shoulder", 1.5), ("hip", 1.5), ("elbow", 2.5), ("knee", 2.0),
    ("wrist", 3.5), ("ankle", 3.0), ("hand", 4.5), ("foot", 4.0),
)


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """A Kinect-like corruption model (all lengths in metres, times in seconds, rates per second).

    **Jitter** (every joint, every frame): a displacement whose standard deviation along the optical
    axis is `jitter_sigma · (z / 1 m)² · factor(role)` at depth `z` (the joint's clean depth, at
    least 0.5 m); across it `jitter_lateral` times that along x and `jitter_vertical` times that along
    y (`None`: `jitter_lateral`, the same for both). Temporally coloured: the fraction
    `1 − jitter_white` of its variance is an AR(1) process with correlation time `jitter_tau`
    (lag-one correlation `exp(−1 / (fps · jitter_tau))`), the rest white. Spatially correlated along
    the skeleton when `jitter_parent_corr` = b > 0: each joint's unit-variance process is
    `√(1 − b²) · own + b · parent's` (parents first), so adjacent joints' jitter correlates by b
    and a bone's length varies less than two independent ends would make it (Kinect v1 fits a
    skeleton: its residuals at the two ends of a bone correlate by ≈ 0.3, `KINECT_V1_REAL`). With
    `jitter_length_factor` = κ < 1 the jitter mostly turns bones instead of stretching them: for
    each bone (parents first) the component along the clean bone of the child's jitter relative
    to its parent's is scaled by κ (the Kinect v1's bone lengths vary by ≈ 20–30 mm while its joints
    wander by ≈ 35 mm rms; `Corrupted.jitter` holds the result).

    **Breathing** (every non-root joint): the distal joint of each bone moves along the bone by
    `L · |cos θ| · (breathing_mean + breathing_sigma · s(t))`, where `L` is the bone's length, θ
    the angle between the bone and the optical axis (paper eq. 2: bones along the axis are the
    badly measured ones) and `s(t)` a unit-variance AR(1) process with correlation time
    `breathing_tau`, one per bone. Negative `breathing_mean` shortens such bones on average.

    **Outliers**: per joint, bursts arrive at `outlier_rate` per second; a burst lasts a uniform
    integer number of frames in `outlier_frames` and adds one displacement in a uniformly random
    direction with a length uniform in `outlier_magnitude`. The joint stays *tracked* (state 2).

    **Limb swaps**: at `swap_rate` per second, the left and right arms (elbow, wrist, hand) or
    legs (knee, ankle, foot), equally likely, exchange positions for a uniform integer number of
    frames in `swap_frames`; states stay tracked. These break the upper arm's or thigh's length.

    **Whole-limb swaps** (bone lengths kept): at `limb_swap_rate` per second, the whole left and
    right arms (from the shoulders or clavicles down) or legs (from the hips down), equally likely,
    exchange positions for a uniform integer number of frames in `limb_swap_frames`.

    **Whole-body flips** (a person turning, the paper's Fig. 19): at `body_swap_rate` per second,
    every symmetric pair (shoulders, arms, hips, legs, …) exchanges positions for a uniform integer
    number of frames in `body_swap_frames`. States stay tracked. Overlapping swaps compose (a joint
    swapped twice is back in place); `Corrupted.swap_kind` says which kind hit a joint-frame.

    **Turned away** (`turned_away_heading`, degrees; None: off): a tracker that assumes its subject
    faces it reads a person turned round mirrored. Every frame whose clean heading (`heading`: the
    horizontal facing direction's angle from facing the camera) is beyond ±`turned_away_heading`
    has every symmetric pair exchanged (swap kind "turned"), for as long as the person stays
    turned; no random draw, so motion that does not turn is unaffected (the Kinect v1 of the
    lifting pairs reads a heading θ beyond about ±100° as θ − 180°, `benchmarks/real_gt.py`).

    **Occlusions**: episodes arrive at `occlusion_rate` per second and last a uniform time in
    `occlusion_seconds`; each hides one limb chain (an elbow or a knee and the joints below it),
    which becomes *inferred* (state 1) and either freezes at its position at the episode's start
    (plus jitter) or drifts from the truth by a Brownian offset of `inferred_drift` m/√s per
    axis, equally likely. With probability `untracked_prob` the chain's two distal joints are
    *not tracked* (state 0) in the middle half of the episode: their position is garbage (frozen,
    plus a fixed offset in a random direction with a length uniform in `untracked_error`), or NaN
    with probability `nan_prob`.

    **Misplaced limbs** (tracking failures reported *tracked*, state 2; each event lasts a
    log-uniform integer number of frames in `failure_frames`, so short and long stretches are
    equally common per octave; `Corrupted.failure_kind` says which kind hit a joint-frame, with
    the codes of `FAILURE_KINDS`):

    - *collapse* (`collapse_rate` per second): one arm's wrist and the joints below it snap onto
      the other hand — each takes its mirror partner's (noisy) position plus one fixed offset in a
      random direction with a length uniform in `collapse_offset` (the two hands reported together);
    - *snap* (`snap_rate`): one arm's wrist chain drops onto the body — translated rigidly so
      that the wrist lies at the same-side hip plus a fixed offset of length uniform in
      `snap_offset` (a hand hidden behind the torso reported at hip height);
    - *mirror* (`mirror_rate`): one limb chain (an elbow or a knee and the joints below it, as
      for occlusions) placed at its mirror image across the body's sagittal plane (through the
      midpoint of the limb group's top pair, normal to the left-minus-right direction of that
      pair), while the other limb stays;
    - *rotate* (`rotate_arm_rate` per second for the arms, `rotate_leg_rate` for the legs; each
      event lasts a log-uniform integer number of frames in `rotate_arm_frames` or
      `rotate_leg_frames`): one limb (side equally likely) turned about its top joint (shoulder
      or hip; for Azure Kinect the clavicle) or its middle joint (elbow or knee), equally likely,
      by an angle uniform in `rotate_angle` degrees, every joint below the pivot rigidly (bone
      lengths kept), in every frame towards `cos β · outward + sin β · towards the camera`
      (outward: from the partner's top joint to the limb's; β uniform in 0–90° per event), so
      the limb swings out or forwards and never onto the other limb (the Kinect v1 failure that
      dominates the real lifting recordings, legs swung out or folded up while a box hides
      them; `KINECT_V1_REAL`).

    Order: breathing and jitter, then swaps, then outliers, then misplaced limbs (collapse, snap,
    mirror, then rotate); occlusions replace the result of all of these on the joint-frames they
    hit (those are then only in the occlusion masks).
    """

    jitter_sigma: float = 0.0006
    jitter_lateral: float = 0.35
    jitter_tau: float = 0.1
    jitter_white: float = 0.3
    jitter_role_factor: tuple[tuple[str, float], ...] = ROLE_FACTORS
    breathing_sigma: float = 0.08
    breathing_mean: float = -0.04
    breathing_tau: float = 0.6
    outlier_rate: float = 0.02
    outlier_frames: tuple[int, int] = (1, 4)
    outlier_magnitude: tuple[float, float] = (0.10, 0.40)
    swap_rate: float = 0.02
    swap_frames: tuple[int, int] = (2, 8)
    limb_swap_rate: float = 0.0
    limb_swap_frames: tuple[int, int] = (3, 10)
    body_swap_rate: float = 0.0
    body_swap_frames: tuple[int, int] = (10, 40)
    occlusion_rate: float = 0.15
    occlusion_seconds: tuple[float, float] = (0.3, 2.0)
    inferred_drift: float = 0.10
    untracked_prob: float = 0.4
    untracked_error: tuple[float, float] = (0.2, 0.6)
    nan_prob: float = 0.0
    collapse_rate: float = 0.0
    snap_rate: float = 0.0
    mirror_rate: float = 0.0
    failure_frames: tuple[int, int] = (1, 60)
    collapse_offset: tuple[float, float] = (0.02, 0.08)
    snap_offset: tuple[float, float] = (0.02, 0.10)
    jitter_vertical: float | None = None
    jitter_parent_corr: float = 0.0
    jitter_length_factor: float = 1.0
    rotate_arm_rate: float = 0.0
    rotate_leg_rate: float = 0.0
    rotate_angle: tuple[float, float] = (10.0, 80.0)
    rotate_arm_frames: tuple[int, int] = (1, 60)
    rotate_leg_frames: tuple[int, int] = (1, 60)
    turned_away_heading: float | None = None

    def __post_init__(self):
        if self.turned_away_heading is not None and not 0 < self.turned_away_heading <= 180:
            raise ValueError(f"NoiseModel.turned_away_heading must be in (0, 180] degrees or None, got {self.turned_away_heading}")
        if self.jitter_vertical is not None and not self.jitter_vertical >= 0:
            raise ValueError(f"NoiseModel.jitter_vertical must be ≥ 0 or None, got {self.jitter_vertical}")
        for name in ("jitter_sigma", "jitter_lateral", "breathing_sigma", "outlier_rate", "swap_rate",
                     "limb_swap_rate", "body_swap_rate", "occlusion_rate", "inferred_drift",
                     "collapse_rate", "snap_rate", "mirror_rate", "rotate_arm_rate", "rotate_leg_rate"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"NoiseModel.{name} must be ≥ 0, got {getattr(self, name)}")
        for name in ("jitter_tau", "breathing_tau"):
            if not getattr(self, name) > 0:
                raise ValueError(f"NoiseModel.{name} must be > 0, got {getattr(self, name)}")
        for name in ("jitter_white", "untracked_prob", "nan_prob", "jitter_parent_corr", "jitter_length_factor"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"NoiseModel.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("outlier_frames", "swap_frames", "limb_swap_frames", "body_swap_frames", "outlier_magnitude", "occlusion_seconds", "untracked_error",
                     "failure_frames", "collapse_offset", "snap_offset", "rotate_angle", "rotate_arm_frames",
                     "rotate_leg_frames"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"NoiseModel.{name} must be (low, high) with 0 < low ≤ high, got {(lo, hi)}")

    def role_factor(self, role: str) -> float:
        return dict(self.jitter_role_factor).get(role, 1.0)


# Calibrated on `demo_motion` placed at 3 m against the five NTU RGB+D Kinect v2 clips in
# ../shared/data (torso joints there jitter by 0.3–6 mm, hands by 5–25 mm after removing a 7-frame
# moving average; median bone-length CV per clip 1.6–7.5 %). Measured on 60 s of `demo_motion`
# at 3 m: median bone-length CV over tracked, uncorrupted frames ≈ 3 % (mild), 6 % (moderate),
# 10 % (severe); inferred joint-frames ≈ 1 %, 2 %, 7 %.
SEVERITIES: dict[str, NoiseModel] = {
    # σ_z at 2.5 m: 1.9 mm torso, 8.4 mm hands. Rare outliers and occlusions, no swaps.
    "mild": NoiseModel(
        jitter_sigma=0.0003, breathing_sigma=0.04, breathing_mean=-0.02, outlier_rate=0.005,
        swap_rate=0.0, occlusion_rate=0.05, inferred_drift=0.05, untracked_prob=0.2,
    ),
    # σ_z at 2.5 m: 3.8 mm torso, 1.7 cm hands.
    "moderate": NoiseModel(),
    # σ_z at 2.5 m: 6.9 mm torso, 3.1 cm hands; frequent outliers, swaps, long occlusions, NaNs.
    "severe": NoiseModel(
        jitter_sigma=0.0011, breathing_sigma=0.14, breathing_mean=-0.07, outlier_rate=0.05,
        swap_rate=0.06, occlusion_rate=0.3, occlusion_seconds=(0.5, 3.0), inferred_drift=0.2,
        untracked_prob=0.6, nan_prob=0.3,
    ),
}


# Tracking failures (issue #15): the moderate noise plus misplaced limbs reported tracked (each
# kind at 0.15 events per second, 1–60 frames) and long occlusions (0.3 per second, 0.5–2 s).
# Not in SEVERITIES, so that the benchmarks looping over those keep their meaning.
FAILURES = NoiseModel(
    collapse_rate=0.15, snap_rate=0.15, mirror_rate=0.15, occlusion_rate=0.3, occlusion_seconds=(0.5, 2.0),
)


# Real Kinect v1 (issue #34): fitted to the residuals of the Kinect v1 SDK skeletons of the lifting
# pairs in ../shared/data/real_gt against marker joint centres (+ cross-fitted offsets), on the
# five trials aligned with lag correlation ≥ 0.8; `benchmarks/kinect_error_model.py` measures every
# number below and prints the same statistics of this preset's corruption of `demo_motion` (6 × 60 s,
# seeds 0–5, at the real mean depth, 2.66 m) beside the real ones (results/kinect_error_model.md). Not in
# SEVERITIES. The Kinect v1 recordings carry no tracking states: every failure is reported tracked.
KINECT_V1_REAL = NoiseModel(
    # Jitter = the whole non-gross residual (after the constant and body-frame offsets): per-axis std
    # x 15.6, y 27.5, z 20.0 mm (synthetic 16.0, 27.8, 21.1); lateral 0.78 = 15.6 / 20.0; vertical
    # 1.5 (direct ratio 1.38, raised so that y comes out at 27.5 once the length factor removes
    # part of it); σ_z = 0.0027 · z² (direct estimate 0.0024 at the hips' level, raised likewise).
    # Slow: autocorrelation 0.90, 0.85, 0.71, 0.50 at lags 1, 2, 5, 10 frames; AR(1) fit τ = 0.50 s
    # with no white part (synthetic 0.93, 0.86, 0.70, 0.49); 7-frame high-pass std 4.1, 6.7, 5.5 mm
    # (synthetic 4.5, 7.7, 5.8).
    jitter_sigma=0.0027, jitter_lateral=0.78, jitter_vertical=1.5, jitter_tau=0.5, jitter_white=0.0,
    # The two ends of a limb bone correlate by 0.26, 0.33, 0.21 (x, y, z; synthetic 0.19, 0.52, 0.18);
    # Kinect bone lengths vary by 20–33 mm (std, non-gross frames; synthetic 20–25 mm) while joints
    # wander by 37 mm rms: the jitter along the bone is scaled by 0.6.
    jitter_parent_corr=0.2, jitter_length_factor=0.6,
    # 3-D rms of the non-gross residual per role, relative to the hips (32–34 mm): shoulders 1.26,
    # elbows 0.99, wrists 1.27, knees 1.09, ankles 1.01; torso, head, hands and feet (no ground
    # truth) set to the hips' and the wrists' and ankles' levels.
    jitter_role_factor=(("torso", 1.0), ("head", 1.0), ("shoulder", 1.25), ("hip", 1.0), ("elbow", 1.0),
                        ("knee", 1.1), ("wrist", 1.25), ("ankle", 1.0), ("hand", 1.25), ("foot", 1.0)),
    # Bone-length error against the target's bone: std 25–26 mm at |cos θ| < 0.4, 30–33 mm at > 0.6
    # (√(32.6² − 25.9²) / 0.19 m ≈ 0.10 per unit L·|cos θ|; 0.08 with the length factor), no mean
    # shortening (slope +0.009).
    breathing_sigma=0.08, breathing_mean=0.0,
    # No 1–4-frame outliers, no occlusions with states (the real failures are long and tracked).
    outlier_rate=0.0, swap_rate=0.0, occlusion_rate=0.0,
    # Gross (> 100 mm) joint-frames: arms 3.0 %, legs 16.2 % (synthetic 3.0 %, 16.2 %). Of those, 75 %
    # (arms) and 58 % (legs) keep the bone to the Kinect parent within 50 mm of its length (rotated
    # limbs), 6 % / 9 % read closer to the partner's target, ≈ 1 % collapsed, none frozen; gross bones
    # are off by a median 20–47° (90th percentile 55–87°). Failure runs (gaps ≤ 2 merged): arms median
    # 3 frames, frame-weighted median 21, max 94; legs 8, 120, 855 (synthetic 3, 26, 58; 17, 144, 323).
    # Rates calibrated on demo_motion (0.183, 0.497 per second), rounded.
    rotate_arm_rate=0.18, rotate_leg_rate=0.5, rotate_angle=(10.0, 80.0), rotate_arm_frames=(2, 60),
    rotate_leg_frames=(3, 240),
    # True swaps (> 50 mm closer to the partner's target): arms 0.2 %, legs 1.6 % of joint-frames, 0.8 %
    # pooled (synthetic 0.3 %, 0.8 %; a leg's rotation makes some too).
    limb_swap_rate=0.01, limb_swap_frames=(3, 30),
    # Not turned away (`turned_away_heading` None): fitted on trials where nobody turns. Subject 1's
    # shoulder line turns past ±100° in 7–38 % of the frames of trials 1l/1r/1w, and there the Kinect
    # reports a heading of θ − 180° (the whole body mirrored, docs/swaps.md); kinect_error_model.py's
    # `kinect_v1_real+turned` adds that (turned_away_heading = 100).
)


def noise_model(severity: str | NoiseModel) -> NoiseModel:
    """The preset `SEVERITIES[severity]` ("mild", "moderate", "severe"), `FAILURES` ("failures"),
    `KINECT_V1_REAL` ("kinect_v1_real"), or `severity` itself."""
    if isinstance(severity, NoiseModel):
        return severity
    if severity == "failures":
        return FAILURES
    if severity == "kinect_v1_real":
        return KINECT_V1_REAL
    try:
        return SEVERITIES[severity]
    except KeyError:
        raise ValueError(f"unknown severity {severity!r}; expected one of {', '.join(SEVERITIES)}, failures, "
                         "kinect_v1_real") from None


@dataclasses.dataclass(frozen=True, eq=False)
class Corrupted:
    """The result of `corrupt`.

    **Fields:**

    - `clip`: the noisy clip (positions in the input's coordinates, states 0/1/2).
    - `outlier`: bool `[frames, joints]`, joint-frames displaced by an outlier burst (tracked).
    - `swapped`: bool `[frames, joints]`, joint-frames holding the other side's position (tracked).
    - `swap_kind`: int8 `[frames, joints]`, the kind of swap behind `swapped` (`SWAP_KINDS`: 0 none,
      1 arm, 2 leg, 3 whole body, 4 turned away; the last event wins where events overlap).
    - `inferred`: bool `[frames, joints]`, occluded joint-frames reported inferred (state 1).
    - `not_tracked`: bool `[frames, joints]`, occluded joint-frames reported not tracked (state 0).
    - `failure_kind`: int8 `[frames, joints]`, misplaced-limb failures reported tracked
      (`FAILURE_KINDS`: 0 none, 1 collapse onto the other hand, 2 snap onto the body, 3 mirrored,
      4 limb rotated;
      the last event wins where events overlap); `misplaced` is `failure_kind > 0`.
    - `jitter`: float `[frames, joints, 3]`, the jitter displacement, metres.
    - `breathing`: float `[frames, joints, 3]`, the breathing displacement, metres.
    - `model`: the `NoiseModel` used; `seed`: the seed.
    """

    clip: Clip
    outlier: np.ndarray
    swapped: np.ndarray
    inferred: np.ndarray
    not_tracked: np.ndarray
    jitter: np.ndarray
    breathing: np.ndarray
    model: NoiseModel
    seed: int
    swap_kind: np.ndarray | None = None
    failure_kind: np.ndarray | None = None

    @property
    def misplaced(self) -> np.ndarray:
        """Joint-frames holding a misplaced limb reported tracked (`failure_kind > 0`)."""
        if self.failure_kind is None:
            return np.zeros(self.outlier.shape, bool)
        return self.failure_kind > 0

    @property
    def gross(self) -> np.ndarray:
        """Joint-frames hit by any gross error (outlier, swap, misplaced limb or occlusion)."""
        return self.outlier | self.swapped | self.misplaced | self.inferred | self.not_tracked

    @property
    def stretch_length(self) -> np.ndarray:
        """int `[frames, joints]`: the length in frames of the run of consecutive grossly
        corrupted frames (`gross`, any kind) that each joint-frame belongs to; 0 where clean.
        This is the stretch a repair has to bridge (adjacent events of one joint merge)."""
        return run_lengths(self.gross)

    @property
    def states(self) -> np.ndarray:
        return self.clip.states


def _ar1(rng: np.random.Generator, shape: tuple[int, ...], phi: float) -> np.ndarray:
    """A stationary AR(1) process with unit variance along axis 0."""
    out = np.empty(shape)
    if shape[0] == 0:
        return out
    w = rng.standard_normal(shape)
    out[0] = w[0]
    k = math.sqrt(max(1.0 - phi * phi, 0.0))
    for i in range(1, shape[0]):
        out[i] = phi * out[i - 1] + k * w[i]
    return out


def _limbs(topology: Topology) -> list[list[tuple[int, int]]]:
    """Left/right joint-index pairs of each limb below the elbows and below the knees."""
    index = topology.index
    children: dict[int, list[int]] = {}
    for j, p in enumerate(topology.parents):
        children.setdefault(p, []).append(j)

    def below(j: int) -> set[int]:
        out, stack = set(), [j]
        while stack:
            k = stack.pop()
            out.add(k)
            stack.extend(children.get(k, ()))
        return out

    limbs = []
    for role in ("elbow", "knee"):
        heads = [(index[a], index[b]) for a, b in topology.symmetric if _role(a) == role]
        if not heads:
            continue
        left, right = below(heads[0][0]), below(heads[0][1])
        pairs = [(index[a], index[b]) for a, b in topology.symmetric if index[a] in left and index[b] in right]
        limbs.append(pairs)
    return limbs


# Codes of `Corrupted.swap_kind`.
SWAP_KINDS: dict[int, str] = {0: "none", 1: "arm", 2: "leg", 3: "body", 4: "turned"}
# Codes of `Corrupted.failure_kind` (misplaced limbs reported tracked).
FAILURE_KINDS: dict[int, str] = {0: "none", 1: "collapse", 2: "snap", 3: "mirror", 4: "rotate"}


def run_lengths(mask: np.ndarray) -> np.ndarray:
    """int `[frames, joints]`: for each True entry of a bool `[frames, joints]` mask, the length
    of the run of consecutive True frames (along axis 0) holding it; 0 where False."""
    mask = np.asarray(mask, bool)
    out = np.zeros(mask.shape, np.int32)
    for j in range(mask.shape[1]):
        m = np.concatenate([[False], mask[:, j], [False]])
        edges = np.flatnonzero(m[1:] != m[:-1])
        for a, b in zip(edges[0::2], edges[1::2]):
            out[a:b, j] = b - a
    return out


def _descendants(topology: Topology, j: int) -> list[int]:
    """`j` and every joint below it, parents first."""
    out = [j]
    for k in out:
        out.extend(c for c, p in enumerate(topology.parents) if p == k)
    return out


def _mirror_of(topology: Topology) -> np.ndarray:
    """int `[joints]`: each joint's symmetric partner (itself where it has none)."""
    m = np.arange(topology.n_joints)
    for a, b in topology.symmetric:
        m[topology.index[a]], m[topology.index[b]] = topology.index[b], topology.index[a]
    return m


def _log_uniform_frames(rng: np.random.Generator, lo: int, hi: int) -> int:
    """An integer in `[lo, hi]`, log-uniform (as many 1–2-frame events as 30–60-frame ones per octave)."""
    return int(min(max(math.floor(math.exp(rng.uniform(math.log(lo), math.log(hi + 1)))), lo), hi))


def _whole_limbs(topology: Topology) -> list[tuple[int, list[tuple[int, int]]]]:
    """`(kind, pairs)` of every arm and leg group of `topology` from its top (shoulder, clavicle
    or hip) down: kind 1 for arms, 2 for legs (by the role of the group's joints)."""
    from ._swaps import swap_groups

    out = []
    for g in swap_groups(topology):
        roles = {_role(topology.joints[a]) for a, _ in g.pairs}
        kind = 1 if roles & {"shoulder", "elbow", "wrist", "hand"} else 2 if roles & {"hip", "knee", "ankle", "foot"} else 0
        if kind:
            out.append((kind, list(g.pairs)))
    return out


def _chain_depth(topology: Topology, j: int) -> int:
    d = 0
    while topology.parents[j] >= 0:
        j = topology.parents[j]
        d += 1
    return d


def corrupt(clip: Clip, model: NoiseModel | str = "moderate", seed: int = 0) -> Corrupted:
    """Corrupt a clean clip with Kinect-like errors (see `NoiseModel` for every mechanism).

    **Arguments:**

    - `clip`: clean positions in camera coordinates (metres, +z the optical axis, e.g. from
      `place_in_camera`), every joint present.
    - `model`: a `NoiseModel` or a preset name ("mild", "moderate", "severe", "failures",
      "kinect_v1_real"; see `noise_model`).
    - `seed`: seeds a `numpy.random.Generator`; each mechanism draws from its own child stream,
      so the same seed gives the same output, and switching one mechanism off leaves the others'
      draws unchanged.

    **Returns:** a `Corrupted` (the noisy clip with states, and per-mechanism masks and offsets).
    """
    model = noise_model(model)
    x = np.asarray(clip.positions, dtype=np.float64)
    if not np.isfinite(x).all():
        raise ValueError("corrupt() needs a clean clip with every joint present (no NaN)")
    topo = clip.topology
    n_frames, n_joints = x.shape[:2]
    fps = clip.fps
    seconds = n_frames / fps
    # Spawned children depend only on their index: streams added later leave the first ones alone.
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(11)]
    r_breath, r_jitter, r_swap, r_outlier, r_occl, r_limb, r_body, r_collapse, r_snap, r_mirror, r_rotate = rngs

    # Breathing: distal joint of each bone displaced along the bone, ∝ |cos θ| to the optical axis.
    breathing = np.zeros_like(x)
    bones = np.array(topo.bones, dtype=np.intp).reshape(-1, 2)
    if len(bones):
        v = x[:, bones[:, 1]] - x[:, bones[:, 0]]
        length = np.linalg.norm(v, axis=-1)
        unit = v / np.maximum(length, 1e-12)[..., None]
        s = _ar1(r_breath, (n_frames, len(bones)), math.exp(-1.0 / (fps * model.breathing_tau)))
        amount = length * np.abs(unit[..., 2]) * (model.breathing_mean + model.breathing_sigma * s)
        breathing[:, bones[:, 1]] = amount[..., None] * unit

    # Jitter: coloured, depth-dependent (∝ z²), mostly along z, larger at the extremities.
    phi = math.exp(-1.0 / (fps * model.jitter_tau))
    e = math.sqrt(1 - model.jitter_white) * _ar1(r_jitter, (n_frames, n_joints, 3), phi)
    e += math.sqrt(model.jitter_white) * r_jitter.standard_normal((n_frames, n_joints, 3))
    if model.jitter_parent_corr > 0:
        b = model.jitter_parent_corr
        for j in sorted(range(n_joints), key=lambda k: _chain_depth(topo, k)):
            if topo.parents[j] >= 0:
                e[:, j] = math.sqrt(1 - b * b) * e[:, j] + b * e[:, topo.parents[j]]
    factor = np.array([model.role_factor(_role(name)) for name in topo.joints])
    sigma_z = model.jitter_sigma * np.maximum(x[..., 2], 0.5) ** 2 * factor
    vertical = model.jitter_lateral if model.jitter_vertical is None else model.jitter_vertical
    jitter = e * sigma_z[..., None] * np.array([model.jitter_lateral, vertical, 1.0])
    if model.jitter_length_factor < 1:
        for j in sorted(range(n_joints), key=lambda k: _chain_depth(topo, k)):
            p = topo.parents[j]
            if p >= 0:
                u = x[:, j] - x[:, p]
                u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
                d = jitter[:, j] - jitter[:, p]
                jitter[:, j] = jitter[:, p] + d - (1 - model.jitter_length_factor) * np.sum(d * u, -1, keepdims=True) * u

    base = x + breathing + jitter
    noisy = base.copy()
    states = np.full((n_frames, n_joints), TRACKED, dtype=np.int8)
    swapped = np.zeros((n_frames, n_joints), dtype=bool)
    outlier = np.zeros((n_frames, n_joints), dtype=bool)
    limbs = _limbs(topo)

    # Left/right limb swaps, still reported tracked.
    if limbs and n_frames:
        for _ in range(r_swap.poisson(model.swap_rate * seconds)):
            pairs = limbs[r_swap.integers(len(limbs))]
            start = int(r_swap.integers(n_frames))
            stop = min(start + int(r_swap.integers(model.swap_frames[0], model.swap_frames[1] + 1)), n_frames)
            for a, b in pairs:
                noisy[start:stop, a], noisy[start:stop, b] = base[start:stop, b], base[start:stop, a]
                swapped[start:stop, [a, b]] = True
    swap_kind = np.zeros((n_frames, n_joints), dtype=np.int8)
    for pairs in limbs:
        kind = 1 if _role(topo.joints[pairs[0][0]]) == "elbow" else 2
        for a, b in pairs:
            swap_kind[swapped[:, a], a] = kind
            swap_kind[swapped[:, b], b] = kind
    # Whole-limb swaps and whole-body flips (bone lengths kept), composing with the above.
    whole = _whole_limbs(topo) if model.limb_swap_rate > 0 or model.body_swap_rate > 0 else []
    events = []
    if whole and n_frames and model.limb_swap_rate > 0:
        for _ in range(r_limb.poisson(model.limb_swap_rate * seconds)):
            kind, pairs = whole[r_limb.integers(len(whole))]
            start = int(r_limb.integers(n_frames))
            events.append((kind, pairs, start, start + int(r_limb.integers(model.limb_swap_frames[0], model.limb_swap_frames[1] + 1))))
    if n_frames and model.body_swap_rate > 0 and topo.symmetric:
        every = [(topo.index[a], topo.index[b]) for a, b in topo.symmetric]
        for _ in range(r_body.poisson(model.body_swap_rate * seconds)):
            start = int(r_body.integers(n_frames))
            events.append((3, every, start, start + int(r_body.integers(model.body_swap_frames[0], model.body_swap_frames[1] + 1))))
    if n_frames and model.turned_away_heading is not None and topo.symmetric:
        turned = np.abs(np.degrees(heading(clip))) > model.turned_away_heading
        every = [(topo.index[a], topo.index[b]) for a, b in topo.symmetric]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], turned.astype(np.int8), [0]])))
        events += [(4, every, int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]
    for kind, pairs, start, stop in sorted(events, key=lambda e: e[2]):
        sl = slice(start, min(stop, n_frames))
        for a, b in pairs:
            noisy[sl, a], noisy[sl, b] = noisy[sl, b].copy(), noisy[sl, a].copy()
            swapped[sl, a] ^= True
            swapped[sl, b] ^= True
            swap_kind[sl, a] = kind
            swap_kind[sl, b] = kind

    # Outlier bursts of 1-4 frames, still reported tracked.
    if n_frames:
        for j in range(n_joints):
            for _ in range(r_outlier.poisson(model.outlier_rate * seconds)):
                start = int(r_outlier.integers(n_frames))
                stop = min(start + int(r_outlier.integers(model.outlier_frames[0], model.outlier_frames[1] + 1)),
                           n_frames)
                d = r_outlier.standard_normal(3)
                d *= r_outlier.uniform(*model.outlier_magnitude) / np.linalg.norm(d)
                noisy[start:stop, j] += d
                outlier[start:stop, j] = True

    chains = []  # limb chains below the elbows and knees, parents first
    for pairs in limbs:
        for side in (0, 1):
            chain = sorted((p[side] for p in pairs), key=lambda j: _chain_depth(topo, j))
            chains.append(chain)

    # Misplaced limbs, still reported tracked: a hand onto the other, onto the body, mirrored.
    failure = np.zeros((n_frames, n_joints), dtype=np.int8)
    if n_frames and (model.collapse_rate > 0 or model.snap_rate > 0 or model.mirror_rate > 0):
        failure = _misplace(noisy, base, topo, model, seconds, chains, (r_collapse, r_snap, r_mirror))
    if n_frames and (model.rotate_arm_rate > 0 or model.rotate_leg_rate > 0):
        rotated = _rotate_limbs(noisy, topo, model, seconds, r_rotate)
        failure = np.where(rotated > 0, rotated, failure).astype(np.int8)

    # Occlusion episodes: a limb chain inferred (frozen or drifting), its distal joints maybe lost.
    if chains and n_frames:
        for _ in range(r_occl.poisson(model.occlusion_rate * seconds)):
            chain = chains[r_occl.integers(len(chains))]
            start = int(r_occl.integers(n_frames))
            length = max(int(round(r_occl.uniform(*model.occlusion_seconds) * fps)), 1)
            stop = min(start + length, n_frames)
            sl = slice(start, stop)
            if r_occl.random() < 0.5:  # frozen where the limb was when it got occluded
                for j in chain:
                    noisy[sl, j] = base[start, j] + jitter[sl, j] - jitter[start, j]
            else:  # drifting away from the truth
                steps = r_occl.standard_normal((stop - start, len(chain), 3)) * model.inferred_drift / math.sqrt(fps)
                noisy[sl, chain] = base[sl][:, chain] + np.cumsum(steps, axis=0)
            states[sl, chain] = INFERRED
            if r_occl.random() < model.untracked_prob:
                lo = start + (stop - start) // 4
                hi = max(start + (3 * (stop - start)) // 4, lo + 1)
                hi = min(hi, stop)
                use_nan = r_occl.random() < model.nan_prob
                for j in chain[-2:]:
                    if use_nan:
                        noisy[lo:hi, j] = np.nan
                    else:
                        d = r_occl.standard_normal(3)
                        d *= r_occl.uniform(*model.untracked_error) / np.linalg.norm(d)
                        noisy[lo:hi, j] = noisy[lo, j] + d
                    states[lo:hi, j] = NOT_TRACKED
    tracked = states == TRACKED
    noisy_clip = clip.replace(positions=noisy, states=states, confidence=None, reliable=None,
                              bone_lengths=None)
    return Corrupted(
        clip=noisy_clip,
        outlier=outlier & tracked,
        swapped=swapped & tracked,
        inferred=states == INFERRED,
        not_tracked=states == NOT_TRACKED,
        jitter=jitter,
        breathing=breathing,
        model=model,
        seed=seed,
        swap_kind=np.where(swapped & tracked, swap_kind, 0).astype(np.int8),
        failure_kind=np.where(tracked, failure, 0).astype(np.int8),
    )


def _random_offset(rng: np.random.Generator, lengths: tuple[float, float]) -> np.ndarray:
    d = rng.standard_normal(3)
    return d * rng.uniform(*lengths) / np.linalg.norm(d)


def _misplace(noisy: np.ndarray, base: np.ndarray, topo: Topology, model: NoiseModel, seconds: float,
              chains: list[list[int]], rngs: tuple[np.random.Generator, ...]) -> np.ndarray:
    """Apply the misplaced-limb events of `model` to `noisy` `[frames, joints, 3]` in place (see
    `NoiseModel`); returns their `failure_kind` codes `[frames, joints]` (last event wins)."""
    n_frames = noisy.shape[0]
    before = noisy.copy()  # collapses and mirrors read this: overlapping events stay what they say
    failure = np.zeros(noisy.shape[:2], dtype=np.int8)
    mirror = _mirror_of(topo)
    r_collapse, r_snap, r_mirror = rngs
    wrists = [(topo.index[a], topo.index[b]) for a, b in topo.symmetric if _role(a) == "wrist"]
    arms = [_descendants(topo, w) for w in wrists[0]] if wrists else []
    hips = [(topo.index[a], topo.index[b]) for a, b in topo.symmetric if _role(a) == "hip"]
    root = topo.parents.index(-1)

    def span(rng):
        start = int(rng.integers(n_frames))
        return slice(start, min(start + _log_uniform_frames(rng, *model.failure_frames), n_frames))

    for _ in range(r_collapse.poisson(model.collapse_rate * seconds) if arms else 0):
        chain = arms[int(r_collapse.integers(2))]
        sl, d = span(r_collapse), _random_offset(r_collapse, model.collapse_offset)
        noisy[sl, chain] = before[sl][:, mirror[chain]] + d
        failure[sl, chain] = 1
    for _ in range(r_snap.poisson(model.snap_rate * seconds) if arms else 0):
        side = int(r_snap.integers(2))
        chain, hip = arms[side], hips[0][side] if hips else root
        sl, d = span(r_snap), _random_offset(r_snap, model.snap_offset)
        noisy[sl, chain] = noisy[sl][:, chain] - noisy[sl, chain[0]][:, None] + (base[sl, hip] + d)[:, None]
        failure[sl, chain] = 2
    for _ in range(r_mirror.poisson(model.mirror_rate * seconds) if chains else 0):
        chain = chains[int(r_mirror.integers(len(chains)))]
        top = chain[0]  # the limb group's top joint: the highest ancestor with a partner
        while topo.parents[top] >= 0 and mirror[topo.parents[top]] != topo.parents[top]:
            top = topo.parents[top]
        if mirror[top] == top:
            top = topo.parents[chain[0]]
        sl = span(r_mirror)
        a, b = base[sl, top], base[sl, mirror[top]]
        normal = (a - b) / np.maximum(np.linalg.norm(a - b, axis=-1, keepdims=True), 1e-9)
        p = before[sl][:, chain]
        h = np.sum((p - ((a + b) / 2)[:, None]) * normal[:, None], axis=-1, keepdims=True)
        noisy[sl, chain] = p - 2 * h * normal[:, None]
        failure[sl, chain] = 3
    return failure


def _rotate_limbs(noisy: np.ndarray, topo: Topology, model: NoiseModel, seconds: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Apply the limb-rotation events of `model` to `noisy` `[frames, joints, 3]` in place (see
    `NoiseModel`); returns their `failure_kind` codes (4) `[frames, joints]`."""
    n_frames = noisy.shape[0]
    failure = np.zeros(noisy.shape[:2], dtype=np.int8)
    whole = _whole_limbs(topo)
    mirror = _mirror_of(topo)
    for kind, rate, frames in ((1, model.rotate_arm_rate, model.rotate_arm_frames),
                               (2, model.rotate_leg_rate, model.rotate_leg_frames)):
        limbs = [pairs for k, pairs in whole if k == kind]
        if not limbs or rate <= 0:
            continue
        for _ in range(rng.poisson(rate * seconds)):
            pairs = limbs[int(rng.integers(len(limbs)))]
            side = int(rng.integers(2))
            chain = sorted((p[side] for p in pairs), key=lambda j: _chain_depth(topo, j))
            pivot = chain[int(rng.integers(min(2, len(chain) - 1)))]
            moved = _descendants(topo, pivot)[1:]
            start = int(rng.integers(n_frames))
            sl = slice(start, min(start + _log_uniform_frames(rng, *frames), n_frames))
            beta = rng.uniform(0.0, math.pi / 2)
            angle = math.radians(rng.uniform(*model.rotate_angle))
            x = noisy[sl]
            centre = x[:, pivot]
            bone = x[:, moved[0]] - centre
            out = x[:, chain[0]] - x[:, mirror[chain[0]]]
            out /= np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)
            toward = -centre / np.maximum(np.linalg.norm(centre, axis=-1, keepdims=True), 1e-12)
            axis = np.cross(bone, math.cos(beta) * out + math.sin(beta) * toward)
            norm = np.linalg.norm(axis, axis=-1, keepdims=True)
            axis = np.where(norm > 1e-9, axis / np.maximum(norm, 1e-12), 0.0)
            k = np.zeros(axis.shape[:1] + (3, 3))
            k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
            k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
            rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
            noisy[sl, moved] = centre[:, None] + np.einsum("fab,fjb->fja", rot, x[:, moved] - centre[:, None])
            failure[sl, moved] = 4
    return failure


def kinect_like_demo(
    seed: int = 0, severity: str | NoiseModel = "moderate", seconds: float | int = 10.0
) -> tuple[Clip, Corrupted]:
    """`demo_motion` placed 2.5 m in front of a virtual Kinect at 0.9 m height, and its corruption.

    **Returns:** `(clean, noisy)`: the clean clip in camera coordinates and `corrupt(clean,
    severity, seed)`.
    """
    clean = place_in_camera(demo_motion(seconds=seconds, fps=30.0, seed=seed))
    return clean, corrupt(clean, severity, seed)
