"""Non-differentiable criteria (the paper's max-value and threshold functions) and their smooth surrogates."""

from __future__ import annotations

import abc

import torch

from tsopt.criteria.base import AbstractCriterion
from tsopt.dynamics.base import AbstractSystem, namespace


class NonSmoothCriterion(AbstractCriterion):
    """A criterion that is not differentiable in the design (the paper's max-value and threshold
    functions): its value comes from the trajectory on a fine output grid
    (:meth:`from_trajectory`), not from integrals, and it has no gradient.

    Stochastic optimizers use it as it is. Gradient optimizers get :meth:`surrogate`, a smooth
    criterion of the standard form that tends to it (the problem switches automatically, see
    :class:`tsopt.DesignProblem`), and a study re-evaluates every optimum on the true criterion
    (``psi_tight``).

    Args:
        grid: output points over ``[0, t_end]`` on which the trajectory is sampled (the true
            value's resolution; a peak between two points is missed by at most its curvature
            times ``dt^2 / 8``).
    """

    n_integrands = 0

    def __init__(self, grid: int = 4001) -> None:
        super().__init__()
        if int(grid) < 2:
            raise ValueError(f"{type(self).__name__}: grid={grid} needs at least 2 output points")
        self.grid = int(grid)

    @abc.abstractmethod
    def from_trajectory(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """psi ``(B,)`` from the states ``x`` ``(T, B, n)`` at the times ``t`` ``(T,)``."""

    @abc.abstractmethod
    def surrogate(self) -> AbstractCriterion:
        """The smooth criterion that gradient optimizers minimize instead."""


class _StateCriterion:
    def _bind_state(self, system: AbstractSystem) -> None:
        self.index = system.state_index(self.state)


class PeakValue(_StateCriterion, NonSmoothCriterion):
    """``psi = max_t |x_s(t)|``, the paper's max-value function, on the output grid.

    Surrogate: the ``2q``-mean ``psi_q = (1/T int x_s^(2q) dt)^(1/(2q))``, which is smooth, never
    above the peak, and tends to it as ``q`` grows (for a decaying oscillation more slowly than
    for a plateau: the mean weights how long the signal stays near its peak).

    Args:
        state: name of the state component. q: the surrogate's exponent half (``2q``-mean).
        grid: see :class:`NonSmoothCriterion`.
    """

    def __init__(self, state: str = "theta", q: int = 8, grid: int = 4001) -> None:
        super().__init__(grid)
        if int(q) < 1:
            raise ValueError(f"PeakValue: q={q} must be an integer >= 1")
        self.state, self.q, self.index = state, int(q), None

    def bind(self, system):
        self._bind_state(system)

    def from_trajectory(self, t, x):
        return x[..., self.index].abs().amax(0)

    def surrogate(self) -> AbstractCriterion:
        return _PowerMean(self.state, self.q)

    def describe(self) -> str:
        return f"max_t |{self.state}(t)| (gradient optimizers: ({2 * self.q}-mean)"


class _PowerMean(_StateCriterion, AbstractCriterion):
    """``(1/T int x_s^(2q) dt)^(1/(2q))``: the surrogate of :class:`PeakValue`."""

    n_integrands = 1

    def __init__(self, state: str, q: int) -> None:
        super().__init__()
        self.state, self.q, self.index, self.t_end = state, int(q), None, float("nan")

    def bind(self, system):
        self._bind_state(system)
        self.t_end = float(system.t_end)

    def integrand(self, t, x, xdot, p):
        s = x[..., self.index : self.index + 1]
        return s ** (2 * self.q)

    def combine(self, g, integrals):
        return (integrals.sum(-1) / self.t_end) ** (1.0 / (2 * self.q))

    def describe(self) -> str:
        return f"(1/T int {self.state}^{2 * self.q} dt)^(1/{2 * self.q})"


class TimeAboveThreshold(_StateCriterion, NonSmoothCriterion):
    """``psi = int H(|x_s| - c) dt``: how long ``|x_s|`` exceeds the threshold ``c`` (s), the
    paper's threshold function, by the trapezoidal rule on the output grid.

    Surrogate: ``int sigma((x_s^2 - c^2) / (w c^2)) dt`` with the logistic ``sigma`` written as
    ``(1 + tanh(z / 2)) / 2`` (analytic), which tends to the step as the relative width ``w``
    shrinks.

    Args:
        state: name of the state component. threshold: ``c`` (the state's unit).
        width: ``w``, the surrogate's relative transition width. grid: see :class:`NonSmoothCriterion`.
    """

    def __init__(self, state: str = "theta", threshold: float = 0.1, width: float = 0.05, grid: int = 4001) -> None:
        super().__init__(grid)
        if not float(threshold) > 0 or not float(width) > 0:
            raise ValueError(f"TimeAboveThreshold: threshold={threshold} and width={width} must be > 0")
        self.state, self.threshold, self.width, self.index = state, float(threshold), float(width), None

    def bind(self, system):
        self._bind_state(system)

    def from_trajectory(self, t, x):
        above = (x[..., self.index].abs() > self.threshold).to(x.dtype)  # (T, B)
        dt = (t[1:] - t[:-1])[:, None]
        return (0.5 * (above[1:] + above[:-1]) * dt).sum(0)

    def surrogate(self) -> AbstractCriterion:
        return _SmoothStepIntegral(self.state, self.threshold, self.width)

    def describe(self) -> str:
        return f"int H(|{self.state}| - {self.threshold:g}) dt (gradient optimizers: logistic, width {self.width:g})"


class _SmoothStepIntegral(_StateCriterion, AbstractCriterion):
    """``int (1 + tanh((x^2 - c^2) / (2 w c^2))) / 2 dt``: the surrogate of :class:`TimeAboveThreshold`."""

    n_integrands = 1

    def __init__(self, state: str, threshold: float, width: float) -> None:
        super().__init__()
        self.state, self.threshold, self.width, self.index = state, threshold, width, None

    def bind(self, system):
        self._bind_state(system)

    def integrand(self, t, x, xdot, p):
        s = x[..., self.index : self.index + 1]
        c2 = self.threshold * self.threshold
        return 0.5 * (1.0 + namespace(x).tanh((s * s - c2) / (2.0 * self.width * c2)))

    def describe(self) -> str:
        return f"int logistic(({self.state}^2 - {self.threshold:g}^2) / ({self.width:g} {self.threshold:g}^2)) dt"
