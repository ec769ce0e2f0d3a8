"""How a solve yields d psi / d p: one object per gradient method, passed to
:func:`tsopt.integrate.simulation` as ``sensitivity=`` (diffrax's ``diffeqsolve(..., adjoint=)``
is the model: the method is an argument object, not a string branch).

- :class:`NoGradient`: values only (``sensitivity=None``);
- :class:`Backprop`, :class:`Adjoint`: reverse-mode autograd through torchdiffeq
  (:mod:`~tsopt.integrate.sensitivities.autograd`);
- :class:`ForwardSensitivity`: the sensitivity equations integrated with the state
  (:mod:`~tsopt.integrate.sensitivities.forward`);
- :func:`solve_second_order`: directional second-order sensitivities, Hessian-vector products
  (:mod:`~tsopt.integrate.sensitivities.second_order`).

:func:`get_gradient_method` is the one place that turns a name into an object and checks it
against the solver.
"""

from __future__ import annotations

from collections.abc import Sequence

from tsopt.integrate.sensitivities.autograd import Adjoint, Backprop, NoGradient
from tsopt.integrate.sensitivities.base import AbstractGradientMethod, Problem, Solution
from tsopt.integrate.sensitivities.forward import ForwardSensitivity, complex_directions
from tsopt.integrate.sensitivities.second_order import SecondOrder, solve_second_order
from tsopt.integrate.solver import Solver

#: the gradient methods by name (``simulate(sensitivity=...)``; ``None``: values only)
GRADIENT_METHODS: dict[str, type[AbstractGradientMethod]] = {
    "backprop": Backprop, "adjoint": Adjoint, "forward": ForwardSensitivity,
}

__all__ = [
    "AbstractGradientMethod", "Adjoint", "Backprop", "ForwardSensitivity", "GRADIENT_METHODS", "NoGradient", "Problem",
    "SecondOrder", "Solution", "complex_directions", "get_gradient_method", "gradient_method_names", "solve_second_order",
]


def gradient_method_names() -> list[str | None]:
    """The names ``simulate(sensitivity=...)`` accepts (``None``: values only)."""
    return [None, *GRADIENT_METHODS]


def get_gradient_method(sensitivity, solver: Solver, wrt: Sequence[str] = ()) -> AbstractGradientMethod:
    """The gradient method object for a name (or an object, returned as is), checked against
    ``solver``; ``wrt`` is given to the forward sensitivities.

    Raises:
        ValueError: for an unknown name, or a method the solver's backend cannot run.
    """
    if sensitivity is None:
        method: AbstractGradientMethod = NoGradient()
    elif isinstance(sensitivity, AbstractGradientMethod):
        method = sensitivity
    else:
        if sensitivity not in GRADIENT_METHODS:
            raise ValueError(f"sensitivity='{sensitivity}' is unknown; allowed: {gradient_method_names()}")
        cls = GRADIENT_METHODS[sensitivity]
        method = cls(wrt) if cls is ForwardSensitivity else cls()
    method.check(solver)
    return method
