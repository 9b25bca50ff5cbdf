"""Pick rules: which grid point a search takes from its criterion's values (`MinimumPick`,
`SignificancePick` and the paired t test behind it), and each point's distance in grid steps
from the config's weights (`grid_steps`).
"""

from __future__ import annotations

import abc
import functools
import math

import equinox as eqx
import numpy as np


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
