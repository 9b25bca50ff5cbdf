"""Choosing the weights (λ2/λ1, λ_accel/λ1, any term's): batched grid search and gradient-based
tuning through the solve, with or without ground truth.

Both energy terms of eq. 9 are sums of squared lengths, so (with the acceleration penalty and
the damping held relative to λ1) the minimiser depends only on the weights relative to λ1:
scaling all of them together only rescales the energy. `ratio_grid` scans log-spaced λ2/λ1 at
the config's λ1, `weight_grid` any weights by name (`{"lambda2": …, "lambda_accel": …}`), `grid`
keeps the paper's 2-D (λ1, λ2) grid (λ1 = 0.2, λ2 = 8.25 was its outcome).

**Criteria** are classes (`AbstractCriterion`; lower is better); the string names are accepted too:

- `GroundTruthError` (`"mpjpe"`): mean per-joint position error (m) against ground-truth
  `references`. Use it whenever ground truth exists.
- `BlockHoldout` (`"block_holdout"`): hide
  blocks of 10 frames of single joints, score the refinement's distance to them; `PointHoldout`
  (`"holdout"`) hides single joint-frames instead (it rewards the least smoothing).
- `GCV` (`"gcv"`): generalised cross-validation, the residual to the trusted observations
  divided by `(1 − tr A / n)²`, with the trace of the influence matrix `A = ∂x̂/∂y` estimated by
  Hutchinson probes through the differentiable solve; `SURE` (`"sure"`): Stein's unbiased risk
  estimate with the same trace and a noise level estimated from the observations
  (`noise_variance`) or given, with `per_joint` each joint's own. Both assume white noise.
  `Discrepancy` (`"discrepancy"`): Morozov's principle, the strongest regularisation whose
  residual stays within the noise level.
- `Bracket` (`"bracket"`, the default of `skeljax search` without references): λ_accel from
  the minima of two criteria biased in opposite directions (`GCV` under-smooths, `BlockHoldout`
  over-smooths; `AbstractBracketLevel`: by default block holdout's level, shortened to GCV's
  where GCV agrees on the direction), λ2 by block holdout there.
- `BoneVariance` (`"bone_variance"`), `EnergyPerFrame` (`"energy"`): report only (`selects` is
  False): the first always falls with λ2/λ1, the second scales with the weights.

**Pick rules** (`AbstractPickRule`) choose the grid point from the criterion's values:
`MinimumPick` (the ground truth's) or `SignificancePick` (the ground-truth-free criteria's): stay
at the config's own weights unless some point is better by a one-sided paired t test over the
clips (at level `alpha`, 0.05), then take the minimum. A criterion's noise alone then does not
move the weights off a default that is already good.

How far each ground-truth-free criterion's pick lands from the ground-truth best, per severity:
`benchmarks/lambda_selection.py` (results in `benchmarks/results/lambda_selection.md`).

Everything a grid point needs is computed by one vmapped program per (topology, length bucket):
each lane is one (grid point, clip) pair, the config's array leaves batched with `with_weight`,
so a grid compiles once, not once per point (or one compiled solve per lane on CPU threads).

`tune` differentiates a distance criterion (`"mpjpe"`, `"holdout"`, `"block_holdout"`) with respect
to log weights through the solve (optimistix's implicit adjoint with matrix-free CG,
`skeljax._solve.implicit_adjoint`) and takes Adam steps on them; with `"block_holdout"` it needs no
ground truth; with `"bracket"` it follows the search's default rule (λ_accel by the bracket on a
coarse grid, the rest by gradient steps on block holdout, guarded by its significance pick).
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import math
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._batch import bucket_length, config_lanes, cpu_workers, solve_lanes, take_lane
from ._cache import enable_compilation_cache
from ._clip import NOT_TRACKED, TRACKED, Clip
from ._config import WEIGHT_ALIASES, RefineConfig
from ._dask import _apply_jax_flags, _completed, _distributed, _jax_flags, _NoWorkers, connected, worker_count
from ._errors import ClusterError, InputError, caller_stacklevel
from ._refine import ClipArrays, pad_clips, refine_arrays
from ._timegrid import to_time_grid
from ._topology import Topology
from ._trust import safe_norm

__all__ = [
    "CRITERIA",
    "DEFAULT_ACCEL_RATIOS",
    "DEFAULT_CRITERION",
    "DEFAULT_RATIOS",
    "DEFAULT_SEARCH_RATIOS",
    "GCV",
    "SURE",
    "AbstractBracketLevel",
    "AbstractCriterion",
    "AbstractDistanceCriterion",
    "AbstractInfluenceCriterion",
    "AbstractPickRule",
    "BlockHoldout",
    "BoneVariance",
    "Bracket",
    "Discrepancy",
    "EnergyPerFrame",
    "GridResult",
    "GroundTruthError",
    "Lanes",
    "MidpointLevel",
    "MinimumPick",
    "OverLevel",
    "OverUnlessStraddledLevel",
    "PointHoldout",
    "Scored",
    "SignificancePick",
    "StraddleLevel",
    "TuneResult",
    "as_criterion",
    "bracket_level",
    "criterion_and_grad",
    "grid",
    "grid_steps",
    "hide_blocks",
    "hide_observations",
    "noise_variance",
    "paired_standard_errors",
    "ratio_grid",
    "t_quantile",
    "tune",
    "weight_gradient",
    "weight_grid",
    "widened",
]

# Default λ2/λ1 ratios of `ratio_grid`: 13 log-spaced values from 1 to 1000 (the paper's 8.25/0.2 = 41.25
# lies inside).
DEFAULT_RATIOS = tuple(float(r) for r in np.geomspace(1.0, 1000.0, 13))
# Default λ2/λ1 ratios of `skeljax search` (with the λ_accel axis): 7 log-spaced values from 0.5 to 50,
# the default config's 5 in the middle. Up to 0.5.9 1 … 1000: its stiff points (λ2/λ1 ≥ 100, never a
# best on the benchmark sets) took about half the search's time; a best on the edge widens the grid.
DEFAULT_SEARCH_RATIOS = tuple(float(r) for r in np.geomspace(0.5, 50.0, 7))
# Default λ_accel/λ1 ratios of `skeljax search` (the default config has 1).
DEFAULT_ACCEL_RATIOS = tuple(float(r) for r in np.geomspace(0.25, 4.0, 5))
DEFAULT_HOLDOUT_FRACTION = 0.1
# The criterion `skeljax search` selects with when no ground truth is given
# (benchmarks/results/lambda_selection.md).
DEFAULT_CRITERION = "bracket"
# Time windows per clip: the units over which a distance criterion's standard error is estimated.
WINDOWS = 4


# ---------------------------------------------------------------------------------------
# Targets of the position criteria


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


def noise_variance(observed: np.ndarray, mask: np.ndarray, rho: float = 0.0) -> np.ndarray:
    """Robust estimate of the observation noise variance per coordinate (m²) of each lane, from the
    second differences over time of the masked observations: for white noise of variance σ²,
    `y(t+1) − 2y(t) + y(t−1)` has variance 6σ² (for AR(1) noise of lag-one correlation `rho`,
    `2(1 − ρ)(3 − ρ)σ²`), and the median of its square is 0.455 of that (χ² with one degree of
    freedom); the median ignores motion bursts and outliers.

    **Arguments:** `observed` `[lanes, frames, joints, 3]` (m), `mask` bool `[lanes, frames, joints]`,
    `rho` in (−1, 1) (0: white noise).

    **Returns:** `[lanes]` σ² (m²); NaN where fewer than three consecutive masked frames exist.
    """
    if not -1.0 < rho < 1.0:
        raise ValueError(f"rho is a lag-one correlation in (-1, 1), got {rho}")
    d2 = observed[:, 2:] - 2.0 * observed[:, 1:-1] + observed[:, :-2]
    ok = mask[:, 2:] & mask[:, 1:-1] & mask[:, :-2]
    out = np.full(observed.shape[0], np.nan)
    for k in range(observed.shape[0]):
        v = d2[k][ok[k]]
        if v.size:
            out[k] = float(np.median(v**2)) / (0.4549 * 2.0 * (1.0 - rho) * (3.0 - rho))
    return out


def _reference_positions(ref, clip: Clip, i: int) -> np.ndarray:
    pos = np.asarray(ref.positions if isinstance(ref, Clip) else ref, dtype=np.float64)
    if pos.shape != clip.positions.shape:
        raise ValueError(
            f"reference {i} has shape {pos.shape} but clip {i} has positions of shape {clip.positions.shape}"
        )
    return pos


def _pad_target(target: np.ndarray | None, mask: np.ndarray | None, length: int, n_joints: int):
    t = np.zeros((length, n_joints, 3))
    m = np.zeros((length, n_joints), bool)
    if target is not None:
        n = target.shape[0]
        t[:n] = np.where(mask[..., None], target, 0.0)
        m[:n] = mask
    return t, m


# ---------------------------------------------------------------------------------------
# Criteria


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


class AbstractInfluenceCriterion(AbstractCriterion):
    """A risk estimate from the residual to the observations and the trace of the influence matrix
    `A = ∂x̂/∂y` (the refinement's effective degrees of freedom), estimated with `probes`
    Rademacher probes through the differentiable solve (forward mode, implicit function theorem):
    `tr A ≈ mean_k z_kᵀ A z_k`. Scored on the trusted observations (`prepare`'s `reliable`), so
    detected outliers and occlusions do not enter the residual."""

    probes_: eqx.AbstractVar[int]

    def probes(self) -> int:
        return self.probes_

    def statistics(self, lanes: Lanes) -> np.ndarray:
        """`[L, 4 + 4·joints]`: the residual sum of squares (m²), the count of scored coordinates,
        the influence trace and `n σ²` over the trusted joint-frames, then the same per joint with
        each joint's own noise variance (`noise_variance` of that joint alone)."""
        m = lanes.reliable & lanes.valid
        r2 = ((lanes.positions - lanes.observed) ** 2).sum(axis=-1)
        rss_j = np.where(m, r2, 0.0).sum(axis=1)
        n_j = 3.0 * m.sum(axis=1)
        div_j = np.where(m, lanes.divergence, 0.0).sum(axis=1)
        n_lanes, n_joints = m.shape[0], m.shape[2]
        s2_j = noise_variance(lanes.observed.transpose(0, 2, 1, 3).reshape(n_lanes * n_joints, -1, 1, 3),
                              m.transpose(0, 2, 1).reshape(n_lanes * n_joints, -1, 1)).reshape(n_lanes, n_joints)
        s2_j = np.where(np.isfinite(s2_j), s2_j, self.noise_variance(lanes)[:, None])
        s2_j = self.per_joint_noise(lanes, s2_j)
        n = n_j.sum(axis=1)
        total = np.stack([rss_j.sum(axis=1), n, div_j.sum(axis=1), n * self.noise_variance(lanes)], axis=-1)
        per_joint = np.stack([rss_j, n_j, div_j, np.where(n_j > 0, n_j * s2_j, 0.0)], axis=-1)
        return np.concatenate([total, per_joint.reshape(n_lanes, -1)], axis=-1)

    def noise_variance(self, lanes: Lanes) -> np.ndarray:
        """Per-lane noise variance per coordinate (m²) that the criterion assumes."""
        return noise_variance(lanes.observed, lanes.reliable & lanes.valid)

    def per_joint_noise(self, lanes: Lanes, estimate: np.ndarray) -> np.ndarray:
        """`[L, joints]` noise variance per coordinate (m²) of each joint the criterion assumes
        (default `estimate`: each joint's own `noise_variance`, the lane's where it has none)."""
        return estimate

    @staticmethod
    def joint_sums(stats: np.ndarray) -> tuple[np.ndarray, ...]:
        """`(rss_j, n_j, div_j, nσ²_j)` `[..., joints]` from statistics `[..., 4 + 4·joints]`."""
        j = stats[..., 4:]
        return j[..., 0::4], j[..., 1::4], j[..., 2::4], j[..., 3::4]


class GCV(AbstractInfluenceCriterion):
    """`"gcv"`: generalised cross-validation, `(RSS/n) / (1 − tr A/n)²`, reported as the RMS joint
    distance `sqrt(3·GCV)` (m) (its floor is the noise level, not 0). Needs no noise level."""

    probes_: int = 2
    name: ClassVar[str] = "gcv"

    def value(self, stats):
        rss, n, div = stats[..., 0], stats[..., 1], stats[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(3.0 * (rss / n) / (1.0 - div / n) ** 2)


class AbstractNoiseLevelCriterion(AbstractInfluenceCriterion):
    """An influence criterion that needs the noise level: `sigma` (m, per coordinate) where given,
    else the estimate from the observations (`noise_variance`; per joint, each joint's own)."""

    sigma: eqx.AbstractVar[float | None]

    def noise_variance(self, lanes):
        if self.sigma is not None:
            return np.full(lanes.positions.shape[0], float(self.sigma) ** 2)
        return super().noise_variance(lanes)

    def per_joint_noise(self, lanes, estimate):
        return estimate if self.sigma is None else np.full_like(estimate, float(self.sigma) ** 2)


class SURE(AbstractNoiseLevelCriterion):
    """`"sure"`: Stein's unbiased risk estimate of the mean squared error to the truth,
    `(RSS − nσ² + 2σ² tr A)/n`, reported as the RMS joint error `sqrt(3·max(SURE, 0))` (m); σ is
    `sigma` (m, per coordinate) or estimated from the observations (`noise_variance`). With
    `per_joint`, each joint has its own σ_j (`noise_variance` of that joint; hands are noisier than
    the torso): `Σ_j (RSS_j − n_j σ_j² + 2 σ_j² tr A_j) / n`."""

    probes_: int = 2
    sigma: float | None = None
    per_joint: bool = False
    name: ClassVar[str] = "sure"

    def value(self, stats):
        if self.per_joint:  # heteroscedastic: Σ_j (RSS_j − n_j σ_j² + 2 σ_j² div_j) / n
            rss, n, div, ns2 = self.joint_sums(stats)
            with np.errstate(invalid="ignore", divide="ignore"):
                s2 = np.where(n > 0, ns2 / n, 0.0)
                risk = (rss - ns2 + 2.0 * s2 * div).sum(axis=-1) / n.sum(axis=-1)
                return np.sqrt(3.0 * np.maximum(risk, 0.0))
        rss, n, div, ns2 = stats[..., 0], stats[..., 1], stats[..., 2], stats[..., 3]
        with np.errstate(invalid="ignore", divide="ignore"):
            s2 = ns2 / n
            return np.sqrt(3.0 * np.maximum(rss / n - s2 + 2.0 * s2 * div / n, 0.0))

    def baseline(self, scored):
        return None


class Discrepancy(AbstractNoiseLevelCriterion):
    """`"discrepancy"`: Morozov's discrepancy principle: of the points whose mean squared residual
    to the trusted observations (m² per coordinate) stays within `tau` times the noise variance
    estimated from the data (`noise_variance`, or `sigma` m), the one with the fewest effective
    degrees of freedom `tr A / n` (the strongest regularisation; `tr A` from Hutchinson probes as
    in `GCV`; with `per_joint`, the noise
    level is each joint's own, as `SURE`'s). Value: `tr A / n` where admissible, else `1 + RSS / (n · tau · σ²)` (above every
    admissible value, and lower the nearer the residual is to the noise level): a rule, not an
    estimate of the error, so its pick is the minimum (`MinimumPick`)."""

    probes_: int = 2
    tau: float = 1.0
    sigma: float | None = None
    per_joint: bool = False
    name: ClassVar[str] = "discrepancy"
    unit: ClassVar[str] = ""

    def __check_init__(self):
        if not self.tau > 0.0:
            raise ValueError(f"discrepancy tau must be > 0, got {self.tau}")

    def default_pick(self):
        return MinimumPick()

    def value(self, stats):
        rss, n, div, ns2 = stats[..., 0], stats[..., 1], stats[..., 2], stats[..., 3]
        if self.per_joint:  # the noise level Σ_j n_j σ_j² of each joint's own σ_j
            ns2 = self.joint_sums(stats)[3].sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            excess = rss / (self.tau * ns2)
            return np.where(excess <= 1.0, div / n, 1.0 + excess)


class AbstractBracketLevel(eqx.Module):
    """How `Bracket` sets its weight's level from the grid indices of its two criteria's minima
    along that weight (`bracket_level`)."""

    @abc.abstractmethod
    def level(self, low: int, high: int, default: int) -> int:
        """The level's index from `low` (`under`'s minimum's index), `high` (`over`'s) and
        `default` (the config's)."""


def _mean_towards(low: int, high: int, default: int) -> int:
    mean = 0.5 * (low + high)
    return int(math.floor(mean) if mean > default else math.ceil(mean))


class MidpointLevel(AbstractBracketLevel):
    """The mean of the two indices, rounded towards the config's (the rule of 0.3.0)."""

    def level(self, low, high, default):
        return _mean_towards(low, high, default)


class StraddleLevel(AbstractBracketLevel):
    """The config's index when the two minima straddle it or one sits at it (read as bounds from
    opposite sides, the interval between them holds it); else the mean, rounded towards it."""

    def level(self, low, high, default):
        return int(default) if (low - default) * (high - default) <= 0 else _mean_towards(low, high, default)


class OverLevel(AbstractBracketLevel):
    """`over`'s index, unless `under`'s lies on the same side of the config's and nearer to it:
    then `under`'s (the bracket's end nearest the config's). `over` decides the direction; `under`
    only shortens a move that it agrees with."""

    def level(self, low, high, default):
        if (low - default) * (high - default) > 0 and abs(low - default) < abs(high - default):
            return int(low)
        return int(high)


class OverUnlessStraddledLevel(AbstractBracketLevel):
    """`OverLevel`, except that a move `under` contradicts is not taken: where the two minima lie
    on opposite sides of the config's index (neither at it), the config's. Each criterion is biased
    in its own direction; minima on opposite sides, in the reverse of those biases, bound nothing."""

    def level(self, low, high, default):
        if (low - default) * (high - default) < 0:
            return int(default)
        return OverLevel().level(low, high, default)


# `Bracket`'s rule for its weight's level (measured: benchmarks/results/lambda_selection*.md).
DEFAULT_BRACKET_LEVEL: AbstractBracketLevel = OverLevel()


def bracket_level(under: np.ndarray, over: np.ndarray, axis: int, default: int,
                  rule: AbstractBracketLevel | None = None) -> int:
    """The grid index along `axis` that `rule` (default `Bracket`'s default) sets from two
    criteria's minima (`under`'s and `over`'s values, grids of the same shape; NaN values are
    never minima) and `default` (the config's index)."""
    def at_min(v):
        v = np.asarray(v, dtype=np.float64)
        return int(np.unravel_index(int(np.argmin(np.where(np.isfinite(v), v, np.inf))), v.shape)[axis])

    rule = DEFAULT_BRACKET_LEVEL if rule is None else rule
    return rule.level(at_min(under), at_min(over), int(default))


class Bracket(AbstractCriterion):
    """`"bracket"`: `weight` (λ_accel) from two criteria biased in opposite directions, the
    others by one of them. On the benchmark clips the influence criteria (`under`, `GCV`) mostly
    under-smooth (they assume white noise; the jitter is temporally correlated) and hidden blocks
    (`over`, `BlockHoldout`) tend to over-smooth (they reward interpolating across a gap, not
    denoising the observed frames). `level` (an `AbstractBracketLevel`, from the two minima's grid
    indices along `weight`: `bracket_level`) sets the weight's level: `OverLevel` (default) takes
    `over`'s, shortened to `under`'s where that lies on the same side of the config's and nearer
    to it; `StraddleLevel` keeps the config's when the minima straddle it;
    `OverUnlessStraddledLevel`, `OverLevel`'s unless they lie on opposite sides of it;
    `MidpointLevel`, the rule of 0.3.0, their mean. Within that level the other weights are `over`'s pick (its
    `default_pick`, anchored at the config's weights there). Value: `over`'s at that level, NaN
    elsewhere. Needs both criteria's solves (with `GCV`: its Hutchinson probes); a grid without
    `weight` as an axis reduces it to `over`. A rule measured on the benchmark clips
    (benchmarks/results/lambda_selection*.md, README), not an estimate of the error."""

    under: AbstractCriterion = eqx.field(default_factory=lambda: GCV())
    over: AbstractCriterion = eqx.field(default_factory=lambda: BlockHoldout())
    weight: str = "lambda_accel"
    level: AbstractBracketLevel = eqx.field(default_factory=lambda: DEFAULT_BRACKET_LEVEL)
    name: ClassVar[str] = "bracket"

    def components(self) -> tuple[AbstractCriterion, AbstractCriterion]:
        """The criteria solved for it: `over` (the pick within the level) first, then `under`."""
        return self.over, self.under

    def share_key(self):
        return None

    def probes(self) -> int:
        """Its components' (it is solved as them)."""
        return max(c.probes() for c in self.components())

    def statistics(self, lanes):
        raise TypeError("Bracket has no statistics of its own: weight_grid combines its components' values")

    def value(self, stats):
        raise TypeError("Bracket has no statistics of its own: weight_grid combines its components' values")

    def default_pick(self):
        return self.over.default_pick()

    def combine(self, evaluated: dict, names: list[str], shape: tuple[int, ...], points: dict) -> dict:
        """`evaluated` (of `_evaluate`, over the grid's points then the config's) with this
        criterion's values, per-clip values and units added under its name."""
        n = int(np.prod(shape))
        over, under = self.over.name, self.under.name
        inside = np.ones(n + 1, bool)
        if self.weight in names and shape[names.index(self.weight)] > 1:
            axis = names.index(self.weight)
            w = np.asarray(points[self.weight], dtype=np.float64)
            levels = w[:n].reshape(shape)
            along = np.moveaxis(levels, axis, 0).reshape(shape[axis], -1)[:, 0]  # the axis's values
            default = int(np.argmin(np.abs(np.log(along) - math.log(w[n]))))
            j = bracket_level(evaluated["values"][under][:n].reshape(shape),
                              evaluated["values"][over][:n].reshape(shape), axis, default, self.level)
            inside[:n] = (np.indices(shape)[axis] == j).ravel()
        out = dict(evaluated)
        out["values"] = {**evaluated["values"], self.name: np.where(inside, evaluated["values"][over], np.nan)}
        out["per_clip"] = {**evaluated["per_clip"],
                           self.name: np.where(inside[:, None], evaluated["per_clip"][over], np.nan)}
        out["units"] = {**evaluated["units"], self.name: evaluated["units"][over]}
        out["baseline"] = {**evaluated["baseline"], self.name: None}
        return out


class BoneVariance(AbstractCriterion):
    """`"bone_variance"` (report only): the paper's Fig. 11 number, the sum over bones of the
    variance over frames of the refined bone length (m²), averaged over clips. It falls as λ2/λ1
    grows (rigid bones), so minimising it always picks the largest ratio."""

    name: ClassVar[str] = "bone_variance"
    selects: ClassVar[bool] = False
    unit: ClassVar[str] = "m²"

    def share_key(self):
        return None  # computed on whatever the selecting criterion refines (no solves of its own)

    def statistics(self, lanes):
        return np.stack([_bone_variance(lanes.positions, lanes.frame_mask, lanes.topology),
                         np.ones(lanes.positions.shape[0])], axis=-1)

    def value(self, stats):
        return stats[..., 0] / stats[..., 1]


class EnergyPerFrame(AbstractCriterion):
    """`"energy"` (report only): eq. 9 at the solution per frame, at the point's own weights. It
    scales with the weights: not comparable across grid points as a measure of quality."""

    name: ClassVar[str] = "energy"
    selects: ClassVar[bool] = False
    unit: ClassVar[str] = ""

    def share_key(self):
        return None  # computed on whatever the selecting criterion refines (no solves of its own)

    def statistics(self, lanes):
        return np.stack([lanes.energy / lanes.frame_mask.sum(axis=1), np.ones(lanes.positions.shape[0])], axis=-1)

    def value(self, stats):
        return stats[..., 0] / stats[..., 1]


# ---------------------------------------------------------------------------------------
# Pick rules


def paired_standard_errors(values: np.ndarray, num: np.ndarray, den: np.ndarray, reference: int) -> np.ndarray:
    """Standard error of `values[p] − values[reference]` from the spread over units, paired (the
    same units at every point): with `V = Σ num / Σ den`, unit `u`'s share of the difference is
    `r_u = (num_u(p) − V(p) den_u(p)) − (num_u(q) − V(q) den_u(q))` (q the reference; the ratio
    estimator's linearisation, `r_u = d_u − D·den_u` when the denominators agree), and
    `SE² = U/(U−1) Σ_u r_u² / (Σ_u den_u)²` over the `U` units that count at either point.

    **Arguments:** `values` `[P]`, `num`, `den` `[P, U]`, `reference`: an index into `P`.

    **Returns:** `[P]` (0 at the reference; NaN where fewer than two units count).
    """
    values = np.asarray(values, dtype=np.float64)
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        share = num - values[:, None] * den
        r = share - share[reference]
    counts = (den > 0) | (den[reference] > 0)
    n_units = counts.sum(axis=1)
    total = 0.5 * (den.sum(axis=1) + den[reference].sum())
    r = np.where(counts, r, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        se = np.sqrt(n_units / (n_units - 1.0) * (r**2).sum(axis=1)) / total
    se = np.where(n_units >= 2, se, np.nan)
    se[reference] = 0.0
    return se


@functools.lru_cache(maxsize=256)
def t_quantile(q: float, dof: float) -> float:
    """The `q` quantile (`0.5 ≤ q < 1`) of Student's t distribution with `dof ≥ 1` degrees of
    freedom. With `t = √dof · tan φ` the density in φ is `∝ cos^(dof−1) φ` on (−π/2, π/2), smooth
    and bounded: its cumulative integral on a fine grid (cumulative trapezoid, 200 001 points)
    is inverted by interpolation (error < 1e-6 in the probability)."""
    if not 0.5 <= q < 1.0 or not dof >= 1.0:
        raise ValueError(f"t quantile needs 0.5 ≤ q < 1 and dof ≥ 1, got q = {q}, dof = {dof}")
    phi = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 200_001)
    f = np.cos(phi) ** (dof - 1.0)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(phi))])
    return float(math.sqrt(dof) * math.tan(float(np.interp(q, cdf / cdf[-1], phi))))


class AbstractPickRule(eqx.Module):
    """How a grid search picks its point from the selecting criterion's values."""

    @abc.abstractmethod
    def pick(self, values: np.ndarray, per_clip: np.ndarray, units: tuple | None, steps: np.ndarray) -> int:
        """The picked point.

        **Arguments:** `values` `[P]` (the pooled criterion, NaN where undefined), `per_clip`
        `[P, clips]` (each clip's value), `units` (`AbstractCriterion.units` of each clip:
        numerators and denominators `[P, clips, W]`, or None), `steps` `[P]` (each point's
        distance from the config's weights in grid steps, `grid_steps`).

        **Returns:** an index into `P`.
        """


class MinimumPick(AbstractPickRule):
    """The point of the lowest value (the rule for the ground-truth error)."""

    def pick(self, values, per_clip, units, steps):
        return int(np.argmin(np.where(np.isfinite(values), values, np.inf)))


class SignificancePick(AbstractPickRule):
    """Stay at the config's weights unless the criterion says, beyond its noise, that another
    point is better; then take the criterion's minimum. The anchor is the grid point nearest the
    config's weights (fewest `steps`); a point is *better* where its value is below the anchor's
    by more than `t_{1−alpha}(U − 1)` paired standard errors (`paired_standard_errors`: a
    one-sided paired t test at level `alpha` over `U` units). The test only gates the move:
    when some point is better the pick is the lowest value of the grid (the lowest of the better
    points alone landed further from the ground truth: benchmarks/results/lambda_selection.md).

    Units (the replicates the standard error is estimated over): the clips, each weighted by its
    share of the pooled value (its scored joint-frames: `AbstractCriterion.units` summed per
    clip); with `windows`, or with a single clip, the `WINDOWS` equal time windows of each clip.
    A criterion without units takes the clips' values, weighted alike; with one unit the pick
    is the anchor."""

    alpha: float = 0.05
    windows: bool = False

    def __check_init__(self):
        if not 0.0 < self.alpha <= 0.5:
            raise ValueError(f"significance level of the pick rule must be in (0, 0.5], got {self.alpha}")

    def pick(self, values, per_clip, units, steps):
        values, steps = np.asarray(values, dtype=np.float64), np.asarray(steps, dtype=np.float64)
        lowest = MinimumPick().pick(values, per_clip, units, steps)
        anchor = int(np.lexsort((np.where(np.isfinite(values), values, np.inf), steps))[0])
        n_clips = np.shape(per_clip)[-1]
        if units is not None:  # [P, clips, W]: each clip's windows, or their sums (the clip's own statistics)
            num, den = (np.asarray(u, dtype=np.float64).reshape(values.size, n_clips, -1) for u in units)
            by_window = self.windows or n_clips == 1
            num, den = (num.reshape(values.size, -1), den.reshape(values.size, -1)) if by_window else (
                num.sum(axis=-1), den.sum(axis=-1))
        else:
            num = np.asarray(per_clip, dtype=np.float64).reshape(values.size, -1)
            den = np.where(np.isfinite(num), 1.0, 0.0)
            num = np.where(den > 0, num, 0.0)
        if not np.isfinite(values[anchor]):
            return lowest
        n_units = ((den > 0) | (den[anchor] > 0)).sum(axis=1)
        se = paired_standard_errors(values, num, den, anchor)
        crit = np.array([t_quantile(1.0 - self.alpha, float(n - 1)) if n >= 2 else np.inf for n in n_units])
        with np.errstate(invalid="ignore"):  # no units to judge by: crit = ∞, never better
            better = np.isfinite(values) & np.isfinite(se) & (values - values[anchor] < -crit * se)
        return lowest if better.any() else anchor


CRITERION_TYPES: dict[str, type[AbstractCriterion]] = {
    c.name: c for c in (GroundTruthError, GCV, SURE, Discrepancy, BlockHoldout, PointHoldout, Bracket,
                        BoneVariance, EnergyPerFrame)
}
# Names the functions below accept in place of a criterion object.
CRITERIA = tuple(CRITERION_TYPES)


def influence_probes(criterion: AbstractCriterion) -> int:
    """The Hutchinson probes `criterion` takes through the solve, its components' included (0: none).

    Those probes are linear solves of the implicit adjoint, and in float32 they do not converge
    (on the demo clip CG, GMRES and BiCGStab all ran to their caps, whatever the tolerance down
    to 1e-4): such criteria need 64-bit JAX (`jax_enable_x64`), which `skeljax search` turns on
    for them."""
    return criterion.probes()


def as_criterion(criterion: AbstractCriterion | str, holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION) -> AbstractCriterion:
    """A criterion object from itself or its name (`CRITERIA`); the holdout criteria get `holdout_fraction`."""
    if isinstance(criterion, AbstractCriterion):
        return criterion
    if criterion not in CRITERION_TYPES:
        raise ValueError(f"criterion must be one of {CRITERIA} or an AbstractCriterion, got {criterion!r}")
    cls = CRITERION_TYPES[criterion]
    if cls is Bracket:
        return Bracket(over=BlockHoldout(fraction=holdout_fraction))
    return cls(fraction=holdout_fraction) if cls in (PointHoldout, BlockHoldout) else cls()


@eqx.filter_jit
def _probed(arrays: ClipArrays, config: RefineConfig, topology: Topology, probes, directions=None):
    """`refine_arrays` and the influence of the observations on the refined joints along `probes`
    `z` `[P, frames, joints, 3]`: `Σ_xyz z ⊙ (∂x̂/∂y) u` averaged over the probes, `[frames, joints]`,
    with `u = directions` (same shape; default `z`: the diagonal blocks of `∂x̂/∂y`; `u = Σz` those
    of `(∂x̂/∂y) Σ`, for correlated noise of covariance `Σ`). Forward mode through the solve:
    optimistix's implicit function theorem."""

    def refined(p):
        out = refine_arrays(eqx.tree_at(lambda a: a.positions, arrays, p), config, topology)
        return out.solution.y[0], out

    _, lin, out = jax.linearize(refined, jnp.asarray(arrays.positions), has_aux=True)
    div = jnp.mean(jnp.sum(probes * jax.vmap(lin)(probes if directions is None else directions), axis=-1), axis=0)
    return out, div


@eqx.filter_jit
def _probed_lanes(arrays: ClipArrays, configs: RefineConfig, topology: Topology, probes):
    return eqx.filter_vmap(lambda a, c, z: _probed(a, c, topology, z))(arrays, configs, probes)


def _rademacher(shape, valid: np.ndarray, seed: int) -> np.ndarray:
    z = np.random.default_rng(seed).choice(np.asarray([-1.0, 1.0]), size=shape)
    return z * valid[None, :, :, None]


# ---------------------------------------------------------------------------------------
# Grid search


@dataclasses.dataclass(frozen=True, eq=False)
class GridResult:
    """What `grid` / `ratio_grid` / `weight_grid` return.

    **Fields:**

    - `criterion`: the name of the criterion used to pick `best`.
    - `lambda1`, `lambda2`: the grid, `[n1, n2]` for `grid`, `[ratios]` for `ratio_grid`.
    - `ratios`: `lambda2 / lambda1` (same shape).
    - `values`: the criterion at each grid point (pooled over clips: the statistics of every clip
      summed, e.g. the distance criteria are means over every scored joint-frame of every clip).
    - `per_clip`: `[*grid, clips]` each clip's own value of the criterion.
    - `all_values`: every criterion that was computed (`mpjpe` with references, the report-only
      `bone_variance` and `energy` always, on the selecting criterion's solves: with a holdout
      criterion, of the refinement with the hidden observations), same shape as `values`;
      `all_per_clip` per clip.
    - `converged`: `[*grid]` share of the clips whose solve converged.
    - `best_index`, `best_lambda1`, `best_lambda2`, `best_ratio`, `best_value`: the minimum.
    - `solves`: refinements run (grid points × clips, per set of inputs); `seconds`: wall time.
    - `weights`: name → `[*grid]` the weights at each point.
    - `selects`: whether the criterion can select (False: report only, `best` is meaningless).
    - `baseline`: every criterion's value for the raw input, where defined (`mpjpe`).
    - `at_config`: every criterion's value at the config's own weights (the starting point).
    - `unit`: the criterion's unit (`"m"`: shown in mm).
    - `pick`: the `AbstractPickRule` that chose `best` (`SignificancePick` for the estimates,
      `MinimumPick` for the ground truth); `minimum_index`: the lowest value's point (it differs
      from `best_index` where the rule kept a weight at its configured value); `steps`: `[*grid]`
      each point's distance from the config's weights in grid steps (`grid_steps`);
      `all_units`: name → the criterion's units (`AbstractCriterion.units`: `[*grid, clips, U]`
      numerators and denominators, or None), for `picked`; `all_statistics`: name → `[*grid,
      clips, k]` each criterion's per-clip statistics (`AbstractCriterion.statistics`), from which
      `value` recomputes it (e.g. another `tau` or `sigma`) without solving again.
    """

    criterion: str
    lambda1: np.ndarray
    lambda2: np.ndarray
    ratios: np.ndarray
    values: np.ndarray
    per_clip: np.ndarray
    all_values: dict[str, np.ndarray]
    converged: np.ndarray
    best_index: tuple[int, ...]
    best_lambda1: float
    best_lambda2: float
    best_ratio: float
    best_value: float
    solves: int
    seconds: float
    weights: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    selects: bool = True
    baseline: dict[str, float | None] = dataclasses.field(default_factory=dict)
    at_config: dict[str, float] = dataclasses.field(default_factory=dict)
    all_per_clip: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    unit: str = "m"
    pick: AbstractPickRule | None = None
    minimum_index: tuple[int, ...] | None = None
    steps: np.ndarray | None = None
    all_units: dict[str, Any] = dataclasses.field(default_factory=dict)
    all_statistics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def picked(self, rule: AbstractPickRule, name: str | None = None) -> tuple[int, ...]:
        """The point `rule` picks from criterion `name`'s values (default the selecting one's),
        e.g. a report criterion's pick, or another rule's, without solving again."""
        name = self.criterion if name is None else name
        steps = np.zeros(self.values.shape) if self.steps is None else self.steps
        values = self.all_values[name]
        steps = np.where(np.isfinite(values), steps, np.inf)  # undefined points are never the anchor
        return _pick(rule, values, self.all_per_clip[name], self.all_units.get(name), steps)

    def near_best(self, tolerance: float = 0.01) -> np.ndarray:
        """Bool `[*grid]`: the points whose value is within `tolerance` (relative) of the lowest."""
        low = float(np.min(np.where(np.isfinite(self.values), self.values, np.inf)))
        return np.isfinite(self.values) & (self.values <= low + tolerance * abs(low))

    def near_best_range(self, tolerance: float = 0.01) -> dict[str, tuple[float, float]]:
        """Per weight, the smallest and largest value among the points within `tolerance` of the best:
        how sharply the criterion pins each weight down."""
        near = self.near_best(tolerance)
        return {k: (float(v[near].min()), float(v[near].max())) for k, v in self.weights.items() if near.any()}

    def edges(self) -> dict[str, str]:
        """Weights whose best value sits on the edge of the grid: name → `"low"` or `"high"` (axes of
        one value are not edges). The optimum may lie beyond: widen the grid (`widened`)."""
        out = {}
        for axis, n in enumerate(self.values.shape):
            if n < 2 or self.best_index[axis] not in (0, n - 1):
                continue
            for name, w in self.weights.items():  # the weights that vary along this axis
                if np.shape(w) == self.values.shape and np.ptp(w, axis=axis).max() > 0:
                    out[name] = "low" if w[self.best_index] <= np.min(w) else "high"
        return out

    def per_clip_best(self) -> list[dict]:
        """Each clip's own best point: `index`, `value` and `weights` (name → value)."""
        out = []
        for c in range(self.per_clip.shape[-1]):
            v = self.per_clip[..., c]
            finite = np.where(np.isfinite(v), v, np.inf)
            if not np.isfinite(finite).any():
                out.append({"index": None, "value": None, "weights": None})
                continue
            idx = np.unravel_index(int(np.argmin(finite)), v.shape)
            out.append({"index": [int(i) for i in idx], "value": float(v[idx]),
                        "weights": {k: float(w[idx]) for k, w in self.weights.items()}})
        return out

    def to_json(self) -> dict:
        """A JSON-serialisable dict (lists of floats; NaN as null); `best` is null for a criterion
        that cannot select."""
        def clean(a):
            return [None if not np.isfinite(v) else float(v) for v in np.ravel(a)]

        def num(v):
            return None if v is None or not np.isfinite(v) else float(v)

        per_best = self.per_clip_best()
        spread = {}
        for k in self.weights:
            vals = [b["weights"][k] for b in per_best if b["weights"]]
            if vals:
                spread[k] = {"min": min(vals), "max": max(vals), "log10_std": float(np.std(np.log10(vals)))}
        return {
            "criterion": self.criterion,
            "selects": self.selects,
            "unit": self.unit,
            "shape": list(self.values.shape),
            "lambda1": clean(self.lambda1),
            "lambda2": clean(self.lambda2),
            "ratio": clean(self.ratios),
            "values": clean(self.values),
            "all_values": {k: clean(v) for k, v in self.all_values.items()},
            "converged": clean(self.converged),
            "best": {
                "index": list(self.best_index),
                "lambda1": self.best_lambda1,
                "lambda2": self.best_lambda2,
                "ratio": self.best_ratio,
                "value": self.best_value,
                "weights": {k: float(v[self.best_index]) for k, v in self.weights.items()},
            } if self.selects else None,
            "pick_rule": None if self.pick is None else repr(self.pick),
            "minimum": None if self.minimum_index is None or not self.selects else {
                "index": list(self.minimum_index),
                "value": float(self.values[self.minimum_index]),
                "weights": {k: float(v[self.minimum_index]) for k, v in self.weights.items()},
            },
            "within_1pct": {k: list(v) for k, v in self.near_best_range(0.01).items()} if self.selects else None,
            "edges": self.edges() if self.selects else None,
            "baseline_raw": {k: num(v) for k, v in self.baseline.items()},
            "at_config": {k: num(v) for k, v in self.at_config.items()},
            "solves": self.solves,
            "seconds": self.seconds,
            "weights": {k: clean(v) for k, v in self.weights.items()},
            "per_clip": [clean(v) for v in np.moveaxis(self.per_clip, -1, 0)],
            "per_clip_best": per_best,
            "per_clip_spread": spread,
            "all_per_clip": {k: [clean(v) for v in np.moveaxis(a, -1, 0)] for k, a in self.all_per_clip.items()},
        }


def _bone_variance(positions: np.ndarray, frame_mask: np.ndarray, topology: Topology) -> np.ndarray:
    """Sum over bones of the variance over real frames of the bone length (m²), per lane."""
    bones = np.asarray(topology.bones, dtype=np.intp).reshape(-1, 2)
    lengths = np.linalg.norm(positions[:, :, bones[:, 1]] - positions[:, :, bones[:, 0]], axis=-1)
    m = frame_mask[:, :, None].astype(float)
    n = np.maximum(m.sum(axis=1), 1.0)
    mean = (m * lengths).sum(axis=1) / n
    var = (m * (lengths - mean[:, None]) ** 2).sum(axis=1) / n
    return var.sum(axis=-1)


def _criteria(criterion, references, holdout_fraction, report=()) -> list[AbstractCriterion]:
    """The selecting criterion, then what is reported beside it."""
    out = [as_criterion(criterion, holdout_fraction)]
    parts = list(out[0].components()) if isinstance(out[0], Bracket) else []
    extra = [GroundTruthError()] if references is not None else []
    reported = [as_criterion(r, holdout_fraction) for r in report]
    for c in (*parts, *extra, *reported, BoneVariance(), EnergyPerFrame()):
        if all(c.name != o.name for o in out):
            out.append(c)
    for c in reported:  # a reported Bracket needs its parts' solves too
        if isinstance(c, Bracket):
            out += [p for p in c.components() if all(p.name != o.name for o in out)]
    return out


def _solve_chunk(lane_arrays, configs, lane_probes, sl: slice, topology, devices, strategy, solved=None):
    """Solve lanes `sl`: `(RefinedArrays, divergence or None)`, numpy, leading lane axis. A lane
    whose influence probes fail (a linear solve of the implicit adjoint ran to its step cap)
    keeps its refinement and gets a NaN divergence: its point's influence values are then NaN.
    `solved(n)`, where given, is called (from any thread) as lanes finish."""
    solved = solved or (lambda n: None)
    if strategy == "vmap":
        def cut(x):
            return x[sl] if eqx.is_array(x) else x

        a, c = jax.tree.map(cut, lane_arrays), jax.tree.map(cut, configs)
        if lane_probes is None:
            out = solve_lanes(a, c, topology, devices), None
            solved(sl.stop - sl.start)
            return out
        try:
            out = jax.device_get(jax.block_until_ready(_probed_lanes(a, c, topology, lane_probes[sl])))
            solved(sl.stop - sl.start)
            return out
        except eqx.EquinoxRuntimeError:
            strategy = "loop"  # some lane's probes failed: lane by lane, to keep the others

    def solve(k):  # one compiled solve per lane, the program `refine` uses
        a, c = take_lane((lane_arrays, configs), k)
        if lane_probes is None:
            out = jax.device_get(refine_arrays(a, c, topology)), None
        else:
            try:
                out = jax.device_get(_probed(a, c, topology, lane_probes[k]))
            except eqx.EquinoxRuntimeError:
                out = jax.device_get(refine_arrays(a, c, topology)), np.full(a.positions.shape[:2], np.nan)
        solved(1)
        return out

    ks = range(sl.start, sl.stop)
    if strategy == "threads" and len(ks) > 1:
        first = solve(ks[0])  # compiles once, then the rest in parallel
        with ThreadPoolExecutor(max_workers=cpu_workers()) as pool:
            outs = [first, *pool.map(solve, ks[1:])]
    else:
        outs = [solve(k) for k in ks]
    out = jax.tree.map(lambda *xs: np.stack(xs), *[o for o, _ in outs])
    return out, (None if lane_probes is None else np.stack([d for _, d in outs]))


def _on_time_grid(clips: Sequence[Clip], refs: list, config: RefineConfig) -> tuple[list[Clip], list]:
    """With `config.time_grid`, the clips with irregular timestamps placed on their time grid
    (`to_time_grid`, as `refine` and `refine_batch` do) and their references with them: a
    reference row goes to its frame's slot (the first of repeated timestamps), absent slots are
    NaN and so never scored. Regular clips (and every clip without `time_grid`) are unchanged;
    a timestamp before its predecessor's is an `InputError` (a `ValueError`) naming the frame."""
    if not config.time_grid:
        return list(clips), list(refs)
    out_clips, out_refs = [], []
    for clip, ref in zip(clips, refs, strict=True):
        try:
            tg = to_time_grid(clip)
        except ValueError as e:  # a timestamp going back: the message names the file and frame
            raise InputError(str(e)) from None
        if tg.regular:
            out_clips.append(clip)
            out_refs.append(ref)
            continue
        out_clips.append(tg.clip)
        if ref is not None:
            first = np.ones(clip.n_frames, bool)
            first[1:] = np.diff(tg.slot) != 0
            placed = np.full((tg.clip.n_frames, *ref.shape[1:]), np.nan)
            placed[tg.slot[first]] = ref[first]
            ref = placed
        out_refs.append(ref)
    return out_clips, out_refs


@dataclasses.dataclass(frozen=True, eq=False)
class _Bucket:
    """The work of one (set of inputs, topology, length bucket): clips `columns` (indices into the
    clips) padded to `length` frames, the criteria scored on them with their padded targets
    (name → `([b, length, joints, 3], [b, length, joints])`) and the Hutchinson probes
    (`[b, probes, length, joints, 3]` or None)."""

    group: int
    criteria: tuple[AbstractCriterion, ...]
    topology: Topology
    length: int
    columns: np.ndarray
    arrays: ClipArrays
    targets: dict[str, tuple[np.ndarray, np.ndarray]]
    probes: np.ndarray | None

    def part(self, members: slice) -> tuple:
        """`(arrays, targets, probes)` of `block_statistics` for clips `members` of this bucket."""
        def cut(x):
            return x[members] if eqx.is_array(x) else x

        return (jax.tree.map(cut, self.arrays), {k: (t[members], m[members]) for k, (t, m) in self.targets.items()},
                None if self.probes is None else self.probes[members])


def block_statistics(
    arrays: ClipArrays,
    targets: dict[str, tuple[np.ndarray, np.ndarray]],
    probes: np.ndarray | None,
    weights: dict[str, np.ndarray],
    criteria: Sequence[AbstractCriterion],
    config: RefineConfig,
    topology: Topology,
    *,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
    solved: Callable[[int], None] | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Solve and score one block of a grid search: every (grid point, clip) pair of `b` padded
    clips of one length bucket at `p` points (what one Dask task runs, or one bucket in-process).

    **Arguments:** `arrays` (`[b, length, …]` padded clips), `targets` (criterion name →
    `([b, length, joints, 3]` m, `[b, length, joints]` bool)), `probes` (`[b, probes, length,
    joints, 3]` or None), `weights` (name → `[p]`, as `RefineConfig.with_weight` takes them),
    `criteria` (scored on these solves), `config`, `topology`, `chunk` / `devices` / `strategy` as
    in `grid`; `solved(n)`: called (from any thread) as `n` more lanes are solved.

    **Returns:** `(statistics, converged)`: name → `[p, b, k]` each criterion's per-lane
    statistics (`AbstractCriterion.statistics`), and bool `[p, b]`.
    """
    if probes is not None and not jax.config.jax_enable_x64:
        names = ", ".join(c.name for c in criteria if influence_probes(c))
        raise ValueError(
            f"criterion {names} probes the influence matrix through the solve, and those linear solves do not "
            "converge in float32: enable 64-bit JAX first (jax.config.update('jax_enable_x64', True), or "
            "JAX_ENABLE_X64=1; `skeljax search` does it for these criteria), or choose block_holdout"
        )
    b = arrays.positions.shape[0]
    n_points = next(iter(weights.values())).size
    # Lane k is grid point k // b, clip k % b.
    lanes = n_points * b
    lane_arrays = jax.tree.map(lambda x: np.concatenate([x] * n_points), arrays)
    lane_probes = None if probes is None else np.concatenate([probes] * n_points)
    configs = config_lanes(config, lanes)
    for name, values in weights.items():
        configs = configs.with_weight(name, np.repeat(np.asarray(values), b).astype(arrays.fps.dtype))
    stats: dict[str, np.ndarray] = {}
    ok = np.zeros((n_points, b), bool)
    step = lanes if chunk is None else max(int(chunk), 1)
    for lo in range(0, lanes, step):
        sl = slice(lo, min(lo + step, lanes))
        out, div = _solve_chunk(lane_arrays, configs, lane_probes, sl, topology, devices, strategy, solved)
        idx = np.arange(lanes)[sl]
        point, member = idx // b, idx % b
        base = Lanes(
            positions=np.asarray(out.solution.y[0], dtype=np.float64),
            observed=np.asarray(out.prepared.data.observed, dtype=np.float64),
            valid=np.asarray(out.prepared.data.valid),
            reliable=np.asarray(out.prepared.reliable),
            frame_mask=np.asarray(lane_arrays.frame_mask[sl]),
            energy=np.asarray(out.solution.energy_final, dtype=np.float64),
            divergence=None if div is None else np.asarray(div, dtype=np.float64),
            target=np.zeros(()), mask=np.zeros((), bool), topology=topology,
        )
        for c in criteria:
            t, m = targets[c.name]
            st = c.statistics(dataclasses.replace(base, target=t[member], mask=m[member]))
            if c.name not in stats:
                stats[c.name] = np.zeros((n_points, b, st.shape[-1]))
            stats[c.name][point, member] = st
        ok[point, member] = np.asarray(out.solution.converged)
    return stats, ok


def _block_task(arrays, targets, probes, weights, criteria, config: dict, topology, chunk, strategy,
                jax_flags: dict):
    """Run on a Dask worker: `block_statistics` of one block."""
    _apply_jax_flags(jax_flags)
    enable_compilation_cache()
    return block_statistics(arrays, targets, probes, weights, criteria, RefineConfig.from_dict(config), topology,
                            chunk=chunk, strategy=strategy)


def _on_cluster(client, buckets: list[_Bucket], weights: dict, config, *, chunk, strategy: str,
                tasks_per_worker: int = 4) -> list[tuple[dict, Any]]:
    """`search --dask` / `grid(…, dask=…)`: the buckets solved on a Dask cluster (`skeljax._dask`).

    The client reads the clips and plans the search as in-process (one `_Bucket` per set of inputs
    × topology × length bucket); each bucket is cut into blocks of grid points × clips of about
    equal cost (lanes × frames), about `tasks_per_worker` per worker in all, submitted bucket after
    bucket (each worker process compiles a bucket once at most; blocks are not pinned to workers:
    Dask strands a task pinned to a worker that dies). A worker returns only the criteria's
    additive statistics (`_block_task`); the client assembles them exactly where the in-process
    loop puts them, so the result is the same: per bucket `block_statistics`'s `(statistics,
    converged)` over all its points and clips. A block that kills workers repeatedly, or a cluster
    left without workers, is a `ClusterError`."""
    distributed = _distributed()
    flags = _jax_flags()
    config_dict = config.to_dict()
    worker_strategy = "vmap" if strategy == "vmap" else "loop"  # one thread per worker
    n_points = next(iter(weights.values())).size
    costs = [n_points * len(bk.columns) * bk.length for bk in buckets]
    share = sum(costs) / (tasks_per_worker * worker_count(client))
    blocks = []  # (bucket index, point indices, member slice)
    for k, (bk, cost) in enumerate(zip(buckets, costs)):
        b = len(bk.columns)
        parts = max(1, min(n_points * b, round(cost / share)))
        n_p = min(parts, n_points)
        n_m = min(b, math.ceil(parts / n_p))
        for pts in np.array_split(np.arange(n_points), n_p):
            for mem in np.array_split(np.arange(b), n_m):
                blocks.append((k, pts, slice(int(mem[0]), int(mem[-1]) + 1)))
    # Submitted bucket after bucket, without worker restrictions (see `skeljax._cli.batch.run_on_cluster`).
    futures = {}
    for i, (k, pts, mem) in enumerate(blocks):
        bk = buckets[k]
        futures[client.submit(
            _block_task, *bk.part(mem), {n: np.asarray(v)[pts] for n, v in weights.items()}, bk.criteria,
            config_dict, bk.topology, chunk, worker_strategy, flags, pure=False,
        )] = i
    out: list[tuple[dict, Any]] = []
    for bk in buckets:
        out.append(({}, np.zeros((n_points, len(bk.columns)), bool)))
    try:
        for fut in _completed(client, list(futures), distributed):
            k, pts, mem = blocks[futures[fut]]
            try:
                stats, ok = fut.result()
            except distributed.KilledWorker:
                bk = buckets[k]
                raise ClusterError(
                    f"a search block (bucket of {bk.length} frames, {bk.topology.name}, {mem.stop - mem.start} clips "
                    f"× {len(pts)} grid points) killed Dask workers repeatedly (a crash or out of memory); "
                    "give each worker more memory, or search fewer clips at a time"
                ) from None
            st, full_ok = out[k]
            for name, s in stats.items():
                if name not in st:
                    st[name] = np.zeros((n_points, len(buckets[k].columns), s.shape[-1]))
                st[name][pts[:, None], np.arange(mem.start, mem.stop)[None, :]] = s
            full_ok[pts[:, None], np.arange(mem.start, mem.stop)[None, :]] = ok
    except _NoWorkers as e:
        raise ClusterError(f"search: {e}") from None
    finally:
        for fut in futures:
            fut.cancel()
    return out


class _SolveCounter:
    """Counts solved lanes (from any thread) and reports `{"event": "solved", "done", "total",
    "seconds"}` to `progress`; `{"event": "start", "total"}` when made."""

    def __init__(self, total: int, progress: Callable[[dict], None] | None):
        self.total, self.progress, self.done = int(total), progress, 0
        self.start, self.lock = time.perf_counter(), threading.Lock()
        if progress is not None:
            progress({"event": "start", "total": self.total})

    def __call__(self, n: int) -> None:
        if self.progress is None:
            return
        with self.lock:  # reported under the lock: `done` only grows, whichever thread reports
            self.done += int(n)
            self.progress({"event": "solved", "done": self.done, "total": self.total,
                           "seconds": time.perf_counter() - self.start})


def _warn_failed_probes(stats: dict, criteria, weights: dict[str, np.ndarray], clips: Sequence[Clip],
                        converged: np.ndarray) -> None:
    """Warn where a lane's influence probes failed (`_solve_chunk` left its trace NaN), naming
    each point's weights and its clips (file, body; whether the refinement itself converged
    there, the likely cause); here, not per block, so that Dask workers' failures are reported
    too. One clip's NaN trace makes the point's pooled influence values NaN: points stay
    comparable, on the same clips, and that point cannot be picked."""
    influence = [c for c in criteria if isinstance(c, AbstractInfluenceCriterion) and c.name in stats]
    if not influence:
        return
    failed = np.any([~np.isfinite(stats[c.name][..., 2]) for c in influence], axis=0)  # [points, clips]: the trace
    if not failed.any():
        return

    def clip_name(i: int) -> str:
        where = [x for x in (clips[i].source, None if clips[i].body_id is None else f"body {clips[i].body_id}") if x]
        return f"{i} ({', '.join(where)})" if where else str(i)

    pairs = []
    for p in np.flatnonzero(failed.any(axis=1)):
        at = " ".join(f"{n}={float(v[p]):.4g}" for n, v in weights.items())
        members = [clip_name(int(i)) + ("" if converged[p, i] else " [refinement not converged]")
                   for i in np.flatnonzero(failed[p])]
        pairs.append(f"{at}: clips {', '.join(members)}")
    warnings.warn(f"the influence probes did not converge for {int(failed.sum())} (point, clip) pair(s), so the "
                  f"influence criteria ({', '.join(c.name for c in influence)}) have no value at those points (NaN, "
                  f"not selectable): " + "; ".join(pairs), RuntimeWarning, stacklevel=caller_stacklevel())


def _evaluate(
    clips: Sequence[Clip],
    weights: dict[str, np.ndarray],
    criteria: Sequence[AbstractCriterion],
    references,
    config: RefineConfig | None,
    *,
    seed: int,
    bucket_sizes: Sequence[int] | None,
    chunk: int | None,
    devices,
    strategy: str = "vmap",
    dask=None,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Every criterion at the points `{name: values[p]}` (weights by name, as `with_weight` takes
    them): `{"values": {name: [points]}, "per_clip": {name: [points, clips]}, "baseline": {name:
    float | None}, "converged": [points, clips]}` (convergence of the first criterion's solves).
    With `dask` (a `distributed.Client`) the blocks are solved on its workers (`skeljax._dask`)."""
    config = RefineConfig() if config is None else config
    criteria = [c for c in criteria if not isinstance(c, Bracket)]  # combined from its parts' values
    if strategy not in ("vmap", "loop", "threads"):
        raise ValueError(f"strategy must be 'vmap', 'loop' or 'threads', got {strategy!r}")
    if not clips:
        raise ValueError("no clips")
    if references is not None and len(references) != len(clips):
        raise ValueError(f"{len(references)} references for {len(clips)} clips")
    for c in criteria:
        if c.needs_references and references is None:
            raise ValueError(f"criterion {c.name!r} needs references (ground-truth positions per clip)")
    refs = [None] * len(clips) if references is None else [
        _reference_positions(r, clip, i) for i, (r, clip) in enumerate(zip(references, clips))
    ]
    for i, clip in enumerate(clips):
        if clip.n_frames == 0:
            raise ValueError(f"clip {i} has no frames")
    clips, refs = _on_time_grid(clips, refs, config)
    n_points, n_clips = next(iter(weights.values())).size, len(clips)
    groups: dict[tuple, list[AbstractCriterion]] = {}
    for c in criteria:  # a criterion without inputs of its own (key None) joins the first criterion's solves
        groups.setdefault(c.share_key() or criteria[0].share_key() or ("observed",), []).append(c)
    baseline: dict[str, float | None] = {}
    buckets: list[_Bucket] = []
    for g, members_c in enumerate(groups.values()):
        scored = {c.name: [c.scored(clip, refs[i], i, seed) for i, clip in enumerate(clips)] for c in members_c}
        inputs = [s.input for s in scored[members_c[0].name]]
        for c in members_c:
            baseline[c.name] = c.baseline(scored[c.name])
        n_probes = max(c.probes() for c in members_c)
        by_bucket: dict[tuple[Topology, int], list[int]] = {}
        for i, clip in enumerate(inputs):
            by_bucket.setdefault((clip.topology, bucket_length(clip.n_frames, bucket_sizes)), []).append(i)
        for (topology, length), members in by_bucket.items():
            arrays = pad_clips([inputs[i] for i in members], length)
            padded = {}
            for c in members_c:
                tm = [_pad_target(scored[c.name][i].target, scored[c.name][i].mask, length, topology.n_joints)
                      for i in members]
                padded[c.name] = (np.stack([t for t, _ in tm]), np.stack([m for _, m in tm]))
            probes = None
            if n_probes:
                probes = np.stack([
                    _rademacher((n_probes, length, topology.n_joints, 3), np.asarray(arrays.valid[k]), 7919 * seed + i)
                    for k, i in enumerate(members)
                ]).astype(arrays.positions.dtype)
            buckets.append(_Bucket(g, tuple(members_c), topology, length, np.asarray(members), arrays, padded, probes))
    counter = _SolveCounter(n_points * sum(len(bk.columns) for bk in buckets), progress)
    if dask is None:
        solved = [block_statistics(*bk.part(slice(None)), weights, bk.criteria, config, bk.topology,
                                   chunk=chunk, devices=devices, strategy=strategy, solved=counter)
                  for bk in buckets]
    else:
        solved = _on_cluster(dask, buckets, weights, config, chunk=chunk, strategy=strategy)
        counter(counter.total)
    stats: dict[str, np.ndarray] = {}
    converged = np.zeros((n_points, n_clips), bool)
    width: dict[str, int] = {}  # per-joint statistics differ in width between topologies: zero-padded
    for st, _ in solved:
        for name, s in st.items():
            width[name] = max(width.get(name, 0), s.shape[-1])
    for bk, (st, ok) in zip(buckets, solved, strict=True):
        for name, s in st.items():
            if name not in stats:
                stats[name] = np.zeros((n_points, n_clips, width[name]))
            stats[name][:, bk.columns, : s.shape[-1]] = s
        if bk.group == 0:
            converged[:, bk.columns] = ok
    _warn_failed_probes(stats, criteria, weights, clips, converged)
    by_name = {c.name: c for c in criteria}
    return {
        "values": {k: by_name[k].value(s.sum(axis=1)) for k, s in stats.items()},
        "per_clip": {k: by_name[k].value(s) for k, s in stats.items()},
        "units": {k: by_name[k].units(s) for k, s in stats.items()},
        "statistics": stats,
        "baseline": baseline,
        "converged": converged,
        "solves": n_points * n_clips * len(groups),
    }


def grid_steps(weights: dict[str, np.ndarray], anchor: dict[str, float]) -> np.ndarray:
    """Each point's distance from `anchor` (name → value) in grid steps: per weight
    `|log w − log anchor|` over the mean log spacing of its grid values, summed over the weights
    (a weight of one value, or one the anchor lacks, adds nothing).

    **Arguments:** `weights`: name → `[*grid]` the weights at each point.

    **Returns:** `[*grid]`.
    """
    out = 0.0
    for name, w in weights.items():
        w = np.asarray(w, dtype=np.float64)
        a = float(anchor.get(name, 0.0))
        levels = np.unique(np.log(w))
        if levels.size < 2 or not a > 0:
            continue
        out = out + np.abs(np.log(w) - math.log(a)) / float(np.mean(np.diff(levels)))
    return np.broadcast_to(np.asarray(out, dtype=np.float64), next(iter(weights.values())).shape).copy()


def _pick(rule: AbstractPickRule, values, per_clip, units, steps) -> tuple[int, ...]:
    """`rule` on a grid: `values` `[*grid]`, `per_clip` `[*grid, clips]`, `units` (`[*grid,
    clips, U]` numerators and denominators, or None), `steps` `[*grid]`."""
    shape = values.shape
    n = values.size
    u = None if units is None else tuple(np.asarray(x).reshape(n, *np.shape(x)[len(shape):]) for x in units)
    k = rule.pick(np.asarray(values).ravel(), np.asarray(per_clip).reshape(n, -1), u, np.asarray(steps).ravel())
    return tuple(int(i) for i in np.unravel_index(k, shape))


def _grid_result(criterion: AbstractCriterion, l1, l2, shape, evaluated, n_clips, seconds, weights,
                 extra_point: bool, pick: AbstractPickRule | None = None) -> GridResult:
    """`evaluated` over the grid's points, plus (`extra_point`) the config's own point last;
    `pick` (default the criterion's `default_pick`) chooses `best`."""
    name = criterion.name
    n = int(np.prod(shape))
    pick = criterion.default_pick() if pick is None else pick
    values = evaluated["values"][name][:n].reshape(shape)
    finite = np.where(np.isfinite(values), values, np.inf)
    minimum = np.unravel_index(int(np.argmin(finite)), shape)
    grid_weights = {k: np.asarray(v)[:n].reshape(shape) for k, v in weights.items()}
    anchor = {k: float(np.asarray(v)[n]) for k, v in weights.items()} if extra_point else {}
    steps = grid_steps(grid_weights, anchor)

    def cut(a):
        return np.asarray(a)[:n].reshape(*shape, *np.shape(a)[1:])

    all_units = {k: None if u is None else (cut(u[0]), cut(u[1])) for k, u in evaluated["units"].items()}
    per_clip = evaluated["per_clip"][name][:n].reshape(*shape, n_clips)
    # Points where the criterion is undefined (a Bracket's outside its level) are never the anchor.
    best = _pick(pick, values, per_clip, all_units[name], np.where(np.isfinite(values), steps, np.inf))
    l1, l2 = np.asarray(l1)[:n].reshape(shape), np.asarray(l2)[:n].reshape(shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = l2 / l1
    return GridResult(
        criterion=name,
        lambda1=l1,
        lambda2=l2,
        ratios=ratios,
        values=values,
        per_clip=per_clip,
        all_values={k: v[:n].reshape(shape) for k, v in evaluated["values"].items()},
        converged=evaluated["converged"][:n].mean(axis=1).reshape(shape),
        best_index=tuple(int(i) for i in best),
        best_lambda1=float(l1[best]),
        best_lambda2=float(l2[best]),
        best_ratio=float(ratios[best]),
        best_value=float(values[best]),
        solves=int(evaluated["solves"]),
        seconds=seconds,
        weights=grid_weights,
        selects=criterion.selects,
        baseline=dict(evaluated["baseline"]),
        at_config={k: float(v[n]) for k, v in evaluated["values"].items()} if extra_point else {},
        all_per_clip={k: v[:n].reshape(*shape, n_clips) for k, v in evaluated["per_clip"].items()},
        unit=criterion.unit,
        pick=pick,
        minimum_index=tuple(int(i) for i in minimum),
        steps=steps,
        all_units=all_units,
        all_statistics={k: cut(st) for k, st in evaluated.get("statistics", {}).items()},
    )


def _positive(name: str, values) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64).ravel()
    if a.size == 0 or not np.all(np.isfinite(a) & (a > 0)):
        raise ValueError(f"{name} must be a non-empty list of positive numbers, got {values!r}")
    return a




def grid(
    clips: Sequence[Clip],
    lambda1s: Sequence[float],
    lambda2s: Sequence[float],
    criterion: AbstractCriterion | str = "mpjpe",
    references=None,
    config: RefineConfig | None = None,
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
    dask=None,
    pick: AbstractPickRule | None = None,
) -> GridResult:
    """The paper's 2-D grid search over (λ1, λ2), as one batched computation per length bucket.

    **Arguments:**

    - `clips`: the clips (any lengths and topologies).
    - `lambda1s`, `lambda2s`: the axes of the grid (positive).
    - `criterion`: an `AbstractCriterion` or its name in `CRITERIA` (module docstring: which to use when).
    - `references`: ground-truth positions per clip (`Clip`s or `[frames, joints, 3]` arrays in
      metres, NaN where unknown); needed by `"mpjpe"`, reported alongside otherwise.
    - `config`: the other settings (default `RefineConfig()`); its weights on the axes are replaced
      (and also evaluated as they are: `GridResult.at_config`).
    - `holdout_fraction`: the share a holdout criterion given by name hides; `seed`: seeds the
      holdouts (clip `i` uses `seed + i`) and the probes.
    - `bucket_sizes`: padded lengths, as in `refine_batch`.
    - `chunk`: most lanes (grid points × clips) per compiled call; default all of a bucket.
    - `devices`: devices to shard the lanes over (default all).
    - `strategy`: `"vmap"` (default: one vmapped program per bucket, every lane a (grid point,
      clip) pair), `"loop"` (one compiled solve per lane) or `"threads"` (those solves on one
      thread per CPU core). On a CPU the latter two are faster: a vmapped batch waits for its
      slowest lane (benchmarks/results/batch.md).
    - `pick`: the rule that chooses `best` (`weight_grid`).
    - `dask`: solve on a Dask cluster instead (a `distributed.Client`, or `local:N`,
      `tcp://HOST:PORT`, a scheduler file as `skeljax batch --dask` takes; extra `skeljax[dask]`):
      tasks of (length bucket × grid points × clips), submitted bucket after bucket (a worker
      compiles each bucket once at most); the same result as in-process. `devices` is then
      ignored and `"threads"` / `"loop"` run as `"loop"` on each (one-thread) worker.

    Clips with irregular timestamps are placed on their time grid first when
    `config.time_grid` (as `refine` does; references follow their frames).

    **Returns:** a `GridResult` with `values` of shape `[len(lambda1s), len(lambda2s)]`.
    """
    return weight_grid(
        clips, {"lambda1": lambda1s, "lambda2": lambda2s}, criterion, references, config,
        holdout_fraction=holdout_fraction, seed=seed, bucket_sizes=bucket_sizes, chunk=chunk, devices=devices,
        strategy=strategy, dask=dask, pick=pick,
    )


def ratio_grid(
    clips: Sequence[Clip],
    ratios: Sequence[float] | None = None,
    criterion: AbstractCriterion | str = "mpjpe",
    references=None,
    config: RefineConfig | None = None,
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
    dask=None,
    pick: AbstractPickRule | None = None,
) -> GridResult:
    """The 1-D search over λ2/λ1: λ1 stays at `config.lambda1`, λ2 = ratio · λ1.

    Because E1 and E2 are both squared lengths, only λ2/λ1 moves the minimiser (with the
    acceleration weight and the damping fixed relative to λ1, as they are here). Arguments as in
    `grid`; `ratios` defaults to `DEFAULT_RATIOS` (13 log-spaced values, 1 … 1000).

    **Returns:** a `GridResult` with `values` of shape `[len(ratios)]`.
    """
    config = RefineConfig() if config is None else config
    r = _positive("ratios", DEFAULT_RATIOS if ratios is None else ratios)
    result = weight_grid(
        clips, {"lambda2": list(r * float(config.lambda1))}, criterion, references, config,
        holdout_fraction=holdout_fraction, seed=seed, bucket_sizes=bucket_sizes, chunk=chunk, devices=devices,
        strategy=strategy, dask=dask, pick=pick,
    )
    return dataclasses.replace(result, weights={"lambda1": result.lambda1, "lambda2": result.lambda2})


def weight_grid(
    clips: Sequence[Clip],
    axes: dict[str, Sequence[float]],
    criterion: AbstractCriterion | str = "mpjpe",
    references=None,
    config: RefineConfig | None = None,
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
    report: Sequence[AbstractCriterion | str] = (),
    dask=None,
    pick: AbstractPickRule | None = None,
    progress: Callable[[dict], None] | None = None,
) -> GridResult:
    """A grid over any weights by name (the Cartesian product of `axes`), e.g.
    `{"lambda2": [0.5, 1, 2], "lambda_accel": [0.1, 0.2, 0.4]}` or a user term's own name.
    Arguments as in `grid`; one compiled program per bucket whatever the number of points;
    `report`: more criteria computed at every point (`GridResult.all_values`), sharing solves with
    the others where they refine the same inputs; `pick`: the rule that chooses `best` (default
    the criterion's `default_pick`: `SignificancePick()` for the ground-truth-free criteria, which
    leaves the config's own weights only for a significantly better point; `MinimumPick()` for
    `"mpjpe"`); `progress`: called with `{"event": "start", "total"}` (the (point, clip) solves to
    run) and then, from any thread, `{"event": "solved", "done", "total", "seconds"}` as they
    finish (on Dask: once, at the end).

    **Returns:** a `GridResult` with `values` of shape `[len(v) for v in axes.values()]` and the
    points in `weights`; `lambda1`, `lambda2` hold the config's values at each point.
    """
    start = time.perf_counter()
    config = RefineConfig() if config is None else config
    enable_compilation_cache()  # as refine_batch: a new process (a Dask worker) loads, not compiles
    if not axes:
        raise ValueError("weight_grid needs at least one axis")
    names = list(axes)
    mesh = np.meshgrid(*[_positive(n, axes[n]) for n in names], indexing="ij")
    for n in names:
        config.with_weight(n, 1.0)  # an unknown name fails here, before any work
    # The grid's points, then the config's own point (GridResult.at_config; 0 for a weight it lacks).
    points = {n: np.append(m.ravel(), float(config.weight(n, 0.0))) for n, m in zip(names, mesh)}
    size = mesh[0].size + 1
    l1 = points.get("lambda1", np.full(size, float(config.weight("lambda1", 0.0))))
    l2 = points.get("lambda2", np.full(size, float(config.weight("lambda2", 0.0))))
    crit = _criteria(criterion, references, holdout_fraction, report)
    if dask is None:
        evaluated = _evaluate(
            clips, points, crit, references, config, seed=seed, bucket_sizes=bucket_sizes, chunk=chunk,
            devices=devices, strategy=strategy, progress=progress,
        )
    else:
        with connected(dask) as client:
            evaluated = _evaluate(
                clips, points, crit, references, config, seed=seed, bucket_sizes=bucket_sizes, chunk=chunk,
                devices=devices, strategy=strategy, dask=client, progress=progress,
            )
    for c in crit:
        if isinstance(c, Bracket):
            evaluated = c.combine(evaluated, names, mesh[0].shape, points)
    return _grid_result(crit[0], l1, l2, mesh[0].shape, evaluated, len(clips), time.perf_counter() - start,
                        points, extra_point=True, pick=pick)


def widened(result: GridResult, axes: dict[str, Sequence[float]], steps: int = 2) -> dict[str, list[float]] | None:
    """The axes extended past the edges where `result`'s best sits (`GridResult.edges`) by `steps`
    more values at the axis's own log spacing (a factor 10 for an axis of one value); None when the
    best is inside the grid."""
    edges = result.edges()
    if not edges:
        return None
    out = {k: sorted(float(x) for x in v) for k, v in axes.items()}
    for name, side in edges.items():
        v = out[name]
        factor = (v[-1] / v[0]) ** (1.0 / (len(v) - 1)) if len(v) > 1 else 10.0
        if side == "low":
            out[name] = [v[0] / factor**k for k in range(steps, 0, -1)] + v
        else:
            out[name] = v + [v[-1] * factor**k for k in range(1, steps + 1)]
    return out


# ---------------------------------------------------------------------------------------
# Differentiating the criterion through the solve


@eqx.filter_jit
def _error_value_and_grad(config: RefineConfig, arrays: ClipArrays, target, mask, topology: Topology):
    """Σ over the masked joint-frames of |refined − target| (m), and its gradient w.r.t. every
    array leaf of `config` (through the solve: implicit adjoint)."""

    def error(cfg):
        out = refine_arrays(arrays, cfg, topology)
        d = safe_norm(out.solution.y[0] - target)
        return jnp.sum(jnp.where(mask, d, 0.0)), out.solution.converged

    (value, converged), grads = eqx.filter_value_and_grad(error, has_aux=True)(config)
    return value, grads, converged


def criterion_and_grad(
    clips: Sequence[Clip],
    config: RefineConfig | None = None,
    references=None,
    criterion: AbstractDistanceCriterion | str = "mpjpe",
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    strategy: str = "threads",
) -> tuple[float, RefineConfig, bool]:
    """A distance criterion (`"mpjpe"`, `"holdout"`, `"block_holdout"` or any
    `AbstractDistanceCriterion`) at `config`, and its gradient w.r.t. the config.

    The gradient flows through the solve by the implicit function theorem (optimistix
    `ImplicitAdjoint`, matrix-free CG), so it is exact up to the solver and CG tolerances: use
    tight solver tolerances (`RefineConfig(rtol=1e-10, atol=1e-10)`, float64) when it matters.
    `strategy`: `"threads"` (default: the clips' solves on one thread per CPU core, as in
    `refine_batch`) or `"loop"`.

    **Returns:** `(value, grads, all_converged)`: the pooled mean error (metres), a `RefineConfig`
    whose array leaves hold d value / d leaf (`weight_gradient(grads, "lambda2")` for a weight by
    name), and whether every solve converged. One solve (plus one adjoint solve) per clip, each clip
    padded to its bucket.
    """
    crit = as_criterion(criterion, holdout_fraction)
    if not isinstance(crit, AbstractDistanceCriterion):
        raise ValueError(  # noqa: TRY004  (a wrong value of the `criterion` argument, as elsewhere)
            f"only distance criteria (mpjpe, holdout, block_holdout) are differentiable here, got {crit.name!r}"
        )
    if strategy not in ("threads", "loop"):
        raise ValueError(f"strategy must be 'threads' or 'loop', got {strategy!r}")
    config = RefineConfig() if config is None else config
    if not clips:
        raise ValueError("no clips")
    if crit.needs_references and references is None:
        raise ValueError(f"criterion {crit.name!r} needs references (ground-truth positions per clip)")
    if references is not None and len(references) != len(clips):
        raise ValueError(f"{len(references)} references for {len(clips)} clips")
    refs = [None] * len(clips) if references is None else [
        _reference_positions(r, c, i) for i, (r, c) in enumerate(zip(references, clips))
    ]
    clips, refs = _on_time_grid(clips, refs, config)
    scored = [crit.scored(clip, refs[i], i, seed) for i, clip in enumerate(clips)]

    def one(s: Scored):
        length = bucket_length(s.input.n_frames, bucket_sizes)
        arrays = ClipArrays.from_clip(s.input, length)
        t, m = _pad_target(s.target, s.mask, length, s.input.topology.n_joints)
        value, grads, ok = _error_value_and_grad(config, arrays, t.astype(arrays.positions.dtype), m, s.input.topology)
        return float(value), int(m.sum()), bool(ok), jax.device_get(grads)

    if strategy == "threads" and len(scored) > 1:
        first = one(scored[0])  # compiles once, then the rest in parallel
        with ThreadPoolExecutor(max_workers=cpu_workers()) as pool:
            outs = [first, *pool.map(one, scored[1:])]
    else:
        outs = [one(s) for s in scored]
    total = sum(o[0] for o in outs)
    count = sum(o[1] for o in outs)
    all_ok = all(o[2] for o in outs)
    # (the gradient tree has None at non-array leaves, which tree.map skips)
    grad_total = jax.tree.map(lambda *gs: np.sum(np.stack(gs), axis=0), *[o[3] for o in outs])
    if count == 0:
        raise ValueError("nothing to score: no finite reference / no hidden observation")
    grads = jax.tree.map(lambda g: np.asarray(g) / count, grad_total)
    return total / count, grads, all_ok


def weight_gradient(grads: RefineConfig, name: str) -> float:
    """d criterion / d weight `name` from the gradient tree of `criterion_and_grad` (a shared
    weight such as λ1 sums over its terms)."""
    targets = WEIGHT_ALIASES.get(name, (name,))
    total, found = 0.0, False
    for term in grads.terms:
        if term.name in targets:
            total += float(np.asarray(term.weight))
            found = True
    if not found:
        raise ValueError(f"no weight named {name!r} in the configuration")
    return total


def _with_weights(config: RefineConfig, names, values) -> RefineConfig:
    for name, value in zip(names, values):
        config = config.with_weight(name, jnp.asarray(value, dtype=jnp.result_type(float)))
    return config


@dataclasses.dataclass(frozen=True, eq=False)
class TuneResult:
    """What `tune` returns.

    **Fields:** `params` (name → tuned value, the best point seen), `value` (its criterion),
    `config` (the `RefineConfig` with those values), `history` (one dict per step: `params`,
    `value`, `grad` d value / d log param, `converged`), `solves` (forward solves run; each
    gradient step's also ran one adjoint solve; with a `Bracket` the grids' solves included),
    `seconds`. With a `Bracket` criterion also `level_grid` (the bracket's coarse grid over its
    weight, a `GridResult`) and `guard` (the start against the tuned point, `over`'s `GridResult`
    whose pick rule chose between them); None otherwise.
    """

    params: dict[str, float]
    value: float
    config: RefineConfig
    history: list[dict]
    solves: int
    seconds: float
    level_grid: GridResult | None = None
    guard: GridResult | None = None

    @property
    def lambda1(self) -> float:
        return float(self.config.lambda1)

    @property
    def lambda2(self) -> float:
        return float(self.config.lambda2)


# `tune` with a `Bracket`: its weight's coarse grid, as factors of the starting value (the grid of
# `skeljax search`: λ_accel/λ1 0.25…4 around the default's 1).
BRACKET_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)


def tune(
    clips: Sequence[Clip],
    references=None,
    init: Sequence[float] = (0.2, 8.25),
    steps: int = 8,
    lr: float = 0.4,
    *,
    params: Sequence[str] = ("lambda1", "lambda2"),
    criterion: AbstractDistanceCriterion | Bracket | str = "mpjpe",
    config: RefineConfig | None = None,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    strategy: str = "threads",
    bracket_factors: Sequence[float] = BRACKET_FACTORS,
) -> TuneResult:
    """Tune continuous weights by gradient steps on their logarithms, differentiating the criterion
    through the solve.

    **Arguments:**

    - `clips`, `references`: as in `grid` (`references` needed for `"mpjpe"`).
    - `init`: starting values of `params` (default the paper's λ1 = 0.2, λ2 = 8.25); missing
      trailing entries start from `config`.
    - `steps`: gradient evaluations (each one solve and one adjoint solve per clip).
    - `lr`: Adam step size in log space (0.4 ≈ a factor 1.5 per step at first).
    - `params`: names of weights to tune (as `RefineConfig.weight` takes them: `"lambda1"`,
      `"lambda2"`, `"lambda_accel"`, or any term's name, a user's own included).
    - `criterion`: a distance criterion: `"mpjpe"` (default, needs `references`), or without
      ground truth `"block_holdout"` / `BlockHoldout(...)` (or `"holdout"`), or `"bracket"` /
      `Bracket(...)`, the ground-truth-free default of `skeljax search` (below).
    - `config`: the other settings; default `RefineConfig()`.
    - `strategy`: `"threads"` (default: clips solved on one thread per CPU core) or `"loop"`.
    - `bracket_factors`: with a `Bracket`, its weight's coarse grid as factors of the start value.

    With a `Bracket` (a rule over a grid, not a differentiable value) the search's rule is
    followed in three stages: (1) its `weight` (λ_accel), when in `params`, is set by the bracket
    on the coarse grid `bracket_factors` × its start value, the other weights at their start
    (`weight_grid`, both parts' solves: GCV's probes included); (2) the other `params` are tuned
    by gradient steps on the bracket's `over` criterion (block holdout) at that level; (3) the
    tuned point replaces the start only where `over`'s pick rule (`SignificancePick`: a paired t
    test over the clips) finds it better than the start (`weight_grid` over the corners of start
    and tuned values, anchored at the start), as the grid search keeps a default that its
    criterion's noise cannot beat.

    **Returns:** a `TuneResult` holding the best point seen (with a `Bracket`: the guarded pick).
    """
    start = time.perf_counter()
    config = RefineConfig() if config is None else config
    params = tuple(params)
    init = list(init) + [float(config.weight(p)) for p in params[len(init) :]]
    if len(init) != len(params):
        raise ValueError(f"{len(init)} initial values for {len(params)} parameters")
    if any(not (math.isfinite(v) and v > 0) for v in init):
        raise ValueError(f"initial values must be positive, got {init}")
    crit = as_criterion(criterion, holdout_fraction)
    if isinstance(crit, Bracket):
        return _tune_bracketed(
            clips, crit, _with_weights(config, params, init), params, steps, lr, start,
            holdout_fraction=holdout_fraction, seed=seed, bucket_sizes=bucket_sizes, strategy=strategy,
            factors=bracket_factors,
        )
    theta = np.log(np.asarray(init, dtype=np.float64))
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    b1, b2, eps = 0.9, 0.999, 1e-12
    history: list[dict] = []
    best = (math.inf, theta.copy())
    for k in range(1, int(steps) + 1):
        values = np.exp(theta)
        cfg = _with_weights(config, params, values)
        value, grads, ok = criterion_and_grad(
            clips, cfg, references, criterion, holdout_fraction=holdout_fraction, seed=seed,
            bucket_sizes=bucket_sizes, strategy=strategy,
        )
        g = np.asarray([weight_gradient(grads, p) for p in params]) * values  # d/d log p
        history.append({
            "step": k, "params": dict(zip(params, map(float, values))), "value": value,
            "grad_log": dict(zip(params, map(float, g))), "converged": ok,
        })
        if value < best[0]:
            best = (value, theta.copy())
        if k == steps:
            break
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        theta = theta - lr * (m / (1 - b1**k)) / (np.sqrt(v / (1 - b2**k)) + eps)
    best_values = np.exp(best[1])
    best_cfg = _with_weights(config, params, best_values)
    return TuneResult(
        params=dict(zip(params, map(float, best_values))),
        value=float(best[0]),
        config=best_cfg,
        history=history,
        solves=int(steps) * len(clips),
        seconds=time.perf_counter() - start,
    )


def _tune_bracketed(clips, crit: Bracket, config: RefineConfig, params: tuple, steps: int, lr: float,
                    start: float, *, holdout_fraction, seed, bucket_sizes, strategy, factors) -> TuneResult:
    """`tune` with a `Bracket` (see there): `config` holds the start values of `params`."""
    grid_args = {"holdout_fraction": holdout_fraction, "seed": seed, "bucket_sizes": bucket_sizes, "strategy": strategy}
    solves, history, level_grid = 0, [], None
    if crit.weight in params:
        w0 = float(config.weight(crit.weight))
        if not factors or any(not (math.isfinite(f) and f > 0) for f in factors):
            raise ValueError(f"bracket factors must be positive, got {tuple(factors)}")
        level_grid = weight_grid(clips, {crit.weight: [f * w0 for f in factors]}, crit, None, config, **grid_args)
        level = float(level_grid.weights[crit.weight][level_grid.best_index])
        config = _with_weights(config, [crit.weight], [level])
        solves += level_grid.solves
    rest = tuple(p for p in params if p != crit.weight)
    guard = None
    if rest and steps > 0:
        starts = [float(config.weight(p)) for p in rest]
        inner = tune(clips, None, starts, steps, lr, params=rest, criterion=crit.over, config=config,
                     holdout_fraction=holdout_fraction, seed=seed, bucket_sizes=bucket_sizes,
                     strategy=strategy)
        fixed = {p: float(config.weight(p)) for p in params if p not in rest}  # the level, in every step's params
        history = [{**h, "params": {**h["params"], **fixed}} for h in inner.history]
        solves += inner.solves
        axes = {p: sorted({s0, inner.params[p]}) for p, s0 in zip(rest, starts)}
        guard = weight_grid(clips, axes, crit.over, None, config, pick=crit.default_pick(), **grid_args)
        config = _with_weights(config, rest, [float(guard.weights[p][guard.best_index]) for p in rest])
        value, solves = float(guard.values[guard.best_index]), solves + guard.solves
    else:
        value = float(level_grid.values[level_grid.best_index]) if level_grid is not None else math.nan
    return TuneResult(
        params={p: float(config.weight(p)) for p in params},
        value=value,
        config=config,
        history=history,
        solves=solves,
        seconds=time.perf_counter() - start,
        level_grid=level_grid,
        guard=guard,
    )
