"""The host (numpy) halves of a refinement: clips padded into the arrays a compiled program
takes, and a program's outputs unpacked into a `Refined`. No JAX here, so that the CLI's warm
path (`skeljax._cli._lean`) shares them with `refine` without importing JAX's solver stack."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ._clip import Clip
from ._swap_groups import swap_counts
from ._topology import Topology


# The smallest default bucket: clips shorter than this share one shape.
MIN_BUCKET = 16
# `refine` pads a clip to its default bucket up to this many frames; a longer clip is solved at its
# own length (padding a 54 000-frame clip to 65 536 would add a fifth to its memory and time,
# while a compilation is small beside its solve).
MAX_PADDED_REFINE = 8192


def default_bucket(n_frames: int) -> int:
    """The default padded length of a clip of `n_frames` frames.

    Buckets are `2^k` and `3·2^(k−1)` (16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, …):
    at most a third of a bucket is padding (≈ 15 % on average over NTU-like lengths of 30–300
    frames) while the number of shapes, hence of compilations, grows only with the logarithm of
    the longest clip (five buckets cover 30–300 frames).
    """
    n = max(int(n_frames), 1)
    if n <= MIN_BUCKET:
        return MIN_BUCKET
    k = math.ceil(math.log2(n))
    low = 3 * 2 ** (k - 2)  # 3·2^(k−2) lies between 2^(k−1) and 2^k
    return low if n <= low else 2**k


def refine_length(n_frames: int) -> int:
    """The padded length `refine` solves a clip of `n_frames` frames at: its default bucket, so
    that clips of many lengths share a few compiled programs, up to `MAX_PADDED_REFINE` frames;
    beyond, its own length."""
    return default_bucket(n_frames) if n_frames <= MAX_PADDED_REFINE else int(n_frames)


def padded_fields(clips: Sequence[Clip], length: int, dtype: np.dtype) -> dict[str, np.ndarray]:
    """The fields of `ClipArrays` (in its field order) for `clips` (one topology) stacked and padded
    to `length` frames in float `dtype`: `positions` `[clips, length, joints, 3]` metres (0 where
    missing), `valid`, `states` (int8), `frame_mask` `[clips, length]`, `fps` `[clips]`,
    `speed_limits` `[clips, joints]` m/s. Padded frames are invalid, at 0, state 0."""
    topo = clips[0].topology
    b, j = len(clips), topo.n_joints
    positions = np.zeros((b, length, j, 3), dtype)
    valid = np.zeros((b, length, j), bool)
    states = np.zeros((b, length, j), np.int8)
    frame_mask = np.zeros((b, length), bool)
    for i, clip in enumerate(clips):
        if clip.topology != topo:
            raise ValueError("pad_clips: every clip of a bucket must have the same topology")
        n = clip.n_frames
        if n > length:
            raise ValueError(f"pad_clips: a clip of {n} frames does not fit in {length}")
        pos = np.asarray(clip.positions, dtype=np.float64)
        ok = np.isfinite(pos).all(axis=-1)
        positions[i, :n] = np.where(ok[..., None], pos, 0.0)
        valid[i, :n] = ok
        states[i, :n] = clip.states
        frame_mask[i, :n] = True
    return {
        "positions": positions,
        "valid": valid,
        "states": states,
        "frame_mask": frame_mask,
        "fps": np.asarray([c.fps for c in clips], dtype),
        "speed_limits": np.tile(np.asarray(topo.speed_limits, dtype), (b, 1)),
    }


@dataclasses.dataclass(frozen=True, eq=False)
class Refined:
    """The result of `refine`.

    **Fields:**

    - `clip`: the refined `Clip` (positions in metres; `bone_lengths` and `reliable` set).
    - `positions`: `[frames, joints, 3]` refined positions (m).
    - `bone_lengths`: `[bones]` final lengths (m); `group_lengths`: `[groups]` (the mean over each
      group's bones: symmetric bones share one length under `SymmetricBoneLengthTerm`).
    - `reference_lengths`: `[groups]` eq. 1–5 estimates (m).
    - `reliable`: bool `[frames, joints]` trust flags; `obs_weight` (w), `pred_weight` (u):
      `[frames, joints]`; `prediction`: `[frames, joints, 3]` (eq. 8).
    - `steps`, `converged`, `energy_initial`, `energy_final`, `seconds` (wall time of the call).
    - `term_values`: each term's final weighted value, by name.
    - `swapped`: bool `[frames, joints]`, joint-frames whose observation was taken from the
      mirror partner by the swap repair (all False without it); `swap_counts`: frames repaired
      per group (`"arms"`, `"legs"`, …, and `"body"` for whole-body flips).
    - `linear_steps`: CG iterations, each one Hessian(-model)–vector product: `GaussNewtonCG`'s, or
      the Newton finish of `ResolvedLBFGS` where it was taken (0 for the other solvers).
    """

    clip: Clip
    positions: np.ndarray
    bone_lengths: np.ndarray
    group_lengths: np.ndarray
    reference_lengths: np.ndarray
    reliable: np.ndarray
    obs_weight: np.ndarray
    pred_weight: np.ndarray
    prediction: np.ndarray
    steps: int
    converged: bool
    energy_initial: float
    energy_final: float
    seconds: float
    term_values: dict[str, float] = dataclasses.field(default_factory=dict)
    swapped: np.ndarray | None = None
    linear_steps: int = 0

    @property
    def swap_counts(self) -> dict[str, int]:
        return swap_counts(np.zeros(self.reliable.shape, bool) if self.swapped is None else self.swapped,
                           self.clip.topology)


def _group_means(bone_lengths: np.ndarray, topology: Topology) -> np.ndarray:
    group = np.asarray(topology.bone_group, dtype=np.intp)
    num = np.bincount(group, weights=bone_lengths, minlength=topology.n_groups)
    return num / np.maximum(np.bincount(group, minlength=topology.n_groups), 1)


def unpack(clip: Clip, out: Any, n_frames: int | None = None, seconds: float = float("nan")) -> Refined:
    """Numpy `Refined` from array outputs (cut to `n_frames` when padded): `out` is a
    `RefinedArrays`, or any tree with its attributes (`skeljax._cli._lean` rebuilds one from a
    stored program's flat outputs)."""
    n = clip.n_frames if n_frames is None else n_frames
    topo = clip.topology
    positions = np.asarray(out.solution.y[0], dtype=np.float64)[:n]
    bone_lengths = np.asarray(out.solution.bone_lengths, dtype=np.float64)
    reliable = np.asarray(out.prepared.reliable)[:n]
    swapped = (np.zeros(reliable.shape, bool) if out.prepared.swapped is None
               else np.asarray(out.prepared.swapped, dtype=bool)[:n])
    # The sensor's states are kept; `reliable` and `swapped` hold skeljax's own verdicts.
    refined_clip = clip.replace(positions=positions, bone_lengths=bone_lengths, reliable=reliable, swapped=swapped)
    return Refined(
        clip=refined_clip,
        positions=positions,
        bone_lengths=bone_lengths,
        group_lengths=_group_means(bone_lengths, topo),
        reference_lengths=np.asarray(out.prepared.reference_lengths, dtype=np.float64),
        reliable=reliable,
        obs_weight=np.asarray(out.prepared.data.obs_weight)[:n],
        pred_weight=np.asarray(out.prepared.data.pred_weight)[:n],
        prediction=np.asarray(out.prepared.prediction)[:n],
        steps=int(out.solution.steps),
        converged=bool(out.solution.converged),
        energy_initial=float(out.solution.energy_initial),
        energy_final=float(out.solution.energy_final),
        seconds=seconds,
        term_values={k: float(v) for k, v in out.solution.term_values.items()},
        swapped=swapped,
        linear_steps=int(out.solution.linear_steps),
    )
