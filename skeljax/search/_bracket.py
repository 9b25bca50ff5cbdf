"""The bracket: λ_accel from the minima of two criteria biased in opposite directions (`Bracket`),
its level set by an `AbstractBracketLevel` rule (`OverLevel`, the default, and the measured
alternatives) from the minima's grid indices (`bracket_level`).
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar

import equinox as eqx
import numpy as np

from ._criteria import AbstractCriterion, BlockHoldout
from ._influence import GCV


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
