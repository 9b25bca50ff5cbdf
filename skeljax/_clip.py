"""The data model: a `Clip` is one body track of one recording."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ._topology import Topology, get_topology

NOT_TRACKED, INFERRED, TRACKED = 0, 1, 2


@dataclasses.dataclass(frozen=True, eq=False)
class Clip:
    """One body track: joint positions over time, with tracking states.

    **Fields:**

    - `positions`: float `[frames, joints, 3]`, metres, camera coordinates with the optical axis
      as +z (Kinect v2 convention: x, y up, z away from the camera). Missing joints are NaN.
    - `states`: int8 `[frames, joints]`: 0 not tracked, 1 inferred, 2 tracked. NaN joints are 0.
    - `topology`: the joint graph (`Topology`).
    - `fps`: frames per second.
    - `timestamps`: optional float `[frames]`, seconds.
    - `confidence`: optional raw per-joint confidence of the source `[frames, joints]`
      (e.g. k4abt's 0–3 levels), kept alongside the mapped `states`.
    - `body_id`: the source's identifier of this body track, if any.
    - `source`: where the clip came from (a path), for messages.
    - `bone_lengths`: optional `[bones]` metres (set on refined clips).
    - `reliable`: optional bool `[frames, joints]` trust flags (set on refined clips).
    - `swapped`: optional bool `[frames, joints]`, joint-frames whose observation was taken from
      the left/right mirror partner (a repaired swap; set on refined clips).
    """

    positions: np.ndarray
    states: np.ndarray | None = None
    topology: Topology | str = "kinect_v2"
    fps: float = 30.0
    timestamps: np.ndarray | None = None
    confidence: np.ndarray | None = None
    body_id: Any = None
    source: str | None = None
    bone_lengths: np.ndarray | None = None
    reliable: np.ndarray | None = None
    swapped: np.ndarray | None = None

    def __post_init__(self):
        topology = get_topology(self.topology)
        object.__setattr__(self, "topology", topology)
        pos = np.asarray(self.positions)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise ValueError(f"positions must be [frames, joints, 3], got shape {pos.shape}")
        if not np.issubdtype(pos.dtype, np.floating):
            pos = pos.astype(np.float64)
        if pos.shape[1] != topology.n_joints:
            raise ValueError(
                f"positions have {pos.shape[1]} joints but topology {topology.name!r} has {topology.n_joints}"
            )
        if self.states is None:
            states = np.full(pos.shape[:2], TRACKED, dtype=np.int8)
        else:
            states = np.asarray(self.states)
            if states.shape != pos.shape[:2]:
                raise ValueError(f"states must be [frames, joints] = {pos.shape[:2]}, got {states.shape}")
            if states.size and (states.min() < 0 or states.max() > 2):
                raise ValueError("states must be 0 (not tracked), 1 (inferred) or 2 (tracked)")
            states = states.astype(np.int8)
        missing = ~np.isfinite(pos).all(axis=-1)
        if missing.any():
            pos = pos.copy()
            pos[missing] = np.nan
            states = np.where(missing, np.int8(NOT_TRACKED), states)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "states", states)
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps}")
        object.__setattr__(self, "fps", float(self.fps))
        for name, shape in (
            ("timestamps", pos.shape[:1]),
            ("confidence", pos.shape[:2]),
            ("bone_lengths", (topology.n_bones,)),
            ("reliable", pos.shape[:2]),
            ("swapped", pos.shape[:2]),
        ):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value)
                if value.shape != shape:
                    raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
                object.__setattr__(self, name, value)

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def n_joints(self) -> int:
        return self.positions.shape[1]

    @property
    def times(self) -> np.ndarray:
        """Timestamps in seconds, or `frame / fps` when the source had none."""
        if self.timestamps is not None:
            return self.timestamps
        return np.arange(self.n_frames) / self.fps

    def replace(self, **changes) -> Clip:
        return dataclasses.replace(self, **changes)

    def frames(self, sl: slice) -> Clip:
        """A clip of the frames `sl` (per-frame fields sliced, per-clip fields kept)."""
        def cut(a):
            return None if a is None else a[sl]
        return self.replace(
            positions=self.positions[sl], states=self.states[sl], timestamps=cut(self.timestamps),
            confidence=cut(self.confidence), reliable=cut(self.reliable), swapped=cut(self.swapped),
        )

    def to_topology(self, target: Topology | str) -> Clip:
        """The clip reduced to `target`'s joints, matched by name (e.g. `kinect_v2` → `kinect_v2_21`)."""
        target = get_topology(target)
        idx = self.topology.reduction_to(target)
        def take(a):
            return None if a is None else a[:, idx]
        return self.replace(
            positions=self.positions[:, idx], states=self.states[:, idx], topology=target,
            confidence=take(self.confidence), reliable=take(self.reliable), swapped=take(self.swapped),
            bone_lengths=None,
        )

    def bone_length_series(self) -> np.ndarray:
        """Observed bone lengths `[frames, bones]` in metres (NaN where a joint is missing)."""
        bones = np.array(self.topology.bones, dtype=np.intp).reshape(-1, 2)
        d = self.positions[:, bones[:, 1]] - self.positions[:, bones[:, 0]]
        return np.linalg.norm(d, axis=-1)
