"""tsopt: differentiable-physics optimization of nonlinear structural vibration control.

The public API; see the README for a walk-through.
"""

from tsopt.criteria import (
    AbstractCriterion,
    AbstractFinalCondition,
    AbstractMultiCriterion,
    FinalCondition,
    GoalAttainment,
    MinMax,
    NonSmoothCriterion,
    PeakValue,
    SlidingModeEffort,
    SquaredStateIntegral,
    StateThreshold,
    TimeAboveThreshold,
    UntilEvent,
    WeightedSum,
    ZeroCrossing,
    multi_criteria,
)
from tsopt.dynamics import AbstractStandardFormSystem, AbstractSystem
from tsopt.integrate import SolvePath, Solver, Trajectory, simulate
from tsopt.optim import (
    CMAES,
    LBFGSB,
    SLSQP,
    DesignProblem,
    DifferentialEvolution,
    DualAnnealing,
    MultiStartLBFGSB,
    OptimizationResult,
    Screen,
    TrustConstr,
    TrustNewton,
    get_optimizer,
    minimize_lockstep,
)
from tsopt.optim.constraints import Constraint
from tsopt.optim.gradients import value_and_grad
from tsopt.optim.hessian import hessian_vector_product
from tsopt.optim.multicriteria import BoundedProblem, Lexicographic, criteria_at, epsilon_constraint, non_dominated
from tsopt.params import CONCEPTS, BoundedParameter, DesignSpace
from tsopt.studies.logs import show_progress
from tsopt.studies.tracking.gather import gather, write_gathered
from tsopt.systems import ElasticPendulum, TetheredSatelliteSystem, TSSEnergyCriterion, TunedMassDamper, get_system

__version__ = "0.1.0"

__all__ = [
    "AbstractCriterion", "NonSmoothCriterion", "PeakValue", "TimeAboveThreshold",
    "AbstractMultiCriterion", "BoundedProblem", "GoalAttainment", "Lexicographic", "MinMax", "SlidingModeEffort",
    "criteria_at", "epsilon_constraint", "multi_criteria", "non_dominated",
    "AbstractStandardFormSystem", "AbstractSystem", "BoundedParameter", "CMAES", "Constraint",
    "CONCEPTS", "DesignProblem", "DesignSpace", "DifferentialEvolution", "DualAnnealing", "ElasticPendulum", "LBFGSB",
    "MultiStartLBFGSB", "OptimizationResult", "Screen",
    "SLSQP", "SolvePath", "Solver", "TrustConstr", "TrustNewton", "hessian_vector_product",
    "SquaredStateIntegral", "TSSEnergyCriterion", "TetheredSatelliteSystem",
    "Trajectory", "TunedMassDamper", "WeightedSum", "get_optimizer",
    "AbstractFinalCondition", "FinalCondition", "StateThreshold", "UntilEvent", "ZeroCrossing",
    "gather", "get_system", "minimize_lockstep", "show_progress", "simulate", "value_and_grad", "write_gathered", "__version__",
]
