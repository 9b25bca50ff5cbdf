"""Criteria: what a grid point is scored by. The base (`AbstractCriterion`: what to refine, which
additive statistics of the solved `Lanes` it needs, how they make its value), the distance
criteria (`GroundTruthError`, the holdouts `PointHoldout` and `BlockHoldout` with the
observations they hide) and the report-only ones (`BoneVariance`, `EnergyPerFrame`). The
influence criteria are in `_influence`, the bracket in `_bracket`.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar

import equinox as eqx
import numpy as np

from .._clip import NOT_TRACKED, TRACKED, Clip
from .._topology import Topology
from ._pick import AbstractPickRule, MinimumPick, SignificancePick


DEFAULT_HOLDOUT_FRACTION = 0.1


# Time windows per clip: the units over which a distance criterion's standard error is estimated.
WINDOWS = 4


def hide_observations(clip: Clip, fraction: float = DEFAULT_HOLDOUT_FRACTION, seed: int = 0) -> tuple[Clip, np.ndarray]:
    """Hide a seeded random subset of a clip's tracked observations (for the `"holdout"` criterion).

    **Arguments:**

    - `clip`: the clip.
    - `fraction`: the share of the tracked (state 2, finite) joint-frames to hide, in (0, 1).
    - `seed`: seeds `numpy.random.default_rng`; the same seed hides the same joint-frames.

    **Returns:** `(hidden_clip, mask)`: the clip with those joints set missing (NaN, state 0) and a
    bool `[frames, joints]` mask of the hidden joint-frames (at least one when any is tracked).
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"holdout fraction must be in (0, 1), got {fraction}")
    pos = np.asarray(clip.positions)
    candidates = np.flatnonzero(((clip.states == TRACKED) & np.isfinite(pos).all(axis=-1)).ravel())
    mask = np.zeros(clip.states.shape, bool)
    if candidates.size:
        rng = np.random.default_rng(seed)
        k = max(1, round(fraction * candidates.size))
        mask.ravel()[rng.choice(candidates, size=k, replace=False)] = True
    positions = pos.copy()
    positions[mask] = np.nan
    states = np.where(mask, np.int8(NOT_TRACKED), clip.states)
    return clip.replace(positions=positions, states=states), mask


def hide_blocks(clip: Clip, fraction: float = DEFAULT_HOLDOUT_FRACTION, block: int = 10,
                seed: int = 0) -> tuple[Clip, np.ndarray]:
    """Hide seeded random blocks of `block` consecutive frames of single joints (for `BlockHoldout`).

    **Arguments:**

    - `clip`: the clip.
    - `fraction`: about this share of the tracked (state 2, finite) joint-frames is hidden, in (0, 1).
    - `block`: frames per block (a block near the clip's end is cut there).
    - `seed`: seeds `numpy.random.default_rng`.

    **Returns:** `(hidden_clip, mask)` as `hide_observations`: only tracked joint-frames are hidden
    (at least one when any is tracked).
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"holdout fraction must be in (0, 1), got {fraction}")
    if block < 1:
        raise ValueError(f"holdout block must be ≥ 1 frame, got {block}")
    pos = np.asarray(clip.positions)
    tracked = (clip.states == TRACKED) & np.isfinite(pos).all(axis=-1)
    n_frames, n_joints = tracked.shape
    mask = np.zeros(tracked.shape, bool)
    goal = max(1, round(fraction * tracked.sum()))
    rng = np.random.default_rng(seed)
    starts = rng.permutation(n_frames * n_joints)  # every (start frame, joint) at most once
    for s in starts:
        if mask.sum() >= goal:
            break
        t, j = divmod(int(s), n_joints)
        mask[t : t + block, j] |= tracked[t : t + block, j]
    positions = pos.copy()
    positions[mask] = np.nan
    states = np.where(mask, np.int8(NOT_TRACKED), clip.states)
    return clip.replace(positions=positions, states=states), mask


@dataclasses.dataclass(frozen=True, eq=False)
class Scored:
    """What a criterion refines for one clip and what it scores the refined joints against.

    **Fields:** `input` (the clip to refine; a holdout hides some of its observations), `target`
    (`[frames, joints, 3]` metres, or None) and `mask` (bool `[frames, joints]`: the joint-frames
    scored, or None).
    """

    input: Clip
    target: np.ndarray | None = None
    mask: np.ndarray | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Lanes:
    """Solved lanes (one per (grid point, clip) pair), numpy, padded frames, leading lane axis `L`.

    **Fields:** `positions` (refined joints `[L, frames, joints, 3]`, m), `observed` (the input
    observations, 0 where missing), `valid` (finite observation on a real frame), `reliable`
    (`prepare`'s trusted joint-frames, `[L, frames, joints]`), `frame_mask` (`[L, frames]`),
    `energy` (`[L]`, eq. 9 at the solution), `divergence` (`[L, frames, joints]`: the Hutchinson
    estimate `mean_probes Σ_xyz z ⊙ (∂x̂/∂y) z` of each joint-frame's diagonal block of the influence
    matrix, or None when no criterion asked for probes), `target`, `mask` (the criterion's,
    padded with zeros / False), `topology`.
    """

    positions: np.ndarray
    observed: np.ndarray
    valid: np.ndarray
    reliable: np.ndarray
    frame_mask: np.ndarray
    energy: np.ndarray
    divergence: np.ndarray | None
    target: np.ndarray
    mask: np.ndarray
    topology: Topology


class AbstractCriterion(eqx.Module):
    """A score of a refinement, lower is better, computed per clip and pooled over clips.

    A criterion says what to refine (`scored`: a holdout hides observations), which statistics of
    the solved lanes it needs (`statistics`: additive over clips, so pooling sums them) and how they
    make its value (`value`). Criteria with equal `share_key()` reuse each other's solves.
    `selects` is False for criteria that are monotone in the weights (report-only: no `best`).
    """

    name: ClassVar[str]
    selects: ClassVar[bool] = True
    needs_references: ClassVar[bool] = False
    # Display: values in metres are printed in mm.
    unit: ClassVar[str] = "m"

    def scored(self, clip: Clip, reference: np.ndarray | None, index: int, seed: int) -> Scored:
        """What to refine for clip `index` and what to score it against (default: the clip itself)."""
        return Scored(clip)

    def share_key(self) -> tuple | None:
        """Criteria with equal keys refine the same inputs; None: reuse the selecting criterion's."""
        return ("observed",)

    def probes(self) -> int:
        """Hutchinson probes of the influence matrix the criterion needs (0: none)."""
        return 0

    @abc.abstractmethod
    def statistics(self, lanes: Lanes) -> np.ndarray:
        """Per-lane statistics `[L, k]`, additive over clips."""

    @abc.abstractmethod
    def value(self, stats: np.ndarray) -> Any:
        """The criterion from statistics `[..., k]` (one clip's, or summed over clips): `[...]`."""

    def baseline(self, scored: Sequence[Scored]) -> float | None:
        """The raw input's value (no refinement), where it is defined; None otherwise."""
        return None

    def units(self, stats: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The criterion split into units (`[..., U]` numerators and denominators from statistics
        `[..., k]`: the value is `Σ num / Σ den`), whose spread gives the standard error a
        `SignificancePick` needs; None: no such split (the rule then takes clips as units)."""
        return None

    def default_pick(self) -> AbstractPickRule:
        """The pick rule `weight_grid` applies without one given: `SignificancePick` for an
        estimate of the error (its noise should not move the pick off the config's weights)."""
        return SignificancePick()


class AbstractDistanceCriterion(AbstractCriterion):
    """Mean distance (m) between the refined joints and a target on a mask of joint-frames.
    Differentiable through the solve: `tune` and `criterion_and_grad` take these.

    Statistics per lane: the distance sum and count; then the same in each of `WINDOWS` equal
    time windows of the clip's real frames (the units of `units`), then per joint (interleaved
    sum, count: `[2 + 2·WINDOWS + 2·joints]`)."""

    def statistics(self, lanes: Lanes) -> np.ndarray:
        d = np.where(lanes.mask, np.linalg.norm(lanes.positions - lanes.target, axis=-1), 0.0)
        n_real = np.maximum(lanes.frame_mask.sum(axis=1), 1)  # real frames come first
        window = np.minimum(np.arange(d.shape[1])[None, :] * WINDOWS // n_real[:, None], WINDOWS - 1)
        onehot = (window[..., None] == np.arange(WINDOWS)).astype(np.float64)  # [L, frames, W]
        per_window = np.stack([np.einsum("lfj,lfw->lw", d, onehot),
                               np.einsum("lfj,lfw->lw", lanes.mask.astype(np.float64), onehot)], axis=-1)
        per_joint = np.stack([d.sum(axis=1), lanes.mask.sum(axis=1)], axis=-1)
        total = np.stack([d.sum(axis=(1, 2)), lanes.mask.sum(axis=(1, 2))], axis=-1)
        return np.concatenate([total, per_window.reshape(d.shape[0], -1), per_joint.reshape(d.shape[0], -1)],
                              axis=-1)

    def units(self, stats):
        w = stats[..., 2 : 2 + 2 * WINDOWS]
        return w[..., 0::2], w[..., 1::2]

    def joint_units(self, stats):
        """As `units`, with each joint of each clip as a unit (they share the clip's motion and noise)."""
        j = stats[..., 2 + 2 * WINDOWS :]
        return j[..., 0::2], j[..., 1::2]

    def value(self, stats: np.ndarray) -> Any:
        with np.errstate(invalid="ignore", divide="ignore"):
            return stats[..., 0] / stats[..., 1]


class GroundTruthError(AbstractDistanceCriterion):
    """`"mpjpe"`: mean per-joint position error (m) against ground-truth references (NaN where
    unknown). The quantity one wants small; use it whenever ground truth exists."""

    name: ClassVar[str] = "mpjpe"
    needs_references: ClassVar[bool] = True

    def default_pick(self):
        return MinimumPick()  # the error itself, not an estimate: its minimum is the answer

    def scored(self, clip, reference, index, seed):
        if reference is None:
            raise ValueError("criterion 'mpjpe' needs references (ground-truth positions per clip)")
        return Scored(clip, reference, np.isfinite(reference).all(axis=-1))

    def baseline(self, scored):
        d = [np.linalg.norm(np.asarray(s.input.positions, np.float64) - s.target, axis=-1)[s.mask] for s in scored]
        d = np.concatenate(d)
        d = d[np.isfinite(d)]
        return float(d.mean()) if d.size else None


class PointHoldout(AbstractDistanceCriterion):
    """`"holdout"`: hide a seeded random `fraction` of the tracked joint-frames (single joints in
    single frames), refine, and score the mean distance (m) to the hidden observations. Measures how
    well one missing frame is interpolated, which favours the least smoothing: kept for
    comparison, not the default (benchmarks/results/lambda_selection.md)."""

    fraction: float = DEFAULT_HOLDOUT_FRACTION
    name: ClassVar[str] = "holdout"

    def __check_init__(self):
        if not 0.0 < self.fraction < 1.0:
            raise ValueError(f"holdout fraction must be in (0, 1), got {self.fraction}")

    def scored(self, clip, reference, index, seed):
        hidden, mask = hide_observations(clip, self.fraction, seed + index)
        return Scored(hidden, np.asarray(clip.positions, dtype=np.float64), mask)

    def share_key(self):
        return ("holdout", self.fraction)


class BlockHoldout(AbstractDistanceCriterion):
    """`"block_holdout"`: hide seeded random blocks of `block` consecutive frames of one joint (in
    all, about `fraction` of the tracked joint-frames), refine, and score the mean distance (m) to
    the hidden observations. Blocks longer than the sensor noise's correlation time (≈ 3 frames
    for Kinect) keep the hidden noise independent of what the refinement saw."""

    fraction: float = DEFAULT_HOLDOUT_FRACTION
    block: int = 10
    name: ClassVar[str] = "block_holdout"

    def __check_init__(self):
        if not 0.0 < self.fraction < 1.0:
            raise ValueError(f"holdout fraction must be in (0, 1), got {self.fraction}")
        if not self.block >= 1:
            raise ValueError(f"holdout block must be ≥ 1 frame, got {self.block}")

    def scored(self, clip, reference, index, seed):
        hidden, mask = hide_blocks(clip, self.fraction, self.block, seed + index)
        return Scored(hidden, np.asarray(clip.positions, dtype=np.float64), mask)

    def share_key(self):
        return ("block_holdout", self.fraction, self.block)


class _AbstractReportCriterion(AbstractCriterion):
    """Report only (`selects` False): one number per lane (`_per_lane`), averaged over clips,
    computed on whatever the selecting criterion refines (no solves of its own)."""

    selects: ClassVar[bool] = False

    def share_key(self):
        return None

    @abc.abstractmethod
    def _per_lane(self, lanes: Lanes) -> np.ndarray:
        """The number per lane, `[L]`."""

    def statistics(self, lanes):
        return np.stack([self._per_lane(lanes), np.ones(lanes.positions.shape[0])], axis=-1)

    def value(self, stats):
        return stats[..., 0] / stats[..., 1]


class BoneVariance(_AbstractReportCriterion):
    """`"bone_variance"` (report only): the paper's Fig. 11 number, the sum over bones of the
    variance over frames of the refined bone length (m²), averaged over clips. It falls as λ2/λ1
    grows (rigid bones), so minimising it always picks the largest ratio."""

    name: ClassVar[str] = "bone_variance"
    unit: ClassVar[str] = "m²"

    def _per_lane(self, lanes):
        return _bone_variance(lanes.positions, lanes.frame_mask, lanes.topology)


class EnergyPerFrame(_AbstractReportCriterion):
    """`"energy"` (report only): eq. 9 at the solution per frame, at the point's own weights. It
    scales with the weights: not comparable across grid points as a measure of quality."""

    name: ClassVar[str] = "energy"
    unit: ClassVar[str] = ""

    def _per_lane(self, lanes):
        return lanes.energy / lanes.frame_mask.sum(axis=1)


def _bone_variance(positions: np.ndarray, frame_mask: np.ndarray, topology: Topology) -> np.ndarray:
    """Sum over bones of the variance over real frames of the bone length (m²), per lane."""
    bones = np.asarray(topology.bones, dtype=np.intp).reshape(-1, 2)
    lengths = np.linalg.norm(positions[:, :, bones[:, 1]] - positions[:, :, bones[:, 0]], axis=-1)
    m = frame_mask[:, :, None].astype(float)
    n = np.maximum(m.sum(axis=1), 1.0)
    mean = (m * lengths).sum(axis=1) / n
    var = (m * (lengths - mean[:, None]) ** 2).sum(axis=1) / n
    return var.sum(axis=-1)
