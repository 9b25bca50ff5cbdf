"""Choosing λ1, λ2: batched grid search and gradient-based tuning through the solve.

Both energy terms of eq. 9 are sums of squared lengths, so (with the acceleration penalty and
the damping held relative to λ1) the minimiser depends only on the ratio λ2/λ1: scaling λ1
and λ2 together only rescales the energy. `ratio_grid` (the default search) therefore scans
log-spaced ratios at the config's λ1; `grid` keeps the paper's 2-D grid (λ1 = 0.2, λ2 = 8.25 was
its outcome) for fidelity.

**Criteria** (all "lower is better"):

- `"mpjpe"`: mean per-joint position error (metres) against ground truth `references` (e.g.
  motion capture corrupted with a sensor noise model, `skeljax.synth`). Use it whenever ground
  truth exists: it is the quantity one wants small.
- `"holdout"`: self-supervised, for real recordings without ground truth. A seeded random subset
  (`holdout_fraction`) of the *tracked* joint observations is hidden (made missing, state 0), the
  clip is refined, and the criterion is the mean distance (metres) between the refined joints and
  the hidden observations. It measures how well the model predicts what it did not see; its
  floor is the sensor noise of the hidden observations, so compare its values across λ, not to
  MPJPE.
- `"bone_variance"`: the paper's Fig. 11 number: the sum over bones of the variance over frames
  of the refined bone length (m²), averaged over clips. It falls monotonically as λ2/λ1 grows
  (rigid bones), so on its own it always picks the largest ratio: report it, do not select with it.
- `"energy"`: the final value of eq. 9 per frame (m², at the grid point's own λ). It scales
  with λ and is not comparable across grid points as a measure of quality: for reference only.

Everything a grid point needs is computed by one vmapped program per (topology, length bucket):
each lane is one (grid point, clip) pair, the config's array leaves (λ1, λ2) batched with
`eqx.tree_at`, so a grid compiles once, not once per point.

`tune` differentiates the MPJPE (or holdout) criterion with respect to log λ through the solve
(optimistix's implicit adjoint with matrix-free CG, `skeljax._solve.implicit_adjoint`) and takes
Adam steps on log λ.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._batch import bucket_length, config_lanes, cpu_workers, solve_lanes, take_lane
from ._clip import NOT_TRACKED, TRACKED, Clip
from ._config import WEIGHT_ALIASES, RefineConfig
from ._refine import ClipArrays, pad_clips, refine_arrays
from ._topology import Topology
from ._trust import safe_norm

__all__ = [
    "CRITERIA",
    "DEFAULT_RATIOS",
    "GridResult",
    "TuneResult",
    "criterion_and_grad",
    "grid",
    "hide_observations",
    "ratio_grid",
    "tune",
    "weight_gradient",
    "weight_grid",
]

CRITERIA = ("mpjpe", "holdout", "bone_variance", "energy")
# Default λ2/λ1 ratios of `ratio_grid`: 13 log-spaced values from 1 to 1000 (the paper's 8.25/0.2 = 41.25
# lies inside).
DEFAULT_RATIOS = tuple(float(r) for r in np.geomspace(1.0, 1000.0, 13))
DEFAULT_HOLDOUT_FRACTION = 0.1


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
        k = max(1, int(round(fraction * candidates.size)))
        mask.ravel()[rng.choice(candidates, size=k, replace=False)] = True
    positions = pos.copy()
    positions[mask] = np.nan
    states = np.where(mask, np.int8(NOT_TRACKED), clip.states)
    return clip.replace(positions=positions, states=states), mask


def _reference_positions(ref, clip: Clip, i: int) -> np.ndarray:
    pos = np.asarray(ref.positions if isinstance(ref, Clip) else ref, dtype=np.float64)
    if pos.shape != clip.positions.shape:
        raise ValueError(
            f"reference {i} has shape {pos.shape} but clip {i} has positions of shape {clip.positions.shape}"
        )
    return pos


def _targets(
    clips: Sequence[Clip], criterion: str, references, holdout_fraction: float, seed: int
) -> tuple[list[Clip], list[np.ndarray | None], list[np.ndarray | None]]:
    """The clips to refine, and per clip the target positions and mask the position criteria score."""
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    if criterion == "mpjpe" and references is None:
        raise ValueError("criterion 'mpjpe' needs references (ground-truth positions per clip)")
    if references is not None and len(references) != len(clips):
        raise ValueError(f"{len(references)} references for {len(clips)} clips")
    if not clips:
        raise ValueError("no clips")
    inputs, targets, masks = [], [], []
    for i, clip in enumerate(clips):
        if criterion == "holdout":
            hidden, mask = hide_observations(clip, holdout_fraction, seed + i)
            inputs.append(hidden)
            targets.append(np.asarray(clip.positions, dtype=np.float64))
            masks.append(mask)
        elif references is not None:
            ref = _reference_positions(references[i], clip, i)
            inputs.append(clip)
            targets.append(ref)
            masks.append(np.isfinite(ref).all(axis=-1))
        else:
            inputs.append(clip)
            targets.append(None)
            masks.append(None)
    return inputs, targets, masks


def _pad_target(target: np.ndarray | None, mask: np.ndarray | None, length: int, n_joints: int):
    t = np.zeros((length, n_joints, 3))
    m = np.zeros((length, n_joints), bool)
    if target is not None:
        n = target.shape[0]
        t[:n] = np.where(mask[..., None], target, 0.0)
        m[:n] = mask
    return t, m


# ---------------------------------------------------------------------------------------
# Grid search


@dataclasses.dataclass(frozen=True, eq=False)
class GridResult:
    """What `grid` / `ratio_grid` return.

    **Fields:**

    - `criterion`: the criterion used to pick `best`.
    - `lambda1`, `lambda2`: the grid, `[n1, n2]` for `grid`, `[ratios]` for `ratio_grid`.
    - `ratios`: `lambda2 / lambda1` (same shape).
    - `values`: the criterion at each grid point (pooled over clips: the position criteria are
      means over every scored joint-frame of every clip; `bone_variance` and `energy` are means
      over clips).
    - `per_clip`: `[*grid, clips]` each clip's own value of the criterion.
    - `all_values`: every criterion that could be computed (`mpjpe` only with references,
      `holdout` only with that criterion), same shape as `values`.
    - `converged`: `[*grid]` share of the clips whose solve converged.
    - `best_index`, `best_lambda1`, `best_lambda2`, `best_ratio`, `best_value`: the minimum.
    - `solves`: refinements run (grid points × clips); `seconds`: wall time (with compilation).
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

    def to_json(self) -> dict:
        """A JSON-serialisable dict (lists of floats; NaN as null)."""
        def clean(a):
            return [None if not np.isfinite(v) else float(v) for v in np.ravel(a)]
        return {
            "criterion": self.criterion,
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
            },
            "solves": self.solves,
            "seconds": self.seconds,
            "weights": {k: clean(v) for k, v in self.weights.items()},
            "per_clip": [clean(v) for v in np.moveaxis(self.per_clip, -1, 0)],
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


def _evaluate(
    clips: Sequence[Clip],
    weights: dict[str, np.ndarray],
    criterion: str,
    references,
    config: RefineConfig | None,
    *,
    holdout_fraction: float,
    seed: int,
    bucket_sizes: Sequence[int] | None,
    chunk: int | None,
    devices,
    strategy: str = "vmap",
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Criteria at the points `{name: values[p]}` (weights by name, as `RefineConfig.with_weight`
    takes them), `[points]` pooled and `[points, clips]` per clip."""
    config = RefineConfig() if config is None else config
    if strategy not in ("vmap", "loop", "threads"):
        raise ValueError(f"strategy must be 'vmap', 'loop' or 'threads', got {strategy!r}")
    inputs, targets, masks = _targets(clips, criterion, references, holdout_fraction, seed)
    if criterion == "holdout" and references is not None:  # report the MPJPE alongside
        _, ref_targets, ref_masks = _targets(clips, "mpjpe", references, holdout_fraction, seed)
    else:
        ref_targets, ref_masks = targets, masks
    n_points, n_clips = next(iter(weights.values())).size, len(inputs)
    err_sum = np.zeros((n_points, n_clips))
    err_count = np.zeros((n_points, n_clips))
    ref_sum = np.zeros((n_points, n_clips))
    ref_count = np.zeros((n_points, n_clips))
    bone_var = np.zeros((n_points, n_clips))
    energy = np.zeros((n_points, n_clips))
    converged = np.zeros((n_points, n_clips), bool)
    groups: dict[tuple[Topology, int], list[int]] = {}
    for i, clip in enumerate(inputs):
        if clip.n_frames == 0:
            raise ValueError(f"clip {i} has no frames")
        groups.setdefault((clip.topology, bucket_length(clip.n_frames, bucket_sizes)), []).append(i)
    for (topology, length), members in groups.items():
        b = len(members)
        arrays = pad_clips([inputs[i] for i in members], length)
        padded = [_pad_target(targets[i], masks[i], length, topology.n_joints) for i in members]
        tgt = np.stack([t for t, _ in padded])
        tmask = np.stack([m for _, m in padded])
        padded = [_pad_target(ref_targets[i], ref_masks[i], length, topology.n_joints) for i in members]
        rtgt = np.stack([t for t, _ in padded])
        rmask = np.stack([m for _, m in padded])
        # Lane k is grid point k // b, clip k % b.
        lanes = n_points * b
        lane_arrays = jax.tree.map(lambda x: np.concatenate([x] * n_points), arrays)
        configs = config_lanes(config, lanes)
        for name, values in weights.items():
            configs = configs.with_weight(name, np.repeat(values, b).astype(arrays.fps.dtype))
        step = lanes if chunk is None else max(int(chunk), 1)
        for lo in range(0, lanes, step):
            sl = slice(lo, min(lo + step, lanes))
            if strategy == "vmap":
                cut = (lambda x: x[sl] if eqx.is_array(x) else x)
                out = solve_lanes(jax.tree.map(cut, lane_arrays), jax.tree.map(cut, configs), topology, devices)
            else:  # one compiled solve per lane, the program `refine` uses

                def solve(k):
                    a, c = take_lane((lane_arrays, configs), k)
                    return jax.device_get(refine_arrays(a, c, topology))

                ks = range(sl.start, sl.stop)
                if strategy == "threads" and len(ks) > 1:
                    first = solve(ks[0])  # compiles once, then the rest in parallel
                    with ThreadPoolExecutor(max_workers=cpu_workers()) as pool:
                        outs = [first, *pool.map(solve, ks[1:])]
                else:
                    outs = [solve(k) for k in ks]
                out = jax.tree.map(lambda *xs: np.stack(xs), *outs)
            idx = np.arange(lanes)[sl]
            point, member = idx // b, idx % b
            col = np.asarray(members)[member]
            pos = np.asarray(out.solution.y[0], dtype=np.float64)
            frame_mask = lane_arrays.frame_mask[sl]
            d = np.linalg.norm(pos - tgt[member], axis=-1)
            m = tmask[member]
            err_sum[point, col] = np.where(m, d, 0.0).sum(axis=(1, 2))
            err_count[point, col] = m.sum(axis=(1, 2))
            d = np.linalg.norm(pos - rtgt[member], axis=-1)
            m = rmask[member]
            ref_sum[point, col] = np.where(m, d, 0.0).sum(axis=(1, 2))
            ref_count[point, col] = m.sum(axis=(1, 2))
            bone_var[point, col] = _bone_variance(pos, frame_mask, topology)
            energy[point, col] = np.asarray(out.solution.energy_final) / frame_mask.sum(axis=1)
            converged[point, col] = np.asarray(out.solution.converged)
    with np.errstate(invalid="ignore", divide="ignore"):
        hold = (err_sum.sum(axis=1) / err_count.sum(axis=1), err_sum / err_count)
        mpjpe = (ref_sum.sum(axis=1) / ref_count.sum(axis=1), ref_sum / ref_count)
    result = {
        "bone_variance": (bone_var.mean(axis=1), bone_var),
        "energy": (energy.mean(axis=1), energy),
    }
    if criterion == "holdout":
        result["holdout"] = hold
    if references is not None:
        result["mpjpe"] = mpjpe
    result["_converged"] = (converged.mean(axis=1), converged)
    return result


def _grid_result(criterion, l1, l2, shape, evaluated, n_clips, seconds, weights=None) -> GridResult:
    values, per_clip = evaluated[criterion]
    values = values.reshape(shape)
    finite = np.where(np.isfinite(values), values, np.inf)
    best = np.unravel_index(int(np.argmin(finite)), shape)
    l1, l2 = l1.reshape(shape), l2.reshape(shape)
    return GridResult(
        criterion=criterion,
        lambda1=l1,
        lambda2=l2,
        ratios=l2 / l1,
        values=values,
        per_clip=per_clip.reshape(*shape, n_clips),
        all_values={k: v[0].reshape(shape) for k, v in evaluated.items() if not k.startswith("_")},
        converged=evaluated["_converged"][0].reshape(shape),
        best_index=tuple(int(i) for i in best),
        best_lambda1=float(l1[best]),
        best_lambda2=float(l2[best]),
        best_ratio=float(l2[best] / l1[best]),
        best_value=float(values[best]),
        solves=int(values.size * n_clips),
        seconds=seconds,
        weights={k: np.asarray(v).reshape(shape) for k, v in (weights or {"lambda1": l1, "lambda2": l2}).items()},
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
    criterion: str = "mpjpe",
    references=None,
    config: RefineConfig | None = None,
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
) -> GridResult:
    """The paper's 2-D grid search over (λ1, λ2), as one batched computation per length bucket.

    **Arguments:**

    - `clips`: the clips (any lengths and topologies).
    - `lambda1s`, `lambda2s`: the axes of the grid (positive).
    - `criterion`: one of `CRITERIA` (see the module docstring for which to use when).
    - `references`: ground-truth positions per clip (`Clip`s or `[frames, joints, 3]` arrays in
      metres, NaN where unknown); needed by `"mpjpe"`, reported alongside otherwise.
    - `config`: the other settings (default `RefineConfig()`); its λ1, λ2 are replaced.
    - `holdout_fraction`, `seed`: the `"holdout"` criterion's hidden share and seed (clip `i` uses
      `seed + i`).
    - `bucket_sizes`: padded lengths, as in `refine_batch`.
    - `chunk`: most lanes (grid points × clips) per compiled call; default all of a bucket.
    - `devices`: devices to shard the lanes over (default all).
    - `strategy`: `"vmap"` (default: one vmapped program per bucket, every lane a (grid point,
      clip) pair), `"loop"` (one compiled solve per lane) or `"threads"` (those solves on one
      thread per CPU core). On a CPU the latter two are faster: a vmapped batch waits for its
      slowest lane (benchmarks/results/batch.md).

    **Returns:** a `GridResult` with `values` of shape `[len(lambda1s), len(lambda2s)]`.
    """
    return weight_grid(
        clips, {"lambda1": lambda1s, "lambda2": lambda2s}, criterion, references, config,
        holdout_fraction=holdout_fraction, seed=seed, bucket_sizes=bucket_sizes, chunk=chunk, devices=devices,
        strategy=strategy,
    )


def ratio_grid(
    clips: Sequence[Clip],
    ratios: Sequence[float] | None = None,
    criterion: str = "mpjpe",
    references=None,
    config: RefineConfig | None = None,
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
) -> GridResult:
    """The 1-D search over λ2/λ1 (the default search): λ1 stays at `config.lambda1`, λ2 = ratio · λ1.

    Because E1 and E2 are both squared lengths, only λ2/λ1 moves the minimiser (with the
    acceleration weight and the damping fixed relative to λ1, as they are here). Arguments as in
    `grid`; `ratios` defaults to `DEFAULT_RATIOS` (13 log-spaced values, 1 … 1000).

    **Returns:** a `GridResult` with `values` of shape `[len(ratios)]`.
    """
    start = time.perf_counter()
    config = RefineConfig() if config is None else config
    r = _positive("ratios", DEFAULT_RATIOS if ratios is None else ratios)
    l1 = np.full_like(r, float(config.lambda1))
    l2 = r * l1
    evaluated = _evaluate(
        clips, {"lambda1": l1, "lambda2": l2}, criterion, references, config, holdout_fraction=holdout_fraction, seed=seed,
        bucket_sizes=bucket_sizes, chunk=chunk, devices=devices, strategy=strategy,
    )
    return _grid_result(criterion, l1, l2, r.shape, evaluated, len(clips), time.perf_counter() - start)


def weight_grid(
    clips: Sequence[Clip],
    axes: dict[str, Sequence[float]],
    criterion: str = "mpjpe",
    references=None,
    config: RefineConfig | None = None,
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
) -> GridResult:
    """A grid over any weights by name (the Cartesian product of `axes`), e.g.
    `{"lambda2": [0.5, 1, 2], "lambda_accel": [0.1, 0.2, 0.4]}` or a user term's own name.
    Arguments as in `grid`; one compiled program per bucket whatever the number of points.

    **Returns:** a `GridResult` with `values` of shape `[len(v) for v in axes.values()]` and the
    points in `weights`; `lambda1`, `lambda2` hold the config's values at each point.
    """
    start = time.perf_counter()
    config = RefineConfig() if config is None else config
    if not axes:
        raise ValueError("weight_grid needs at least one axis")
    names = list(axes)
    mesh = np.meshgrid(*[_positive(n, axes[n]) for n in names], indexing="ij")
    points = {n: m.ravel() for n, m in zip(names, mesh)}
    for n in names:
        config.with_weight(n, 1.0)  # an unknown name fails here, before any work
    l1 = points.get("lambda1", np.full(mesh[0].size, float(config.weight("lambda1", 0.0))))
    l2 = points.get("lambda2", np.full(mesh[0].size, float(config.weight("lambda2", 0.0))))
    evaluated = _evaluate(
        clips, points, criterion, references, config, holdout_fraction=holdout_fraction, seed=seed,
        bucket_sizes=bucket_sizes, chunk=chunk, devices=devices, strategy=strategy,
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        return _grid_result(criterion, l1, l2, mesh[0].shape, evaluated, len(clips), time.perf_counter() - start,
                            weights=points)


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
    criterion: str = "mpjpe",
    *,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
) -> tuple[float, RefineConfig, bool]:
    """The `"mpjpe"` or `"holdout"` criterion at `config`, and its gradient w.r.t. the config.

    The gradient flows through the solve by the implicit function theorem (optimistix
    `ImplicitAdjoint`, matrix-free CG), so it is exact up to the solver and CG tolerances: use
    tight solver tolerances (`RefineConfig(rtol=1e-10, atol=1e-10)`, float64) when it matters.

    **Returns:** `(value, grads, all_converged)`: the pooled mean error (metres), a `RefineConfig`
    whose array leaves hold d value / d leaf (`weight_gradient(grads, "lambda2")` for a weight by
    name), and whether every solve converged. One solve (plus one adjoint solve) per clip, each clip padded to its bucket.
    """
    if criterion not in ("mpjpe", "holdout"):
        raise ValueError(f"only 'mpjpe' and 'holdout' are differentiable criteria, got {criterion!r}")
    config = RefineConfig() if config is None else config
    inputs, targets, masks = _targets(clips, criterion, references, holdout_fraction, seed)
    total, count, grad_total, all_ok = 0.0, 0, None, True
    for clip, target, mask in zip(inputs, targets, masks):
        length = bucket_length(clip.n_frames, bucket_sizes)
        arrays = ClipArrays.from_clip(clip, length)
        t, m = _pad_target(target, mask, length, clip.topology.n_joints)
        value, grads, ok = _error_value_and_grad(config, arrays, t.astype(arrays.positions.dtype), m, clip.topology)
        total += float(value)
        count += int(m.sum())
        all_ok &= bool(ok)
        grads = jax.device_get(grads)
        grad_total = grads if grad_total is None else jax.tree.map(np.add, grad_total, grads)
    # (the gradient tree has None at non-array leaves, which tree.map skips)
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
    `value`, `grad` d value / d log param, `converged`), `solves` (forward solves run; each also ran
    one adjoint solve), `seconds`.
    """

    params: dict[str, float]
    value: float
    config: RefineConfig
    history: list[dict]
    solves: int
    seconds: float

    @property
    def lambda1(self) -> float:
        return float(self.config.lambda1)

    @property
    def lambda2(self) -> float:
        return float(self.config.lambda2)


def tune(
    clips: Sequence[Clip],
    references=None,
    init: Sequence[float] = (0.2, 8.25),
    steps: int = 8,
    lr: float = 0.4,
    *,
    params: Sequence[str] = ("lambda1", "lambda2"),
    criterion: str = "mpjpe",
    config: RefineConfig | None = None,
    holdout_fraction: float = DEFAULT_HOLDOUT_FRACTION,
    seed: int = 0,
    bucket_sizes: Sequence[int] | None = None,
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
    - `criterion`: `"mpjpe"` (default) or `"holdout"`.
    - `config`: the other settings; default `RefineConfig()`.

    **Returns:** a `TuneResult` holding the best point seen.
    """
    start = time.perf_counter()
    config = RefineConfig() if config is None else config
    params = tuple(params)
    init = list(init) + [float(config.weight(p)) for p in params[len(init) :]]
    if len(init) != len(params):
        raise ValueError(f"{len(init)} initial values for {len(params)} parameters")
    if any(not (math.isfinite(v) and v > 0) for v in init):
        raise ValueError(f"initial values must be positive, got {init}")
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
            bucket_sizes=bucket_sizes,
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
