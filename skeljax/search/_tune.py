"""Tuning by gradient: a distance criterion differentiated with respect to the weights through the
solve (`criterion_and_grad`, implicit adjoint) and Adam steps on their logarithms (`tune`; with a
`Bracket`, the search's rule in three stages).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._batch import bucket_length
from .._clip import Clip
from .._config import WEIGHT_ALIASES, RefineConfig
from .._refine import ClipArrays, refine_arrays
from .._topology import Topology
from .._trust import safe_norm
from ._bracket import Bracket
from ._criteria import DEFAULT_HOLDOUT_FRACTION, AbstractDistanceCriterion, Scored
from ._grid import GridResult, weight_grid
from ._lanes import _each, _on_time_grid, _pad_target, _reference_positions
from ._names import as_criterion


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

    outs = _each(one, scored, threads=strategy == "threads")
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
