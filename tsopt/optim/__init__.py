"""Design problems and the optimizers that solve them."""

from tsopt.optim.optimizers import (
    CMAES,
    LBFGSB,
    OPTIMIZERS,
    SLSQP,
    AbstractOptimizer,
    CMAESRun,
    DifferentialEvolution,
    DualAnnealing,
    MultiStartLBFGSB,
    TrustConstr,
    TrustNewton,
    get_optimizer,
    minimize_lockstep,
    register_optimizer,
)
from tsopt.optim.problem import DEFAULT_FAILURE_PENALTY, DesignProblem, evaluate_many, psi_at_many
from tsopt.optim.result import OptimizationResult

__all__ = [
    "AbstractOptimizer", "CMAES", "CMAESRun", "DEFAULT_FAILURE_PENALTY", "DesignProblem", "DifferentialEvolution",
    "DualAnnealing", "LBFGSB", "MultiStartLBFGSB",
    "OPTIMIZERS", "OptimizationResult", "SLSQP", "TrustConstr", "TrustNewton",
    "evaluate_many", "get_optimizer", "minimize_lockstep", "psi_at_many",
    "register_optimizer",
]
