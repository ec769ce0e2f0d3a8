"""The engine: :func:`simulate`, its settings (:class:`Solver`) and its result (:class:`Trajectory`).

- :mod:`~tsopt.integrate.simulation`: the one entry; names become objects once;
- :mod:`~tsopt.integrate.ode`: the extended state, budgets, failures, the recorded path;
- :mod:`~tsopt.integrate.backends`: one object per backend (compiled numba kernels, scipy,
  torchdiffeq), each with one ``solve``;
- :mod:`~tsopt.integrate.sensitivities`: the gradient methods (none, backprop, adjoint, forward,
  second order);
- :mod:`~tsopt.integrate.events`: simulations that end at a final condition (eq. 3);
- :mod:`~tsopt.integrate.trace`: a model's right-hand side traced into scalar code.
"""

from tsopt.integrate.ode import COMPLEX_STEP, Budget, BudgetSpent, SolvePath, to_numpy
from tsopt.integrate.sensitivities import (
    GRADIENT_METHODS,
    AbstractGradientMethod,
    Adjoint,
    Backprop,
    ForwardSensitivity,
    NoGradient,
    get_gradient_method,
    gradient_method_names,
)
from tsopt.integrate.simulation import simulate
from tsopt.integrate.solver import BACKENDS, SCIPY_METHODS, TORCHDIFFEQ_METHODS, Solver
from tsopt.integrate.trajectory import Trajectory

__all__ = [
    "BACKENDS", "COMPLEX_STEP", "GRADIENT_METHODS", "SCIPY_METHODS", "TORCHDIFFEQ_METHODS", "AbstractGradientMethod",
    "Adjoint", "Backprop", "Budget", "BudgetSpent", "ForwardSensitivity", "NoGradient", "SolvePath", "Solver",
    "Trajectory", "get_gradient_method", "gradient_method_names", "simulate", "to_numpy",
]
