"""scipy's ``solve_ivp`` on the numpy right-hand side: any scipy method, values and tangents.

The batch is one system for scipy (its steps are the stiffest member's); a member whose start or
first derivative is not finite is taken out of the solve (its state held at zero, its derivative
zeroed) and returned as NaN with its own reason: scipy's initial step selection would loop on a
NaN step forever. :class:`BudgetedRHS` is the budgeted right-hand side every scipy integration
of the project calls (this backend, the implicit methods on the compiled right-hand side, the
event search's stepper).
"""

from __future__ import annotations

import numpy as np
import scipy.integrate
import torch

from tsopt.integrate.backends.base import AbstractBackend
from tsopt.integrate.ode import (
    COMPLEX_STEP,
    NONFINITE_START,
    Budget,
    BudgetSpent,
    Extended,
    ExtendedForward,
    Outcome,
    SolvePath,
    Task,
    freeze,
    single_blas_thread,
    to_numpy,
)
from tsopt.integrate.solver import SCIPY_METHODS, Solver
from tsopt.integrate.trace import TracedModel


class BudgetedRHS:
    """``fun(t, y)`` for scipy over a flat state: ``func.forward(t, Y)`` on ``Y`` of ``shape``,
    under ``evaluations`` evaluations and the budget's deadline (checked every 256
    evaluations); members marked :attr:`dead` get a zero derivative. Raises
    :class:`~tsopt.integrate.ode.BudgetSpent` past either limit."""

    def __init__(self, func, shape: tuple, budget: Budget, evaluations: int) -> None:
        self.func, self.shape, self.budget = func, tuple(shape), budget
        self.left = int(evaluations)
        self.dead = np.zeros(self.shape[0], dtype=bool)

    def __call__(self, ti, y):
        self.left -= 1
        if self.left < 0 or (self.budget.deadline and self.left % 256 == 0 and self.budget.expired()):
            raise BudgetSpent
        with np.errstate(all="ignore"):
            out = self.func.forward(ti, y.reshape(self.shape))
        if self.dead.any():
            out = np.where(self.dead[:, None], 0.0, out)
        return out.reshape(-1)

    def start(self, t0: float, y0: np.ndarray) -> list[str]:
        """Take the members whose start or first derivative is not finite out of the solve
        (``y0`` rows zeroed in place); their reasons (``""`` for the others)."""
        f0 = self(t0, y0.reshape(-1)).reshape(self.shape)
        self.dead[:] = ~(np.isfinite(y0).all(-1) & np.isfinite(f0).all(-1))
        y0[self.dead] = 0.0
        return [NONFINITE_START if d else "" for d in self.dead]


def drive(ode, t_eval: np.ndarray | None, each_step=None, max_steps: int | None = None):
    """Step a scipy ``OdeSolver`` to its ``t_bound``: the one loop of every scipy integration here.

    The outputs at ``t_eval`` (increasing, within the span) are read off each step's dense output
    as ``solve_ivp`` reads them (so the numbers are ``solve_ivp``'s); ``each_step(ode, dense)``,
    called after every accepted step (``dense`` the step's dense output where one was made, else
    None), may return True to stop there; more than ``max_steps`` steps raise
    :class:`~tsopt.integrate.ode.BudgetSpent`.

    Returns:
        ``(ys, status, message, steps)``: the outputs ``(len(t_eval), n)`` reached so far (None
        without ``t_eval``), 0 (finished), 1 (stopped by ``each_step``) or -1 (failed), the
        solver's message and the steps taken.
    """
    ys, i, steps, status, message = [], 0, 0, None, ""
    while status is None:
        if max_steps is not None and steps >= max_steps:
            raise BudgetSpent
        message = ode.step()
        steps += 1
        if ode.status == "finished":
            status = 0
        elif ode.status == "failed":
            status = -1
            break
        dense = None
        if t_eval is not None:
            j = int(np.searchsorted(t_eval, ode.t, side="right"))  # an output time equal to t is included
            if j > i:
                dense = ode.dense_output()
                ys.append(dense(t_eval[i:j]))
                i = j
        if each_step is not None and each_step(ode, dense) and status is None:
            status = 1
    out = None if t_eval is None else (np.hstack(ys).T if ys else np.empty((0, ode.y.size)))
    return out, status, message, steps


def solve_members(func, s0: torch.Tensor, t: torch.Tensor, solver: Solver, budget: Budget, jac=None, stats=None):
    """``solver.method`` of scipy on ``func`` (``forward(t, Y)`` in numpy) from ``s0`` ``(B, m)`` over
    ``t``, the batch as one system.

    Returns ``(out, reasons)``: the states ``(T, B, m)`` (None where the whole solve failed) and
    a reason per member. The step budget is a budget of evaluations (DOP853 takes 12 per step,
    others fewer: 16 per step). ``stats``, a dict, gains the steps, evaluations and, for the
    implicit methods, Jacobians and LU factorizations.
    """
    shape = tuple(s0.shape)
    fun = BudgetedRHS(func, shape, budget, 16 * int(solver.max_steps))
    t_np = t.detach().cpu().numpy()
    y0 = s0.detach().cpu().numpy().reshape(shape).copy()
    reasons = fun.start(float(t_np[0]), y0)
    if fun.dead.all():
        return None, reasons
    what = f"scipy {solver.method}"
    ode = None
    try:
        with single_blas_thread():
            ode = getattr(scipy.integrate, solver.method)(
                fun, float(t_np[0]), y0.reshape(-1), float(t_np[-1]), rtol=solver.rtol, atol=solver.atol,
                **({} if jac is None else {"jac": jac}),
            )
            ys, status, message, steps = drive(ode, t_np)
    except BudgetSpent:
        return None, [budget.spent(what)] * shape[0]
    finally:
        if stats is not None and ode is not None:
            for key, v in (("nfev", ode.nfev), ("njev", ode.njev), ("nlu", ode.nlu)):
                stats[key] = stats.get(key, 0) + int(v)
    stats = {} if stats is None else stats
    stats["steps"] = stats.get("steps", 0) + steps
    if status < 0 or ys.shape[0] != len(t_np):
        return None, [f"{what} failed: {message}"] * shape[0]
    out = torch.from_numpy(np.ascontiguousarray(ys)).to(s0.device).view(len(t_np), *shape)
    if fun.dead.any():
        out[:, torch.from_numpy(fun.dead)] = float("nan")
        return out, reasons
    return out, [""] * shape[0]


class NumpySecondOrder:
    """``[x, q, S, S_q, W, W_q]'`` in numpy, vectorized over the batch: the complex step along a
    direction over the traced forward-mode code (the traced scalar code indexes ``s[i]``,
    ``p[0, i]``: with arrays ``(m, k)`` and ``(1 + h, n_p, k)`` every statement is one array
    operation). The compiled kernels' ``sofwd`` is the same right-hand side."""

    def __init__(self, traced: TracedModel, rows, system, p_real, counter):
        names: dict = {"np": np}
        exec(traced.jvp_source, names)  # noqa: S102 - code generated by tsopt.integrate.trace
        self.jvp = names["jvp"]
        k, h1, cols = rows.shape
        self.h = h1 - 1
        self.pc = np.ascontiguousarray(rows.transpose(1, 2, 0))  # (1 + h, n_p + h, k)
        self.v = rows[:, 0, cols - self.h :].real  # (k, h)
        self.n, self.nf = traced.n, traced.nf
        self.system, self.p_real, self.counter = system, p_real, counter

    def forward(self, t, s):
        self.counter[0] += 1
        n, nf, h = self.n, self.nf, self.h
        m1 = n + nf
        M1 = m1 * (1 + h)
        k = s.shape[0]
        S = s[:, m1 : m1 + h * n].reshape(k, h, n)
        z = np.empty((M1, k), dtype=np.complex128)
        z[:n] = (s[:, :n] + 1j * COMPLEX_STEP * np.einsum("kh,khn->kn", self.v, S)).T
        z[n:m1] = s[:, n:m1].T
        z[m1:] = (s[:, m1:M1] + 1j * COMPLEX_STEP * s[:, M1:]).T
        g = np.empty((M1, k), dtype=np.complex128)
        self.jvp(t, z, self.pc, g)
        out = np.concatenate([g.real, g[m1:].imag / COMPLEX_STEP]).T
        return freeze(np, out, self.system.valid(s[:, :n], self.p_real))


class ScipyBackend(AbstractBackend):
    """``scipy.integrate.solve_ivp`` with ``Solver.method``, the batch as one system.

    Args:
        solver: the settings. traced: the model's traced code, for second-order tasks (their
            right-hand side is the generated forward-mode code in numpy). note: for the path.
    """

    name = "scipy"
    kinds = ("values", "forward", "second_order")

    def __init__(self, solver: Solver, traced: TracedModel | None = None, note: str = "") -> None:
        super().__init__(solver, note)
        self.traced = traced

    def solve(self, task: Task) -> Outcome:
        p_np = to_numpy(task.p)
        if task.kind == "values":
            func, tangents = Extended(task.system, task.criterion, p_np, task.n, task.counter), ""
        elif task.kind == "forward":
            func = ExtendedForward(task.system, task.criterion, p_np, to_numpy(task.p_real), task.n, task.nf, task.h,
                                   task.counter)
            tangents = "complex"
        elif task.kind == "second_order":
            if self.traced is None or self.traced.jvp_source is None:
                raise ValueError("second-order tangents on scipy need a model that traces into forward-mode code")
            func = NumpySecondOrder(self.traced, task.rows, task.system, to_numpy(task.p_real), task.counter)
            tangents = "jvp+complex"
        else:
            raise ValueError(f"the scipy backend does not solve tasks of kind {task.kind!r}")
        stats: dict = {}
        out, reasons = solve_members(func, task.s0.detach(), task.t, self.solver, task.budget, stats=stats)
        if out is None:
            out = torch.full((len(task.t),) + tuple(task.s0.shape), float("nan"), dtype=task.s0.dtype,
                             device=task.s0.device)
        path = SolvePath("scipy", "solve_ivp", self.solver.method, "", tangents, self.solver.rtol, self.solver.atol,
                         self.note)
        return Outcome(out, reasons, path, stats)

    def stepper(self, system, criterion, p, y0: np.ndarray, t_bound: float, evaluations: int, budget: Budget,
                counter: list):
        """A scipy ``OdeSolver`` (``Solver.method``, DOP853 for a torchdiffeq method) stepping the
        whole batch's ``[x, q]`` from ``t = 0`` to ``t_bound``, driven by the caller (the event
        search), on the budgeted right-hand side. Returns ``(ode, fun, reasons)``; ``y0`` rows of
        members with a non-finite start are zeroed (their reasons set) and marked in ``fun.dead``;
        ``ode`` is None where every member is dead."""
        n = system.n_state
        func = Extended(system, criterion, to_numpy(p), n, counter)
        fun = BudgetedRHS(func, y0.shape, budget, evaluations)
        reasons = fun.start(0.0, y0)
        if fun.dead.all() or t_bound <= 0:
            return None, fun, reasons
        method = self.solver.method if self.solver.method in SCIPY_METHODS else "DOP853"
        ode = getattr(scipy.integrate, method)(fun, 0.0, y0.reshape(-1), t_bound, rtol=self.solver.rtol,
                                               atol=self.solver.atol)
        return ode, fun, reasons

