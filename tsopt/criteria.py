"""Optimization criteria in the standard form of eq. (6): psi = G(t_end, x_end, p) + int F dt.

The integral part is integrated by :func:`tsopt.integrate.simulate` as extra states
(quadrature), so any criterion in this form plugs in without touching the integrator. Like
right-hand sides, criteria must be complex-analytic (see :mod:`tsopt.dynamics.base`).
"""

from __future__ import annotations

import abc
import inspect
import math
from collections.abc import Sequence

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


class AbstractMultiCriterion(AbstractCriterion):
    """A vector of criteria ``psi_i = G_i + int F_i dt`` (eq. 6, ``i = 1..n``) scalarized into
    ``psi_res`` (section 2.1).

    All members are integrated in ONE simulation: their integrands are concatenated as extra
    states, and :meth:`vector` recovers every ``psi_i`` from that solve's integrals.
    Subclasses implement :meth:`scalarize`. Members must be of the standard form (a
    :class:`NonSmoothCriterion` is computed from a sampled trajectory, not from integrals: give
    its :meth:`~NonSmoothCriterion.surrogate` instead).

    Args:
        criteria: the members ``psi_1..psi_n`` (n >= 1).
    """

    def __init__(self, criteria: Sequence[AbstractCriterion]) -> None:
        super().__init__()
        criteria = list(criteria)
        if not criteria:
            raise ValueError(f"{type(self).__name__}: give at least one criterion")
        for i, c in enumerate(criteria):
            if not isinstance(c, AbstractCriterion):
                raise ValueError(f"{type(self).__name__}: criteria[{i}]={c!r} is not a criterion (tsopt.AbstractCriterion)")
            if isinstance(c, NonSmoothCriterion):
                raise ValueError(
                    f"{type(self).__name__}: criteria[{i}] is {type(c).__name__}, computed from a sampled trajectory, "
                    "which cannot share the members' one solve; use its smooth criterion.surrogate()"
                )
            if getattr(c, "condition", None) is not None and hasattr(c, "criterion"):  # an UntilEvent (eq. 3)
                raise ValueError(
                    f"{type(self).__name__}: criteria[{i}] ends at a final condition, which the members' one solve "
                    "cannot honour per member; give the final condition to the whole criterion "
                    "(system.final_condition, or tsopt.UntilEvent around the multi-criterion)"
                )
        self.members = nn.ModuleList(criteria)
        self.n_integrands = sum(c.n_integrands for c in criteria)

    @property
    def n_criteria(self) -> int:
        return len(self.members)

    def names(self) -> list[str]:
        """The members' formulas, in order."""
        return [c.describe() for c in self.members]

    def bind(self, system):
        for c in self.members:
            c.bind(system)

    def integrand(self, t, x, xdot, p):
        return namespace(x).concatenate([c.integrand(t, x, xdot, p) for c in self.members], axis=-1)

    def components(self, t_end, x_end, integrals, p) -> list[torch.Tensor]:
        """``[psi_1, ..., psi_n]``, each ``(B,)``, from one solve's final state and integrals."""
        out, i = [], 0
        for c in self.members:
            n = c.n_integrands
            out.append(torch.as_tensor(c(t_end, x_end, integrals[..., i : i + n], p)).expand(x_end.shape[:-1]))
            i += n
        return out

    def vector(self, t_end, x_end, integrals, p) -> torch.Tensor:
        """The criteria vector ``(B, n)``."""
        return torch.stack(self.components(t_end, x_end, integrals, p), dim=-1)

    @abc.abstractmethod
    def scalarize(self, psi: torch.Tensor) -> torch.Tensor:
        """``psi_res`` ``(B,)`` from the criteria vector ``psi`` ``(B, n)``. Must be complex-analytic
        where it is smooth: the forward sensitivities evaluate it at complex-step perturbations."""

    def forward(self, t_end, x_end, integrals, p):
        return self.scalarize(self.vector(t_end, x_end, integrals, p))


def _floats(owner: str, key: str, values, n: int, default: float | None = None, positive: bool = False) -> list[float]:
    """``values`` as ``n`` finite floats (``None``: ``default`` each), or a ValueError naming the key."""
    if values is None:
        if default is None:
            raise ValueError(f"{owner}: {key} is required, one number per criterion ({n})")
        return [float(default)] * n
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{owner}: {len(out)} {key} for {n} criteria; give one per criterion")
    for i, v in enumerate(out):
        if not math.isfinite(v) or (positive and not v > 0):
            raise ValueError(f"{owner}: {key}[{i}]={v} must be a finite number{' > 0' if positive else ''}")
    return out


class WeightedSum(AbstractMultiCriterion):
    """Multi-criteria scalarization ``psi_res = sum_i w_i psi_i`` (section 2.1).

    Smooth; its minimizers over all weights ``w_i > 0`` are Pareto optimal, but it reaches only
    the convex part of a Pareto front (use :class:`GoalAttainment` or the epsilon-constraint
    method of :mod:`tsopt.multicriteria` for the rest). :meth:`components` returns the
    individual ``psi_i`` for reporting.

    Args:
        criteria: the members. weights: one ``w_i`` per member (default: all 1).
    """

    def __init__(self, criteria: Sequence[AbstractCriterion], weights: Sequence[float] | None = None) -> None:
        criteria = list(criteria)
        if weights is not None and len(criteria) != len(weights):
            raise ValueError(
                f"WeightedSum: {len(criteria)} criteria but {len(weights)} weights; give one "
                "weight per criterion"
            )
        super().__init__(criteria)
        self.weights = _floats("WeightedSum", "weights", weights, len(criteria), default=1.0)

    def describe(self) -> str:
        return " + ".join(f"{w:g} ({c.describe()})" for w, c in zip(self.weights, self.members))

    def scalarize(self, psi):
        return sum(w * psi[..., i] for i, w in enumerate(self.weights))


def _active(f: torch.Tensor) -> torch.Tensor:
    """``max_i f_i`` ``(B,)`` of ``f`` ``(B, n)``, taken as the active term itself (the largest real
    part), so that a complex-step or autograd derivative is the active term's: a subgradient."""
    i = f.real.argmax(-1, keepdim=True) if f.is_complex() else f.argmax(-1, keepdim=True)
    return f.gather(-1, i).squeeze(-1)


def _kreisselmeier_steinhauser(f: torch.Tensor, rho: float) -> torch.Tensor:
    """``KS_rho(f) = (1/rho) ln sum_i exp(rho f_i)``, written as ``m + (1/rho) ln sum_i exp(rho (f_i - m))``
    with the real constant ``m = max_i Re f_i`` (no overflow; a constant shift leaves the
    complex-step and autograd derivatives exact)."""
    m = (f.real if f.is_complex() else f).detach().amax(-1, keepdim=True)
    return m.squeeze(-1) + torch.log(torch.exp(rho * (f - m)).sum(-1)) / rho


class MinMax(AbstractMultiCriterion):
    """Min-max scalarization ``psi_res = max_i w_i (psi_i - z_i) / s_i`` (section 2.1).

    ``z`` (``reference``) and ``s`` (``scale``) normalize the criteria: with the utopia point
    (each criterion's own minimum) as ``z`` and the nadir minus the utopia as ``s``, every term
    runs over about ``[0, 1]`` (the normalized min-max, Stadler's and Eberhard's references of
    section 2.1). Its minimizers are weakly Pareto optimal and, unlike a weighted sum's, reach
    non-convex parts of a front.

    The max is not differentiable where two terms are equal (where the optimum usually lies).
    Values (and stochastic optimizers) use the max itself; gradient optimizers get
    :meth:`surrogate`, the Kreisselmeier-Steinhauser function
    ``KS_rho = (1/rho) ln sum_i exp(rho f_i)`` of the terms ``f_i``, smooth, never below the
    max and at most ``ln(n) / rho`` above it (``rho`` in the unit of ``1 / f``, dimensionless
    for normalized terms); a study reports the true value at the optimum (``psi_tight``).

    Args:
        criteria: the members. weights: ``w_i > 0`` (default all 1). reference: ``z_i``
            (default 0). scale: ``s_i > 0`` (default 1). rho: the surrogate's sharpness (> 0).
    """

    def __init__(self, criteria: Sequence[AbstractCriterion], weights: Sequence[float] | None = None,
                 reference: Sequence[float] | None = None, scale: Sequence[float] | None = None,
                 rho: float = 100.0) -> None:
        super().__init__(criteria)
        name, n = type(self).__name__, self.n_criteria
        self.weights = _floats(name, "weights", weights, n, default=1.0, positive=True)
        self.reference = _floats(name, "reference", reference, n, default=0.0)
        self.scale = _floats(name, "scale", scale, n, default=1.0, positive=True)
        if not (math.isfinite(float(rho)) and float(rho) > 0):
            raise ValueError(f"{name}: rho={rho} must be a finite number > 0 (the surrogate's sharpness)")
        self.rho = float(rho)

    def terms(self, psi: torch.Tensor) -> torch.Tensor:
        """``f_i = w_i (psi_i - z_i) / s_i`` ``(B, n)``."""
        a = torch.tensor([w / s for w, s in zip(self.weights, self.scale)], dtype=torch.float64, device=psi.device)
        z = torch.tensor(self.reference, dtype=torch.float64, device=psi.device)
        return (psi - z) * a

    def scalarize(self, psi):
        return _active(self.terms(psi))

    def surrogate(self) -> AbstractCriterion:
        return _SmoothMax(self)

    def _terms_text(self) -> list[str]:
        out = []
        for c, w, z, s in zip(self.members, self.weights, self.reference, self.scale):
            num = c.describe() if z == 0 else f"{c.describe()} - {z:g}"
            fac = w / s
            out.append(f"({num})" if fac == 1.0 else f"{fac:g} ({num})")
        return out

    def describe(self) -> str:
        return "max[" + ", ".join(self._terms_text()) + "]"


class GoalAttainment(MinMax):
    """Goal attainment (goal programming, Gembicki's form): ``psi_res = max_i (psi_i - g_i) / w_i``,
    the smallest attainment factor ``gamma`` with ``psi_i <= g_i + w_i gamma`` for all ``i``
    (section 2.1).

    ``gamma < 0`` means every goal is beaten. The weights set the direction in criterion space
    along which the design moves towards (or past) the goals: with the goals at the utopia point
    and the weights along a direction, the optimum is where that ray meets the Pareto front,
    convex or not. Default weights ``|g_i|`` make ``gamma`` the relative under-attainment (as
    MATLAB's ``fgoalattain`` advises). Non-smooth like :class:`MinMax`, with the same
    Kreisselmeier-Steinhauser :meth:`surrogate` for gradient optimizers.

    Args:
        criteria: the members. goals: ``g_i``. weights: ``w_i > 0`` (default ``|g_i|``).
        rho: the surrogate's sharpness (> 0, in the unit of ``1 / gamma``).
    """

    def __init__(self, criteria: Sequence[AbstractCriterion], goals: Sequence[float],
                 weights: Sequence[float] | None = None, rho: float = 100.0) -> None:
        criteria = list(criteria)
        goals = _floats("GoalAttainment", "goals", goals, len(criteria))
        if weights is None:
            if any(g == 0 for g in goals):
                raise ValueError(f"GoalAttainment: goals={goals} contain 0, so the default weights |g_i| vanish; "
                                 "give weights, one > 0 per criterion")
            weights = [abs(g) for g in goals]
        weights = _floats("GoalAttainment", "weights", weights, len(criteria), positive=True)
        super().__init__(criteria, weights=None, reference=goals, scale=weights, rho=rho)
        self.goals, self.goal_weights = goals, weights

    def describe(self) -> str:
        return "goal attainment max[" + ", ".join(self._terms_text()) + "]"


class _SmoothMax(AbstractMultiCriterion):
    """``KS_rho(f(psi))``: the smooth surrogate of a :class:`MinMax` / :class:`GoalAttainment`."""

    def __init__(self, base: MinMax) -> None:
        super().__init__(list(base.members))
        self.base_terms, self.rho, self.text = base.terms, base.rho, base.describe()

    def scalarize(self, psi):
        return _kreisselmeier_steinhauser(self.base_terms(psi), self.rho)

    def describe(self) -> str:
        return f"KS_{self.rho:g} smooth {self.text}"


#: multi-criteria scalarizations by name (the ``scalarization`` key of :func:`multi_criteria`)
SCALARIZATIONS: dict[str, type[AbstractMultiCriterion]] = {
    "weighted_sum": WeightedSum, "min_max": MinMax, "goal_attainment": GoalAttainment,
}


def register_scalarization(name: str, cls: type[AbstractMultiCriterion]) -> None:
    """Make ``cls`` selectable as ``scalarization: <name>``."""
    SCALARIZATIONS[name] = cls


def get_scalarization(name: str) -> type[AbstractMultiCriterion]:
    if name not in SCALARIZATIONS:
        raise ValueError(f"scalarization='{name}' is unknown; allowed: {sorted(SCALARIZATIONS)} (the hierarchical "
                         "method is an optimizer: optimizer=lexicographic)")
    return SCALARIZATIONS[name]


def multi_criteria(criteria: Sequence[AbstractCriterion], scalarization: str = "weighted_sum", **settings) -> AbstractMultiCriterion:
    """A vector of criteria with one of :data:`SCALARIZATIONS`, the config entry point
    (``_target_: tsopt.multi_criteria``), so that ``system.criterion.scalarization=min_max``
    switches the method. ``settings`` are the class's keywords (``weights``, ``goals``,
    ``reference``, ``scale``, ``rho``); ``None`` ones are left at the class's default, and one the
    method does not take is an error that names it.
    """
    cls = get_scalarization(scalarization)
    allowed = [k for k in inspect.signature(cls.__init__).parameters if k not in ("self", "criteria")]
    given = {k: v for k, v in settings.items() if v is not None}
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ValueError(f"scalarization={scalarization} does not take {unknown}; it takes {allowed} "
                         "(set the others to null)")
    return cls(list(criteria), **given)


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
