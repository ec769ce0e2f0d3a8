"""Several criteria in one solve, scalarized (section 2.1): weighted sum, min-max, goal attainment."""

from __future__ import annotations

import abc
import inspect
import math
from collections.abc import Sequence

import torch
from torch import nn

from tsopt.criteria.base import AbstractCriterion
from tsopt.criteria.final import UntilEvent
from tsopt.criteria.nonsmooth import NonSmoothCriterion
from tsopt.dynamics.base import namespace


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
            if isinstance(c, UntilEvent):  # eq. (3)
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
    method of :mod:`tsopt.optim.multicriteria` for the rest). :meth:`components` returns the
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
