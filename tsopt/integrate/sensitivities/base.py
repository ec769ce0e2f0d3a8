"""The contract of a gradient method: how a solve yields d psi / d p."""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from tsopt.integrate.backends import AbstractBackend
from tsopt.integrate.ode import Budget, SolvePath
from tsopt.integrate.solver import Solver


@dataclass
class Problem:
    """One simulation, as :func:`tsopt.integrate.simulation` hands it to a gradient method.

    Attributes:
        system, criterion: the model and its bound criterion.
        values: the parameter values (design parameters and constants), each 0-d or ``(B,)``.
        batch: ``B``. t: the output times ``(T,)`` (s). t_given: the caller asked for them.
        solver: the settings. budget: the solve's budget. counter: ``[evaluations]``.
        prepared: ``system.prepare(values)`` (computed once: the backend's choice reads it too).
    """

    system: object
    criterion: object
    values: Mapping[str, torch.Tensor]
    batch: int
    t: torch.Tensor
    t_given: bool
    solver: Solver
    budget: Budget
    counter: list
    prepared: Mapping[str, torch.Tensor]


@dataclass
class Solution:
    """What a gradient method's solve returns to :func:`simulate`.

    ``x`` ``(T, B, n)``, ``q`` ``(T, B, n_F)``, ``psi`` ``(B,)``, the prepared parameters
    ``params`` (real parts), the output times ``t`` (a method may densify them), a failure reason
    per member (``""`` where it succeeded), the path that ran, and for forward sensitivities
    ``dpsi`` / ``dx``.
    """

    t: torch.Tensor
    x: torch.Tensor
    q: torch.Tensor
    psi: torch.Tensor
    params: dict[str, torch.Tensor]
    reasons: list[str]
    path: SolvePath
    dpsi: dict[str, torch.Tensor] | None = None
    dx: dict[str, torch.Tensor] | None = None
    stats: dict = dataclasses.field(default_factory=dict)


class AbstractGradientMethod(abc.ABC):
    """A gradient method: :meth:`solve` integrates state and criterion (and whatever the method
    needs for d psi / d p) on the backend :func:`tsopt.integrate.backends.resolve` picked for its
    :attr:`kind` and :attr:`autograd`, and returns a :class:`Solution`."""

    name: str = ""
    #: the task kind it integrates: ``"values"``, ``"forward"``
    kind: str = "values"
    #: how torch differentiates the solve: None, ``"backprop"`` or ``"adjoint"``
    autograd: str | None = None

    def check(self, solver: Solver) -> None:
        """Raise a ValueError naming the setting if this method cannot run with ``solver``."""
        if self.autograd is not None and solver.backend != "torchdiffeq":
            raise ValueError(
                f"sensitivity='{self.name}' differentiates through the integrator and needs "
                f"solver.backend='torchdiffeq' (got '{solver.backend}'), e.g. solver=dopri8; use "
                "sensitivity='forward' with the scipy backend"
            )

    @abc.abstractmethod
    def solve(self, problem: Problem, backend: AbstractBackend) -> Solution:
        """Integrate ``problem``'s designs over its times on ``backend``."""
