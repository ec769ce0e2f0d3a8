"""Design problems and the optimizers that solve them."""

from tsopt.optim.base import AbstractOptimizer
from tsopt.optim.batched import Screen
from tsopt.optim.population import CMAES, CMAESRun, DifferentialEvolution, DualAnnealing, minimize_lockstep
from tsopt.optim.problem import DEFAULT_FAILURE_PENALTY, DesignProblem, evaluate_many, psi_and_reasons_at_many, psi_at_many
from tsopt.optim.registry import OPTIMIZERS, get_optimizer, register_optimizer
from tsopt.optim.result import OptimizationResult
from tsopt.optim.scipy_family import LBFGSB, SLSQP, MultiStartLBFGSB, TrustConstr, TrustNewton

__all__ = [
    "AbstractOptimizer", "CMAES", "CMAESRun", "DEFAULT_FAILURE_PENALTY", "DesignProblem", "DifferentialEvolution",
    "DualAnnealing", "LBFGSB", "MultiStartLBFGSB",
    "OPTIMIZERS", "OptimizationResult", "SLSQP", "Screen", "TrustConstr", "TrustNewton",
    "evaluate_many", "get_optimizer", "minimize_lockstep", "psi_and_reasons_at_many", "psi_at_many",
    "register_optimizer",
]
