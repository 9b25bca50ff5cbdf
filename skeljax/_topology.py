"""Skeleton topologies: joint names, the bone tree, left/right symmetric bones, distal joints.

A bone is identified by its child joint: bone `b` joins `parents[child]` to `child`, and the
bones are listed in increasing child order. Symmetric pairs are given as pairs of child joint
names, e.g. `("ElbowLeft", "ElbowRight")` for the two upper arms; each pair shares one length
variable in the refinement (the paper's Fig. 6a). Groups number the bones' length variables.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._errors import InputError

# Default per-joint speed limit (m/s) for joints of a user topology without a table.
DEFAULT_MAX_SPEED = 8.0


@dataclasses.dataclass(frozen=True)
class Topology:
    """A skeleton's joint graph.

    **Fields:**

    - `name`: preset name, or a user-chosen name.
    - `joints`: joint names, in the order of the joint axis of `positions`.
    - `parents`: index of each joint's parent; `-1` for the root (exactly one).
    - `symmetric`: pairs of child-joint names whose bones have the same length (left, right).
    - `distal`: names of end joints (hands, feet, head, ...); defaults to the tree's leaves.
    - `max_speed`: per-joint speed limit in m/s used by trust detection (paper Sec. 4.3), or
      `None` for `DEFAULT_MAX_SPEED` everywhere.
    """

    name: str
    joints: tuple[str, ...]
    parents: tuple[int, ...]
    symmetric: tuple[tuple[str, str], ...] = ()
    distal: tuple[str, ...] | None = None
    max_speed: tuple[float, ...] | None = None

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))
        object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))
        object.__setattr__(self, "symmetric", tuple((str(a), str(b)) for a, b in self.symmetric))
        n = len(self.joints)
        if len(set(self.joints)) != n:
            raise ValueError(f"topology {self.name!r}: joint names are not unique")
        if len(self.parents) != n:
            raise ValueError(
                f"topology {self.name!r}: {n} joints but {len(self.parents)} parents"
            )
        roots = [j for j, p in enumerate(self.parents) if p == -1]
        if len(roots) != 1:
            raise ValueError(f"topology {self.name!r}: needs exactly one root (parent -1), got {len(roots)}")
        for j, p in enumerate(self.parents):
            if not -1 <= p < n or p == j:
                raise ValueError(f"topology {self.name!r}: joint {self.joints[j]!r} has bad parent {p}")
        for j in range(n):  # every joint must reach the root: no cycles
            seen, k = set(), j
            while k != -1:
                if k in seen:
                    raise ValueError(f"topology {self.name!r}: cycle through joint {self.joints[j]!r}")
                seen.add(k)
                k = self.parents[k]
        index = {name: i for i, name in enumerate(self.joints)}
        used = set()
        for a, b in self.symmetric:
            for c in (a, b):
                if c not in index:
                    raise ValueError(f"topology {self.name!r}: symmetric joint {c!r} is not a joint")
                if self.parents[index[c]] == -1:
                    raise ValueError(f"topology {self.name!r}: symmetric joint {c!r} is the root (no bone)")
                if c in used:
                    raise ValueError(f"topology {self.name!r}: joint {c!r} is in two symmetric pairs")
                used.add(c)
        if self.distal is None:
            children = {p for p in self.parents if p >= 0}
            object.__setattr__(
                self, "distal", tuple(self.joints[j] for j in range(n) if j not in children)
            )
        else:
            object.__setattr__(self, "distal", tuple(self.distal))
            for c in self.distal:
                if c not in index:
                    raise ValueError(f"topology {self.name!r}: distal joint {c!r} is not a joint")
        if self.max_speed is not None:
            object.__setattr__(self, "max_speed", tuple(float(v) for v in self.max_speed))
            if len(self.max_speed) != n or min(self.max_speed) <= 0:
                raise ValueError(f"topology {self.name!r}: max_speed needs {n} positive values")

    # -- derived structure -------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def bones(self) -> tuple[tuple[int, int], ...]:
        """`(parent, child)` joint indices of each bone, in increasing child order."""
        return tuple((p, j) for j, p in enumerate(self.parents) if p >= 0)

    @property
    def n_bones(self) -> int:
        return self.n_joints - 1

    def tree_order(self) -> list[int]:
        """Joint indices with every parent before its children (depth first from the root)."""
        order, stack = [], [self.parents.index(-1)]
        while stack:
            j = stack.pop()
            order.append(j)
            stack.extend(c for c, p in enumerate(self.parents) if p == j)
        return order

    @property
    def bone_names(self) -> tuple[str, ...]:
        return tuple(f"{self.joints[p]}-{self.joints[c]}" for p, c in self.bones)

    @property
    def bone_group(self) -> tuple[int, ...]:
        """Length-variable index of each bone: symmetric bones share one group."""
        rep = list(range(self.n_bones))
        for left, right in self.symmetric_bone_pairs:  # a joint is in at most one pair
            rep[right] = left
        dense: dict[int, int] = {}
        return tuple(dense.setdefault(min(b, rep[b]), len(dense)) for b in range(self.n_bones))

    @property
    def n_groups(self) -> int:
        return len(set(self.bone_group))

    @property
    def group_names(self) -> tuple[str, ...]:
        names: dict[int, str] = {}
        for b, g in enumerate(self.bone_group):
            names[g] = names[g] + "|" + self.bone_names[b] if g in names else self.bone_names[b]
        return tuple(names[g] for g in range(self.n_groups))

    @property
    def symmetric_bone_pairs(self) -> tuple[tuple[int, int], ...]:
        """Pairs of bone indices (left, right)."""
        child_to_bone = {c: b for b, (_, c) in enumerate(self.bones)}
        return tuple((child_to_bone[self.index[a]], child_to_bone[self.index[b]]) for a, b in self.symmetric)

    @property
    def index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.joints)}

    def joint_index(self, name: str) -> int:
        try:
            return self.index[name]
        except KeyError:
            raise KeyError(f"topology {self.name!r} has no joint {name!r}") from None

    @property
    def speed_limits(self) -> np.ndarray:
        """Per-joint speed limit in m/s, `[joints]`."""
        if self.max_speed is None:
            return np.full(self.n_joints, DEFAULT_MAX_SPEED)
        return np.asarray(self.max_speed, dtype=float)

    # -- transformations -----------------------------------------------------------------
    def subset(self, keep: Sequence[str], name: str | None = None) -> Topology:
        """The topology restricted to the joints `keep` (in this topology's order).

        A dropped joint's children are re-attached to its nearest kept ancestor, so the
        result is always a tree. Symmetric pairs survive when both children are kept.
        """
        keep_set = set(keep)
        for k in keep_set:
            self.joint_index(k)
        kept = [j for j, n in enumerate(self.joints) if n in keep_set]
        new_index = {old: new for new, old in enumerate(kept)}
        parents = []
        for j in kept:
            p = self.parents[j]
            while p != -1 and p not in new_index:
                p = self.parents[p]
            parents.append(-1 if p == -1 else new_index[p])
        if parents.count(-1) != 1:
            raise ValueError(f"subset of {self.name!r} must keep the root {self.joints[self.parents.index(-1)]!r}")
        sym = tuple((a, b) for a, b in self.symmetric if a in keep_set and b in keep_set)
        # Joints that become leaves (e.g. hands once hand tips are dropped) become distal.
        has_child = {p for p in parents if p >= 0}
        distal = tuple(
            self.joints[j] for i, j in enumerate(kept)
            if self.joints[j] in self.distal or i not in has_child
        )
        speed = None if self.max_speed is None else tuple(self.max_speed[j] for j in kept)
        return Topology(
            name=name or f"{self.name}_subset",
            joints=tuple(self.joints[j] for j in kept),
            parents=tuple(parents),
            symmetric=sym,
            distal=distal or None,
            max_speed=speed,
        )

    def reduction_to(self, target: Topology) -> np.ndarray:
        """Indices into this topology's joints that give `target`'s joints (matched by name)."""
        missing = [n for n in target.joints if n not in self.index]
        if missing:
            raise ValueError(
                f"cannot reduce {self.name!r} to {target.name!r}: missing joints {missing}"
            )
        return np.array([self.index[n] for n in target.joints], dtype=np.intp)

    # -- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {
            "name": self.name,
            "joints": list(self.joints),
            "parents": [self.joints[p] if p >= 0 else None for p in self.parents],
            "symmetric": [list(p) for p in self.symmetric],
            "distal": list(self.distal),
        }
        if self.max_speed is not None:
            d["max_speed"] = list(self.max_speed)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: dict, *, source: str | None = None) -> Topology:
        """Build a topology from a mapping (as in a JSON or TOML file).

        Keys: `name`, `joints` (list of names), `parents` (per joint: parent name, parent
        index, or null / -1 / "" for the root), optional `symmetric` (list of [left, right]
        child-joint names), `distal` (names), `max_speed` (m/s per joint, or a mapping
        name → m/s; missing joints get `DEFAULT_MAX_SPEED`).
        """
        try:
            joints = [str(j) for j in d["joints"]]
            index = {n: i for i, n in enumerate(joints)}
            parents = []
            for j, p in zip(joints, d["parents"], strict=True):
                if p is None or p == "" or p == -1:
                    parents.append(-1)
                elif isinstance(p, int):
                    parents.append(p)
                elif p in index:
                    parents.append(index[p])
                else:
                    raise ValueError(f"parent {p!r} of joint {j!r} is not a joint")
            speed = d.get("max_speed")
            if isinstance(speed, dict):
                speed = [float(speed.get(n, DEFAULT_MAX_SPEED)) for n in joints]
            return cls(
                name=str(d.get("name", "custom")),
                joints=tuple(joints),
                parents=tuple(parents),
                symmetric=tuple(tuple(p) for p in d.get("symmetric", ())),
                distal=tuple(d["distal"]) if d.get("distal") else None,
                max_speed=tuple(speed) if speed is not None else None,
            )
        except (KeyError, TypeError, ValueError) as e:
            what = f"missing key {e}" if isinstance(e, KeyError) else str(e)
            raise InputError(f"invalid topology: {what}", path=source) from None

    @classmethod
    def from_json(cls, text: str, *, source: str | None = None) -> Topology:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"invalid topology JSON: {e.msg}", path=source, line=e.lineno) from None
        if not isinstance(d, dict):
            raise InputError("invalid topology JSON: expected an object", path=source)
        return cls.from_dict(d, source=source)


def load_topology(path: str | os.PathLike) -> Topology:
    """Read a user topology from a `.json` or `.toml` file (see `Topology.from_dict`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"cannot read topology file: {e.strerror}", path=path) from None
    if path.suffix.lower() == ".toml":
        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise InputError(f"invalid topology TOML: {e}", path=path) from None
        return Topology.from_dict(d, source=str(path))
    return Topology.from_json(text, source=str(path))


def get_topology(name_or_path: str | os.PathLike | Topology) -> Topology:
    """A preset by name (`kinect_v2`, `kinect_v2_21`, `kinect_v1`, `azure_kinect`, `nuitrack`),
    a JSON/TOML file path, or an inline JSON object."""
    if isinstance(name_or_path, Topology):
        return name_or_path
    s = os.fspath(name_or_path)
    if s in PRESETS:
        return PRESETS[s]
    if s.lstrip().startswith("{"):
        return Topology.from_json(s)
    if Path(s).suffix.lower() in (".json", ".toml"):
        return load_topology(s)
    raise InputError(
        f"unknown topology {s!r}: expected one of {', '.join(sorted(PRESETS))} or a .json/.toml file"
    )


def topology_to_string(topology: Topology) -> str:
    """Preset name when `topology` equals a preset, else its JSON text (the NPZ contract)."""
    preset = PRESETS.get(topology.name)
    return topology.name if preset == topology else topology.to_json()


# ---------------------------------------------------------------------------------------
# Presets
# ---------------------------------------------------------------------------------------

def _tree(name, spec, symmetric, max_speed_by_role, role, distal=None):
    joints = tuple(j for j, _ in spec)
    index = {j: i for i, j in enumerate(joints)}
    parents = tuple(-1 if p is None else index[p] for _, p in spec)
    speed = tuple(max_speed_by_role[role(j)] for j in joints)
    return Topology(name, joints, parents, tuple(symmetric), distal, speed)


# Per-joint limits (m/s) on |x_t − p_t| · fps, the distance of an observation from its
# forward/backward second-order prediction (eq. 6–8) per frame: trust detection flags a joint
# farther than `limit · speed_scale / fps` from its prediction. Derived from the motion capture in
# ../shared/data/mocap (benchmarks/speed_limits.py, results/speed_limits.md): 1.5 × the 99.9th
# percentile of that deviation per body-part role, rounded up to 0.5 m/s. Sensor jitter alone
# reaches a fair part of these (white noise of σ = 1 cm gives 0.75 m/s std at 30 Hz), hence
# RefineConfig.speed_scale.
SPEED_LIMITS = {
    "torso": 1.5,
    "head": 1.5,
    "shoulder": 1.5,
    "elbow": 2.0,
    "wrist": 3.0,
    "hand": 3.0,
    "hip": 1.5,
    "knee": 3.0,
    "ankle": 3.5,
    "foot": 4.5,
}


def _role(name: str) -> str:
    n = name.lower().replace("_", "")
    for key, role in (
        ("handtip", "hand"), ("thumb", "hand"), ("fingertip", "hand"), ("hand", "hand"),
        ("wrist", "wrist"), ("elbow", "elbow"), ("shoulder", "shoulder"), ("clavicle", "shoulder"),
        ("collar", "shoulder"), ("foot", "foot"), ("toe", "foot"), ("ankle", "ankle"),
        ("knee", "knee"), ("hip", "hip"), ("head", "head"), ("nose", "head"), ("eye", "head"),
        ("ear", "head"), ("neck", "head"),
    ):
        if key in n:
            return role
    return "torso"


_KINECT_V2 = [
    ("SpineBase", None), ("SpineMid", "SpineBase"), ("Neck", "SpineShoulder"), ("Head", "Neck"),
    ("ShoulderLeft", "SpineShoulder"), ("ElbowLeft", "ShoulderLeft"), ("WristLeft", "ElbowLeft"),
    ("HandLeft", "WristLeft"), ("ShoulderRight", "SpineShoulder"), ("ElbowRight", "ShoulderRight"),
    ("WristRight", "ElbowRight"), ("HandRight", "WristRight"), ("HipLeft", "SpineBase"),
    ("KneeLeft", "HipLeft"), ("AnkleLeft", "KneeLeft"), ("FootLeft", "AnkleLeft"),
    ("HipRight", "SpineBase"), ("KneeRight", "HipRight"), ("AnkleRight", "KneeRight"),
    ("FootRight", "AnkleRight"), ("SpineShoulder", "SpineMid"), ("HandTipLeft", "HandLeft"),
    ("ThumbLeft", "WristLeft"), ("HandTipRight", "HandRight"), ("ThumbRight", "WristRight"),
]
_KINECT_V2_SYM = [
    ("ShoulderLeft", "ShoulderRight"), ("ElbowLeft", "ElbowRight"), ("WristLeft", "WristRight"),
    ("HandLeft", "HandRight"), ("HipLeft", "HipRight"), ("KneeLeft", "KneeRight"),
    ("AnkleLeft", "AnkleRight"), ("FootLeft", "FootRight"), ("HandTipLeft", "HandTipRight"),
    ("ThumbLeft", "ThumbRight"),
]

_KINECT_V1 = [
    ("HipCenter", None), ("Spine", "HipCenter"), ("ShoulderCenter", "Spine"), ("Head", "ShoulderCenter"),
    ("ShoulderLeft", "ShoulderCenter"), ("ElbowLeft", "ShoulderLeft"), ("WristLeft", "ElbowLeft"),
    ("HandLeft", "WristLeft"), ("ShoulderRight", "ShoulderCenter"), ("ElbowRight", "ShoulderRight"),
    ("WristRight", "ElbowRight"), ("HandRight", "WristRight"), ("HipLeft", "HipCenter"),
    ("KneeLeft", "HipLeft"), ("AnkleLeft", "KneeLeft"), ("FootLeft", "AnkleLeft"),
    ("HipRight", "HipCenter"), ("KneeRight", "HipRight"), ("AnkleRight", "KneeRight"),
    ("FootRight", "AnkleRight"),
]
_KINECT_V1_SYM = _KINECT_V2_SYM[:8]

_AZURE = [
    ("PELVIS", None), ("SPINE_NAVEL", "PELVIS"), ("SPINE_CHEST", "SPINE_NAVEL"), ("NECK", "SPINE_CHEST"),
    ("CLAVICLE_LEFT", "SPINE_CHEST"), ("SHOULDER_LEFT", "CLAVICLE_LEFT"), ("ELBOW_LEFT", "SHOULDER_LEFT"),
    ("WRIST_LEFT", "ELBOW_LEFT"), ("HAND_LEFT", "WRIST_LEFT"), ("HANDTIP_LEFT", "HAND_LEFT"),
    ("THUMB_LEFT", "WRIST_LEFT"), ("CLAVICLE_RIGHT", "SPINE_CHEST"), ("SHOULDER_RIGHT", "CLAVICLE_RIGHT"),
    ("ELBOW_RIGHT", "SHOULDER_RIGHT"), ("WRIST_RIGHT", "ELBOW_RIGHT"), ("HAND_RIGHT", "WRIST_RIGHT"),
    ("HANDTIP_RIGHT", "HAND_RIGHT"), ("THUMB_RIGHT", "WRIST_RIGHT"), ("HIP_LEFT", "PELVIS"),
    ("KNEE_LEFT", "HIP_LEFT"), ("ANKLE_LEFT", "KNEE_LEFT"), ("FOOT_LEFT", "ANKLE_LEFT"),
    ("HIP_RIGHT", "PELVIS"), ("KNEE_RIGHT", "HIP_RIGHT"), ("ANKLE_RIGHT", "KNEE_RIGHT"),
    ("FOOT_RIGHT", "ANKLE_RIGHT"), ("HEAD", "NECK"), ("NOSE", "HEAD"), ("EYE_LEFT", "HEAD"),
    ("EAR_LEFT", "HEAD"), ("EYE_RIGHT", "HEAD"), ("EAR_RIGHT", "HEAD"),
]
_AZURE_SYM = [
    (f"{a}_LEFT", f"{a}_RIGHT")
    for a in ("CLAVICLE", "SHOULDER", "ELBOW", "WRIST", "HAND", "HANDTIP", "THUMB", "HIP", "KNEE",
              "ANKLE", "FOOT", "EYE", "EAR")
]

# NuiTrack SDK joints without the "not used" fingertips and feet (the paper's Fig. 5: 20 joints).
# Collars sit at the neck base in NuiTrack, so they hang from the torso like the neck does.
_NUITRACK = [
    ("Waist", None), ("Torso", "Waist"), ("Neck", "Torso"), ("Head", "Neck"),
    ("LeftCollar", "Torso"), ("LeftShoulder", "LeftCollar"), ("LeftElbow", "LeftShoulder"),
    ("LeftWrist", "LeftElbow"), ("LeftHand", "LeftWrist"),
    ("RightCollar", "Torso"), ("RightShoulder", "RightCollar"), ("RightElbow", "RightShoulder"),
    ("RightWrist", "RightElbow"), ("RightHand", "RightWrist"),
    ("LeftHip", "Waist"), ("LeftKnee", "LeftHip"), ("LeftAnkle", "LeftKnee"),
    ("RightHip", "Waist"), ("RightKnee", "RightHip"), ("RightAnkle", "RightKnee"),
]
_NUITRACK_SYM = [
    (f"Left{a}", f"Right{a}")
    for a in ("Collar", "Shoulder", "Elbow", "Wrist", "Hand", "Hip", "Knee", "Ankle")
]

KINECT_V2 = _tree("kinect_v2", _KINECT_V2, _KINECT_V2_SYM, SPEED_LIMITS, _role)
KINECT_V2_21 = KINECT_V2.subset(KINECT_V2.joints[:21], name="kinect_v2_21")
KINECT_V1 = _tree("kinect_v1", _KINECT_V1, _KINECT_V1_SYM, SPEED_LIMITS, _role)
AZURE_KINECT = _tree("azure_kinect", _AZURE, _AZURE_SYM, SPEED_LIMITS, _role)
NUITRACK = _tree("nuitrack", _NUITRACK, _NUITRACK_SYM, SPEED_LIMITS, _role)

PRESETS: dict[str, Topology] = {
    t.name: t for t in (KINECT_V2, KINECT_V2_21, KINECT_V1, AZURE_KINECT, NUITRACK)
}
