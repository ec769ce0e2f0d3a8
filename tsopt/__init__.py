"""tsopt: differentiable-physics optimization of nonlinear structural vibration control.

The public API; see the README for a walk-through.
"""

from tsopt.constraints import Constraint
from tsopt.criteria import (
    AbstractCriterion,
    AbstractMultiCriterion,
    GoalAttainment,
    MinMax,
    NonSmoothCriterion,
    PeakValue,
    SlidingModeEffort,
    SquaredStateIntegral,
    TimeAboveThreshold,
    WeightedSum,
    multi_criteria,
)
from tsopt.dynamics import AbstractStandardFormSystem, AbstractSystem
from tsopt.gathering import gather, write_gathered
from tsopt.hessian import hessian_vector_product
from tsopt.integrate import (
    AbstractFinalCondition,
    FinalCondition,
    Solver,
    StateThreshold,
    Trajectory,
    UntilEvent,
    ZeroCrossing,
    simulate,
)
from tsopt.logs import show_progress
from tsopt.multicriteria import BoundedProblem, Lexicographic, criteria_at, epsilon_constraint
from tsopt.optim import (
    CMAES,
    LBFGSB,
    SLSQP,
    DesignProblem,
    DifferentialEvolution,
    DualAnnealing,
    MultiStartLBFGSB,
    OptimizationResult,
    TrustConstr,
    TrustNewton,
    get_optimizer,
    minimize_lockstep,
)
from tsopt.params import CONCEPTS, BoundedParameter, DesignSpace
from tsopt.sensitivity import value_and_grad
from tsopt.systems import ElasticPendulum, TetheredSatelliteSystem, TSSEnergyCriterion, TunedMassDamper, get_system

__version__ = "0.1.0"

__all__ = [
    "AbstractCriterion", "NonSmoothCriterion", "PeakValue", "TimeAboveThreshold",
    "AbstractMultiCriterion", "BoundedProblem", "GoalAttainment", "Lexicographic", "MinMax", "SlidingModeEffort",
    "criteria_at", "epsilon_constraint", "multi_criteria",
    "AbstractStandardFormSystem", "AbstractSystem", "BoundedParameter", "CMAES", "Constraint",
    "CONCEPTS", "DesignProblem", "DesignSpace", "DifferentialEvolution", "DualAnnealing", "ElasticPendulum", "LBFGSB",
    "MultiStartLBFGSB", "OptimizationResult",
    "SLSQP", "Solver", "TrustConstr", "TrustNewton", "hessian_vector_product",
    "SquaredStateIntegral", "TSSEnergyCriterion", "TetheredSatelliteSystem",
    "Trajectory", "TunedMassDamper", "WeightedSum", "get_optimizer",
    "AbstractFinalCondition", "FinalCondition", "StateThreshold", "UntilEvent", "ZeroCrossing",
    "gather", "get_system", "minimize_lockstep", "show_progress", "simulate", "value_and_grad", "write_gathered", "__version__",
]
