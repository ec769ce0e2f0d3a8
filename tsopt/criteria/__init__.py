"""Optimization criteria: psi = G(t_end, x_end, p) + int F dt (eq. 6), several at once, non-smooth
ones, and the final conditions of eq. (3) at which a criterion may be evaluated.

- :mod:`~tsopt.criteria.base`: the standard form and the basic criteria;
- :mod:`~tsopt.criteria.multi`: multi-criteria scalarizations (section 2.1);
- :mod:`~tsopt.criteria.nonsmooth`: max-value and threshold criteria with smooth surrogates;
- :mod:`~tsopt.criteria.final`: final conditions (eq. 3) and :class:`UntilEvent`.
"""

from tsopt.criteria.base import AbstractCriterion, SlidingModeEffort, SquaredStateIntegral
from tsopt.criteria.final import (
    DIRECTIONS,
    IF_MISSING,
    AbstractFinalCondition,
    FinalCondition,
    StateThreshold,
    UntilEvent,
    ZeroCrossing,
)
from tsopt.criteria.multi import (
    SCALARIZATIONS,
    AbstractMultiCriterion,
    GoalAttainment,
    MinMax,
    WeightedSum,
    get_scalarization,
    multi_criteria,
    register_scalarization,
)
from tsopt.criteria.nonsmooth import NonSmoothCriterion, PeakValue, TimeAboveThreshold

__all__ = [
    "DIRECTIONS", "IF_MISSING", "SCALARIZATIONS", "AbstractCriterion", "AbstractFinalCondition", "AbstractMultiCriterion",
    "FinalCondition", "GoalAttainment", "MinMax", "NonSmoothCriterion", "PeakValue", "SlidingModeEffort",
    "SquaredStateIntegral", "StateThreshold", "TimeAboveThreshold", "UntilEvent", "WeightedSum", "ZeroCrossing",
    "get_scalarization", "multi_criteria", "register_scalarization",
]
