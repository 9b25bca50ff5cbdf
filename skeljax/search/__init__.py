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

The package's modules, one concept each: `_criteria` (the base, the distance and report-only
criteria), `_influence` (the criteria through the influence matrix), `_bracket` (the bracket and
its level rules), `_names` (criteria by name), `_pick` (pick rules), `_lanes` (clips to scored
lanes), `_grid` (the grid searches and their result), `_dispatch` (the same on a Dask cluster)
and `_tune` (gradient tuning). Every name is imported from here, as when this was one module.
"""

# In the order of the reference page (docs/api/search.md): the criteria, the pick rules, the
# grid searches, tuning.
from ._criteria import (
    DEFAULT_HOLDOUT_FRACTION,
    WINDOWS,
    AbstractCriterion,
    AbstractDistanceCriterion,
    BlockHoldout,
    BoneVariance,
    EnergyPerFrame,
    GroundTruthError,
    Lanes,
    PointHoldout,
    Scored,
    hide_blocks,
    hide_observations,
)
from ._influence import (
    GCV,
    SURE,
    AbstractInfluenceCriterion,
    AbstractNoiseLevelCriterion,
    Discrepancy,
    _probed,
    _probed_lanes,
    _rademacher,
    influence_probes,
    noise_variance,
)
from ._bracket import (
    DEFAULT_BRACKET_LEVEL,
    AbstractBracketLevel,
    Bracket,
    MidpointLevel,
    OverLevel,
    OverUnlessStraddledLevel,
    StraddleLevel,
    bracket_level,
)
from ._names import CRITERIA, CRITERION_TYPES, DEFAULT_CRITERION, as_criterion
from ._pick import AbstractPickRule, MinimumPick, SignificancePick, _pick, grid_steps, paired_standard_errors, t_quantile
from ._grid import (
    DEFAULT_ACCEL_RATIOS,
    DEFAULT_RATIOS,
    DEFAULT_SEARCH_RATIOS,
    GridResult,
    grid,
    ratio_grid,
    weight_grid,
    widened,
)
from ._tune import BRACKET_FACTORS, TuneResult, criterion_and_grad, tune, weight_gradient
from ._lanes import block_statistics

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
    "AbstractNoiseLevelCriterion",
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
    "block_statistics",
    "bracket_level",
    "criterion_and_grad",
    "grid",
    "grid_steps",
    "hide_blocks",
    "hide_observations",
    "influence_probes",
    "noise_variance",
    "paired_standard_errors",
    "ratio_grid",
    "t_quantile",
    "tune",
    "weight_gradient",
    "weight_grid",
    "widened",
]
