"""Optimization criteria in the standard form of eq. (6): psi = G(t_end, x_end, p) + int F dt.

The integral part is integrated by :func:`tsopt.integrate.simulate` as extra states
(quadrature), so any criterion in this form plugs in without touching the integrator. Like
right-hand sides, criteria must be complex-analytic (see :mod:`tsopt.dynamics.base`).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import torch
from torch import nn

from tsopt.dynamics.base import AbstractSystem, Params, namespace


class AbstractCriterion(nn.Module, abc.ABC):
    """A criterion ``psi = G(t_end, x_end, p) + sum_i int F_i dt``.

    Subclasses set ``n_integrands`` and implement :meth:`integrand` and/or :meth:`terminal`.
    :meth:`bind` is called with the system before a simulation, to resolve state names.
    """

    n_integrands: int = 0

    def bind(self, system: AbstractSystem) -> None:
        """Resolve system-dependent data (e.g. state indices). Default: nothing."""

    def integrand(self, t, x: torch.Tensor, xdot: torch.Tensor, p: Params) -> torch.Tensor:
        """``F`` of eq. (6): ``(B, n_integrands)`` from states ``x`` and rates ``xdot`` ``(B, n)``."""
        return namespace(x).zeros(x.shape[:-1] + (0,), dtype=x.dtype)

    def terminal(self, t_end: float, x_end: torch.Tensor, p: Params) -> torch.Tensor | float:
        """``G`` of eq. (6): ``(B,)`` from the final state. Default: 0."""
        return 0.0

    def combine(self, g, integrals: torch.Tensor) -> torch.Tensor:
        """``psi`` from ``G`` and the integrals ``(B, n_integrands)``. Default: their sum."""
        return g + integrals.sum(-1)

    def forward(self, t_end: float, x_end: torch.Tensor, integrals: torch.Tensor, p: Params) -> torch.Tensor:
        """``psi`` ``(B,)``."""
        return self.combine(self.terminal(t_end, x_end, p), integrals)

    def describe(self) -> str:
        """The criterion as a formula, for reports. Default: the class name."""
        return type(self).__name__


class SquaredStateIntegral(AbstractCriterion):
    """``psi = weight * int x_s^2 dt`` for one named state, e.g. eq. (43) with ``state="theta"``.

    Args:
        state: name of the state component (see the system's ``state_names``).
        weight: scale factor (unit of psi per unit of ``x_s^2 s``).
    """

    n_integrands = 1

    def __init__(self, state: str = "theta", weight: float = 1.0) -> None:
        super().__init__()
        self.state = state
        self.weight = float(weight)
        self.index: int | None = None

    def bind(self, system: AbstractSystem) -> None:
        self.index = system.state_index(self.state)

    def describe(self) -> str:
        return f"{'' if self.weight == 1.0 else f'{self.weight:g} * '}int_0^T {self.state}^2 dt"

    def integrand(self, t, x, xdot, p):
        s = x[..., self.index : self.index + 1]
        return s * s if self.weight == 1.0 else self.weight * s * s


class WeightedSum(AbstractCriterion):
    """Multi-criteria scalarization ``psi_res = sum_i w_i psi_i`` (section 2.1).

    Each member keeps its own integrands; :meth:`components` returns the individual
    ``psi_i`` for reporting.
    """

    def __init__(self, criteria: Sequence[AbstractCriterion], weights: Sequence[float]) -> None:
        super().__init__()
        if len(criteria) != len(weights) or not criteria:
            raise ValueError(
                f"WeightedSum: {len(criteria)} criteria but {len(weights)} weights; give one "
                "weight per criterion"
            )
        self.members = nn.ModuleList(criteria)
        self.weights = [float(w) for w in weights]
        self.n_integrands = sum(c.n_integrands for c in criteria)

    def bind(self, system):
        for c in self.members:
            c.bind(system)

    def integrand(self, t, x, xdot, p):
        return namespace(x).concatenate([c.integrand(t, x, xdot, p) for c in self.members], axis=-1)

    def components(self, t_end, x_end, integrals, p) -> list[torch.Tensor]:
        out, i = [], 0
        for c in self.members:
            n = c.n_integrands
            out.append(c(t_end, x_end, integrals[..., i : i + n], p))
            i += n
        return out

    def describe(self) -> str:
        return " + ".join(f"{w:g} ({c.describe()})" for w, c in zip(self.weights, self.members))

    def forward(self, t_end, x_end, integrals, p):
        parts = self.components(t_end, x_end, integrals, p)
        return sum(w * psi for w, psi in zip(self.weights, parts))
