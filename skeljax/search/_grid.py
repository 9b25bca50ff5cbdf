"""Grid searches: `weight_grid` over any weights by name (`grid`: the paper's (λ1, λ2), `ratio_grid`:
λ2/λ1), every point's criteria from one batched computation per length bucket, the pick, and what
comes back (`GridResult`, `widened`).
"""

from __future__ import annotations

import dataclasses
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .._batch import bucket_length
from .._cache import enable_compilation_cache
from .._clip import Clip
from .._config import RefineConfig
from .._dask import connected
from .._errors import caller_stacklevel
from .._refine import pad_clips
from .._topology import Topology
from ._bracket import Bracket
from ._criteria import DEFAULT_HOLDOUT_FRACTION, AbstractCriterion, BoneVariance, EnergyPerFrame, GroundTruthError
from ._dispatch import _on_cluster
from ._influence import AbstractInfluenceCriterion, _rademacher
from ._lanes import _Bucket, _on_time_grid, _pad_target, _reference_positions, block_statistics
from ._names import as_criterion
from ._pick import AbstractPickRule, _pick, grid_steps


# Default λ2/λ1 ratios of `ratio_grid`: 13 log-spaced values from 1 to 1000 (the paper's 8.25/0.2 = 41.25
# lies inside).
DEFAULT_RATIOS = tuple(float(r) for r in np.geomspace(1.0, 1000.0, 13))
# Default λ2/λ1 ratios of `skeljax search` (with the λ_accel axis): 7 log-spaced values from 0.5 to 50,
# the default config's 5 in the middle. Up to 0.5.9 1 … 1000: its stiff points (λ2/λ1 ≥ 100, never a
# best on the benchmark sets) took about half the search's time; a best on the edge widens the grid.
DEFAULT_SEARCH_RATIOS = tuple(float(r) for r in np.geomspace(0.5, 50.0, 7))
# Default λ_accel/λ1 ratios of `skeljax search` (the default config has 1).
DEFAULT_ACCEL_RATIOS = tuple(float(r) for r in np.geomspace(0.25, 4.0, 5))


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


def _all_criteria(criterion, references, holdout_fraction, report=()) -> list[AbstractCriterion]:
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
    crit = _all_criteria(criterion, references, holdout_fraction, report)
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
