"""Criteria by name: the names `skeljax search --criterion` and the library's functions accept in
place of a criterion object (`CRITERIA`, `as_criterion`).
"""

from __future__ import annotations

from ._bracket import Bracket
from ._criteria import (
    DEFAULT_HOLDOUT_FRACTION,
    AbstractCriterion,
    BlockHoldout,
    BoneVariance,
    EnergyPerFrame,
    GroundTruthError,
    PointHoldout,
)
from ._influence import GCV, SURE, Discrepancy


# The criterion `skeljax search` selects with when no ground truth is given
# (benchmarks/results/lambda_selection.md).
DEFAULT_CRITERION = "bracket"


CRITERION_TYPES: dict[str, type[AbstractCriterion]] = {
    c.name: c for c in (GroundTruthError, GCV, SURE, Discrepancy, BlockHoldout, PointHoldout, Bracket,
                        BoneVariance, EnergyPerFrame)
}
# Names the functions below accept in place of a criterion object.
CRITERIA = tuple(CRITERION_TYPES)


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
