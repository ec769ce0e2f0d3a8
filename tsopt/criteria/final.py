"""Final conditions, eq. (3): ``H_end(t_end, y_end, z_end) = 0`` ends each simulation, as data.

A final condition is a scalar function ``H(t, x, p)`` of time, state and prepared parameters and
a count: the simulation of each batch member ends at the ``count``-th root of ``H`` (in a chosen
direction), and psi of eq. (6) is evaluated there, at that member's own ``t_end``, with its
gradient including how ``t_end`` moves with the design (:mod:`tsopt.integrate.events` says how).
:class:`UntilEvent` wraps a criterion with its final condition. Like right-hand sides and
criteria, ``H`` must be complex-analytic (the complex step).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable, Mapping

import torch

from tsopt.criteria.base import AbstractCriterion
from tsopt.criteria.nonsmooth import NonSmoothCriterion
from tsopt.dynamics.base import AbstractSystem

DIRECTIONS = {"both": 0, "rising": 1, "falling": -1}
#: how ``describe`` names a direction
_WAY = {0: "", 1: "rising ", -1: "falling "}
IF_MISSING = ("fail", "horizon")
#: Names an expression may use besides ``t``, the states and the parameters (complex-analytic).
_FUNCTIONS: dict[str, object] = {
    "sqrt": torch.sqrt, "exp": torch.exp, "log": torch.log, "sin": torch.sin, "cos": torch.cos,
    "tan": torch.tan, "tanh": torch.tanh, "arctan": torch.atan, "pi": math.pi,
}


def _ordinal(k: int) -> str:
    return f"{k}{'th' if 10 <= k % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(k % 10, 'th')}"


class AbstractFinalCondition(abc.ABC):
    """``H_end(t, x, p) = 0`` of eq. (3): the simulation ends at the ``count``-th root of ``H``.

    Args:
        count: which root ends the simulation (1: the first), counted from ``t = 0``; a zero of
            ``H`` at the start itself is not a root.
        direction: ``"both"`` (any sign change), ``"rising"`` (``H`` from negative to
            positive) or ``"falling"``; ``0``, ``1``, ``-1`` as scipy's ``event.direction``.
        if_missing: what fewer than ``count`` roots before ``system.t_end`` mean: ``"fail"`` (a
            failed design with a reason) or ``"horizon"`` (psi at ``system.t_end``).
    """

    def __init__(self, count: int = 1, direction: str | int = "both", if_missing: str = "fail") -> None:
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"final condition: count={count!r} must be an integer >= 1 (which root ends the simulation)")
        if direction in DIRECTIONS:
            direction = DIRECTIONS[direction]
        if direction not in (0, 1, -1) or isinstance(direction, bool):
            raise ValueError(f"final condition: direction={direction!r} is unknown; allowed: {list(DIRECTIONS)} or 0, 1, -1")
        if if_missing not in IF_MISSING:
            raise ValueError(f"final condition: if_missing={if_missing!r} is unknown; allowed: {list(IF_MISSING)} (fail: a "
                             "failed design; horizon: psi at system.t_end)")
        self.count, self.direction, self.if_missing = count, int(direction), if_missing

    def bind(self, system: AbstractSystem) -> None:  # noqa: B027 - an optional hook, like AbstractCriterion.bind
        """Resolve system-dependent data (state indices). Default: nothing."""

    @abc.abstractmethod
    def __call__(self, t, x: torch.Tensor, p: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``H`` ``(B,)`` at times ``t`` (s; a float or ``(B,)``) and states ``x`` ``(B, n)`` (real
        or complex torch tensors) for the prepared parameters ``p``."""

    @abc.abstractmethod
    def expression(self) -> str:
        """``H`` as a formula, for reports."""

    def describe(self) -> str:
        way = _WAY[self.direction]
        return f"{_ordinal(self.count)} {way}root of {self.expression()}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.describe()!r}, if_missing={self.if_missing!r})"


class _StateCondition(AbstractFinalCondition):
    def __init__(self, state: str, count, direction, if_missing) -> None:
        super().__init__(count, direction, if_missing)
        self.state, self.index = str(state), None

    def bind(self, system):
        self.index = system.state_index(self.state)

    def _x(self, x):
        if self.index is None:
            raise RuntimeError(f"{type(self).__name__}: call bind(system) first")
        return x[..., self.index]


class ZeroCrossing(_StateCondition):
    """The ``count``-th zero crossing of the named state: ``H = x_s``.

    Example: ``ZeroCrossing("theta", count=4)`` ends the pendulum's simulation at the 4th zero
    crossing of ``theta``.
    """

    def __init__(self, state: str = "theta", count: int = 1, direction: str | int = "both", if_missing: str = "fail") -> None:
        super().__init__(state, count, direction, if_missing)

    def __call__(self, t, x, p):
        return self._x(x)

    def expression(self) -> str:
        return self.state

    def describe(self) -> str:
        way = _WAY[self.direction]
        return f"{_ordinal(self.count)} {way}zero crossing of {self.state}"


class StateThreshold(_StateCondition):
    """The named state reaches ``value``: ``H = x_s - value`` (e.g. a depth or a length).

    Args:
        state: the state's name. value: the threshold (the state's unit).
        direction: default ``"both"``; ``"rising"`` waits for ``x_s`` to pass ``value`` upwards.
        count, if_missing: see :class:`AbstractFinalCondition`.
    """

    def __init__(self, state: str, value: float, direction: str | int = "both", count: int = 1,
                 if_missing: str = "fail") -> None:
        super().__init__(state, count, direction, if_missing)
        self.value = float(value)
        if not math.isfinite(self.value):
            raise ValueError(f"StateThreshold: value={value} must be finite")

    def __call__(self, t, x, p):
        return self._x(x) - self.value

    def expression(self) -> str:
        return f"{self.state} - {self.value:g}"

    def describe(self) -> str:
        way = _WAY[self.direction]
        return f"{_ordinal(self.count)} {way}crossing of {self.state} = {self.value:g}"


class FinalCondition(AbstractFinalCondition):
    """A general ``H(t, x, p)``: an expression or a callable.

    Args:
        expr: an expression over ``t`` (s), the state names, the prepared parameter names and
            ``sqrt exp log sin cos tan tanh arctan pi`` (Python syntax, complex-analytic), e.g.
            ``"theta_dot"`` or ``"r - 1.2 * r_eq"``.
        fun: instead: a callable ``fun(t, x, p) -> (B,)`` in torch (``x`` ``(B, n)``, ``p`` the
            prepared parameters), or its dotted path as a string.
        count, direction, if_missing: see :class:`AbstractFinalCondition`.
    """

    def __init__(self, expr: str | None = None, fun: Callable | str | None = None, count: int = 1,
                 direction: str | int = "both", if_missing: str = "fail") -> None:
        super().__init__(count, direction, if_missing)
        if (expr is None) == (fun is None):
            raise ValueError("FinalCondition needs exactly one of expr='...' or fun=<callable or dotted path>")
        self.expr, self.fun, self.states = expr, None, ()
        if expr is not None:
            try:
                self._code = compile(str(expr), "<final condition>", "eval")
            except SyntaxError as err:
                raise ValueError(f"final condition expr='{expr}' is not a valid expression: {err.msg}") from None
        else:
            if isinstance(fun, str):
                from hydra.utils import get_method

                fun = get_method(fun)
            if not callable(fun):
                raise ValueError(f"final condition fun={fun!r} is not callable")
            self.fun = fun

    def bind(self, system):
        self.states = tuple(system.state_names)
        clash = sorted(set(self.states) & (set(_FUNCTIONS) | {"t"}))
        if clash:
            raise ValueError(f"final condition: states {clash} of {type(system).__name__} shadow names of expressions")

    def __call__(self, t, x, p):
        if self.fun is not None:
            return self.fun(t, x, p)
        names = {**_FUNCTIONS, **p, "t": t, **{s: x[..., i] for i, s in enumerate(self.states)}}
        unknown = sorted(set(self._code.co_names) - set(names))
        if unknown:
            raise ValueError(f"final condition '{self.expr}' uses {unknown}: not t, states {list(self.states)}, "
                             f"parameters {sorted(p)} nor functions {sorted(_FUNCTIONS)}")
        return eval(self._code, {"__builtins__": {}}, names)  # noqa: S307 - names checked above

    def expression(self) -> str:
        return str(self.expr) if self.expr is not None else getattr(self.fun, "__name__", "H")


class UntilEvent(AbstractCriterion):
    """A criterion of eq. (6) evaluated at a final condition (eq. 3) instead of ``system.t_end``.

    :func:`tsopt.integrate.simulation` (and so :func:`tsopt.value_and_grad`, every
    :class:`tsopt.DesignProblem` and every optimizer) ends each member's simulation at the
    condition's root and differentiates through its time. In a config:
    ``system.final_condition: {_target_: tsopt.ZeroCrossing, state: theta, count: 4}``.

    Args:
        criterion: psi (a standard-form criterion; non-differentiable ones are refused).
        condition: the final condition.
    """

    def __init__(self, criterion: AbstractCriterion, condition: AbstractFinalCondition) -> None:
        super().__init__()
        if isinstance(criterion, NonSmoothCriterion):
            raise ValueError(f"UntilEvent: {type(criterion).__name__} is read off a fixed output grid; a final "
                             "condition takes a criterion of the standard form, eq. (6)")
        if not isinstance(condition, AbstractFinalCondition):
            raise ValueError(f"UntilEvent: condition={condition!r} is not a final condition (tsopt.ZeroCrossing, "
                             "tsopt.StateThreshold, tsopt.FinalCondition)")
        self.criterion, self.condition = criterion, condition
        self.n_integrands = criterion.n_integrands

    def bind(self, system):
        self.criterion.bind(system)
        self.condition.bind(system)

    def integrand(self, t, x, xdot, p):
        return self.criterion.integrand(t, x, xdot, p)

    def forward(self, t_end, x_end, integrals, p):
        return self.criterion(t_end, x_end, integrals, p)

    def surrogate(self) -> AbstractCriterion:
        """The wrapped criterion's smooth surrogate (a max-type scalarization's), at the same event."""
        smooth = self.criterion.surrogate()
        return self if smooth is self.criterion else UntilEvent(smooth, self.condition)

    def describe(self) -> str:
        return f"{self.criterion.describe()}, ending at the {self.condition.describe()}"
