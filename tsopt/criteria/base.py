"""Criteria in the standard form of eq. (6): psi = G(t_end, x_end, p) + int F dt.

The integral part is integrated by :func:`tsopt.integrate.simulation` as extra states
(quadrature), so any criterion in this form plugs in without touching the integrator. Like
right-hand sides, criteria must be complex-analytic (see :mod:`tsopt.dynamics.base`).
"""

from __future__ import annotations

import abc

import torch
from torch import nn

from tsopt.dynamics.base import AbstractSystem, Params, namespace, stack_last
from tsopt.dynamics.control import sliding_mode_acceleration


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

    def surrogate(self) -> AbstractCriterion:
        """The smooth criterion gradient optimizers minimize instead of this one (see
        :class:`tsopt.DesignProblem`); values are always this criterion's. Default: itself. A
        criterion that is not differentiable everywhere (:class:`NonSmoothCriterion`, the
        max-type scalarizations :class:`MinMax` and :class:`GoalAttainment`) returns a smooth
        one that tends to it."""
        return self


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


class SlidingModeEffort(AbstractCriterion):
    """Control effort ``psi = weight * int u''^2 dt`` of the sliding-mode suspension law, eq. (34),
    ``u'' = -k theta theta'`` (:func:`tsopt.dynamics.control.sliding_mode_acceleration`).

    Unit: ``(m/s^2)^2 s`` times ``weight``. It is zero for a zero gain, so it measures what the
    actuator spends against what the vibration criterion gains (section 2.1's multi-criteria
    example on the pendulum).

    Args:
        gain: name of the gain parameter (m/(s rad^2)). angle, angle_rate: names of the states
            the law reads (rad, rad/s). weight: scale factor.
    """

    n_integrands = 1

    def __init__(self, gain: str = "k", angle: str = "theta", angle_rate: str = "theta_dot", weight: float = 1.0) -> None:
        super().__init__()
        self.gain, self.angle, self.angle_rate, self.weight = gain, angle, angle_rate, float(weight)
        self.indices: tuple[int, int] | None = None

    def bind(self, system: AbstractSystem) -> None:
        self.indices = (system.state_index(self.angle), system.state_index(self.angle_rate))

    def integrand(self, t, x, xdot, p):
        if self.gain not in p:
            raise ValueError(f"SlidingModeEffort: gain='{self.gain}' is not a parameter of the system; "
                             f"allowed: {sorted(p)}")
        i, j = self.indices
        u = sliding_mode_acceleration(p[self.gain], x[..., i], x[..., j])  # eq. (34)
        return stack_last(namespace(x), [u * u if self.weight == 1.0 else self.weight * u * u])

    def describe(self) -> str:
        w = "" if self.weight == 1.0 else f"{self.weight:g} * "
        return f"{w}int_0^T ({self.gain} {self.angle} {self.angle_rate})^2 dt"  # u''^2, eq. (34)
