"""The optimizers a config names (``optimizer=<name>``), declared in one place.

Every optimizer class is listed here, so what exists does not depend on which modules happen to
have been imported (the lexicographic driver used to add itself when :mod:`tsopt.optim.multicriteria`
was imported). A key is the optimizer's ``name``, which its records and history carry.
"""

from __future__ import annotations

from tsopt.optim.base import AbstractOptimizer
from tsopt.optim.batched import Screen
from tsopt.optim.multicriteria import Lexicographic
from tsopt.optim.population import CMAES, DifferentialEvolution, DualAnnealing
from tsopt.optim.scipy_family import LBFGSB, SLSQP, MultiStartLBFGSB, TrustConstr, TrustNewton

OPTIMIZERS: dict[str, type[AbstractOptimizer]] = {
    "lbfgsb": LBFGSB,
    "multistart": MultiStartLBFGSB,
    "screen": Screen,
    "slsqp": SLSQP,
    "trust_constr": TrustConstr,
    "cmaes": CMAES,
    "de": DifferentialEvolution,
    "dual_annealing": DualAnnealing,
    "newton": TrustNewton,
    "lexicographic": Lexicographic,
}


def get_optimizer(name: str, **kwargs) -> AbstractOptimizer:
    """Build a registered optimizer by name; raises ``KeyError`` listing the known ones."""
    if name not in OPTIMIZERS:
        raise KeyError(f"unknown optimizer '{name}'; known: {sorted(OPTIMIZERS)}")
    return OPTIMIZERS[name](**kwargs)


def register_optimizer(name: str, cls: type[AbstractOptimizer]) -> None:
    """Add an optimizer defined outside tsopt (a user's or a plug-in's) under ``name``; tsopt's own
    are declared in :data:`OPTIMIZERS` above."""
    OPTIMIZERS[name] = cls
