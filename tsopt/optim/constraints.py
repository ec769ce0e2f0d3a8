"""Constraints on the design variables, eqs. (4), (5) and (7): ``h(p) >= 0`` and ``g(p) = 0``.

A :class:`Constraint` is a function of the *physical* design parameters (all of them: free ones
and frozen ones at nominal), written either as an expression over the parameter names
(``"40 - c - 5 * k"``) or as a Python callable (``fun=mypkg.limits.stroke`` in Python, or its
dotted path in a config). It is evaluated in torch, so the optimizers get exact gradients of the
constraints by autograd, in the same scaled coordinates ``u`` as psi's
(:class:`~tsopt.params.DesignSpace`).

Constraints are cheap (no simulation); what each optimizer does with them:
SLSQP and trust-constr pass them to scipy with their Jacobians; CMA-ES uses pycma's augmented
Lagrangian (``cma.ConstrainedFitnessAL``); L-BFGS-B, differential evolution and dual annealing
handle bounds only and refuse a constrained problem. Every result reports ``max_violation``
(the largest ``max(0, -h_i)`` or ``|g_j|``) and is ``feasible`` only when it is at most
:data:`VIOLATION_TOL`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

#: Largest constraint violation a result may have and still be ``feasible``.
VIOLATION_TOL = 1e-6

#: Names an expression may use besides the design parameters.
_FUNCTIONS: dict[str, object] = {
    "sqrt": torch.sqrt, "exp": torch.exp, "log": torch.log, "sin": torch.sin, "cos": torch.cos,
    "tan": torch.tan, "tanh": torch.tanh, "abs": torch.abs, "minimum": torch.minimum, "maximum": torch.maximum,
    "pi": math.pi,
}
KINDS = ("ineq", "eq")


class Constraint:
    """``h(p) >= 0`` (``kind="ineq"``) or ``g(p) = 0`` (``kind="eq"``) on the design parameters.

    Args:
        expr: an expression over the parameter names and ``sqrt exp log sin cos tan tanh abs
            minimum maximum pi`` (Python syntax), e.g. ``"40 - c - 5 * k"``.
        fun: instead of ``expr``: a callable ``fun(params: dict[str, Tensor]) -> Tensor`` (or its
            dotted path as a string), differentiable in torch.
        kind: ``"ineq"`` (the value must be >= 0) or ``"eq"`` (it must be 0).
        name: a label for logs and results (default: the expression or the function's name).
    """

    def __init__(self, expr: str | None = None, fun: Callable | str | None = None, kind: str = "ineq",
                 name: str | None = None) -> None:
        if (expr is None) == (fun is None):
            raise ValueError("a constraint needs exactly one of expr='...' or fun=<callable or dotted path>")
        if kind not in KINDS:
            raise ValueError(f"constraint kind='{kind}' is unknown; allowed: {list(KINDS)} (ineq: h(p) >= 0, eq: g(p) = 0)")
        self.kind, self.expr = kind, expr
        if expr is not None:
            try:
                self._code = compile(str(expr), "<constraint>", "eval")
            except SyntaxError as err:
                raise ValueError(f"constraint expr='{expr}' is not a valid expression: {err.msg}") from None
            self.fun = None
        else:
            if isinstance(fun, str):
                from hydra.utils import get_method

                fun = get_method(fun)
            if not callable(fun):
                raise ValueError(f"constraint fun={fun!r} is not callable")
            self.fun = fun
        self.name = name or (str(expr) if expr is not None else getattr(self.fun, "__name__", "constraint"))

    def check_names(self, names: Sequence[str]) -> None:
        """Raise a ValueError naming what an expression uses that is neither a parameter nor allowed."""
        if self.expr is None:
            return
        unknown = sorted(set(self._code.co_names) - set(names) - set(_FUNCTIONS))
        if unknown:
            raise ValueError(f"constraint '{self.expr}' uses {unknown}: not design parameters {sorted(names)} "
                             f"nor functions {sorted(_FUNCTIONS)}")

    def __call__(self, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        if self.fun is not None:
            return torch.as_tensor(self.fun(dict(params)), dtype=torch.float64)
        self.check_names(list(params))
        out = eval(self._code, {"__builtins__": {}}, {**_FUNCTIONS, **params})  # noqa: S307 - names checked above
        return torch.as_tensor(out, dtype=torch.float64)

    def __repr__(self) -> str:
        return f"Constraint({self.name!r}, kind={self.kind!r})"


def as_constraints(items) -> list[Constraint]:
    """Constraints from ``Constraint`` objects or config mappings ``{expr|fun, kind, name}``."""
    out = []
    for c in items or ():
        if isinstance(c, Constraint):
            out.append(c)
        elif isinstance(c, Mapping):
            unknown = set(c) - {"expr", "fun", "kind", "name"}
            if unknown:
                raise ValueError(f"constraint {dict(c)}: unknown keys {sorted(unknown)}; allowed: expr, fun, kind, name")
            out.append(Constraint(**{k: v for k, v in c.items() if v is not None}))
        else:
            raise ValueError(f"constraint {c!r}: give a tsopt.Constraint or a mapping {{expr|fun, kind, name}}")
    return out


class ConstraintSet:
    """The constraints of a problem evaluated in the scaled coordinates of its design space.

    ``values(u)`` are the raw values (``(m,)``: ``h_i`` then ``g_j`` in the given order) and
    ``jacobian(u)`` their derivatives with respect to ``u`` ``(m, h)`` by autograd.
    """

    def __init__(self, space, constraints: Sequence[Constraint]) -> None:
        self.space, self.constraints = space, list(constraints)
        for c in self.constraints:
            c.check_names(list(space.all))
        self.kinds = np.array([c.kind for c in self.constraints])

    def __len__(self) -> int:
        return len(self.constraints)

    def _eval(self, u: torch.Tensor) -> torch.Tensor:
        params = {k: p.nominal.detach() for k, p in self.space.frozen.items()}
        params.update(self.space.from_unit(u))
        vals = [c(params).reshape(()) for c in self.constraints]
        return torch.stack(vals) if vals else torch.zeros(0, dtype=torch.float64)

    def values(self, u) -> np.ndarray:
        with torch.no_grad():
            return self._eval(torch.as_tensor(np.asarray(u, dtype=float))).numpy()

    def jacobian(self, u) -> np.ndarray:
        ut = torch.as_tensor(np.asarray(u, dtype=float)).clone().requires_grad_(True)
        v = self._eval(ut)
        rows = [torch.autograd.grad(v[i], ut, retain_graph=i + 1 < len(v), allow_unused=True)[0] for i in range(len(v))]
        return np.stack([np.zeros(len(ut)) if r is None else r.numpy() for r in rows]) if rows else np.zeros((0, len(ut)))

    def violation(self, u) -> float:
        """The largest violation: ``max(0, -h_i)`` of inequalities, ``|g_j|`` of equalities (0: none)."""
        if not self.constraints:
            return 0.0
        v = self.values(u)
        viol = np.where(self.kinds == "ineq", np.maximum(0.0, -v), np.abs(v))
        return float(viol.max())

    def pycma_g(self, u) -> list[float]:
        """The constraints as pycma wants them, ``g(x) <= 0`` feasible: ``-h_i``, and ``g_j, -g_j``."""
        v = self.values(u)
        out: list[float] = []
        for kind, val in zip(self.kinds, v):
            out += [-float(val)] if kind == "ineq" else [float(val), -float(val)]
        return out

    def scipy(self) -> list[dict]:
        """SLSQP's form: ``[{"type", "fun", "jac"}]``, one per constraint."""
        out = []
        for i, c in enumerate(self.constraints):
            out.append({"type": c.kind, "fun": lambda u, i=i: self.values(u)[i],
                        "jac": lambda u, i=i: self.jacobian(u)[i]})
        return out
