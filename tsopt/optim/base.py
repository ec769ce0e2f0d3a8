"""The optimizer contract and the helpers every optimizer family shares.

An optimizer works on a :class:`DesignProblem`'s scaled coordinates (the unit box) and returns one
:class:`OptimizationResult`; the families live in :mod:`tsopt.optim.scipy_family` (scipy's
``minimize`` methods) and :mod:`tsopt.optim.population` (CMA-ES, scipy's global optimizers), the
names a config can give in :mod:`tsopt.optim.registry`.
"""

from __future__ import annotations

import abc
import logging
import math
import time

import numpy as np

from tsopt.optim.constraints import VIOLATION_TOL
from tsopt.optim.problem import DesignProblem
from tsopt.optim.result import OptimizationResult

log = logging.getLogger("tsopt")


class BudgetSpent(Exception):
    """Raised inside scipy's or pycma's loop by an evaluation that would exceed the run's budget:
    the only way to stop scipy mid-iteration (its own ``maxfun`` is checked between iterations)."""


def positive_int(owner: str, key: str, value) -> int:
    """``value`` as an int, or a ``ValueError`` naming the setting (``owner.key``) as a config spells it."""
    if int(value) != value or value < 1:
        raise ValueError(f"{owner}.{key}={value} must be an integer >= 1")
    return int(value)


def finite(v: float) -> float | None:
    """A history value: ``None`` for the ``inf`` of "no feasible design yet" (JSON has no inf)."""
    return v if math.isfinite(v) else None


def bounds_only(opt: AbstractOptimizer, problem: DesignProblem) -> None:
    """Refuse a constrained problem in an optimizer that handles bounds only."""
    if len(problem.constraints):
        raise ValueError(f"optimizer {opt.name} handles bounds only, and problem '{problem.name}' has "
                         f"{len(problem.constraints)} constraint(s): use slsqp, trust_constr or cmaes")


def every_evaluation_failed(problem: DesignProblem) -> str:
    """``"every evaluation failed (...)"`` with the counts and the commonest reasons where every
    simulation of the problem's run failed, else ``""``."""
    if problem.n_simulations == 0 or problem.n_failed < problem.n_simulations:
        return ""
    common = sorted(problem.failure_reasons.items(), key=lambda kv: -kv[1])[:3]
    reasons = "; ".join(f"{n}x {r}" for r, n in common)
    return f"every evaluation failed ({problem.n_failed} of {problem.n_simulations} simulations: {reasons})"


def _feasible(x: np.ndarray, psi: float, problem: DesignProblem) -> bool:
    inside = bool(np.all(x >= -1e-12) and np.all(x <= 1 + 1e-12))
    ok = problem.constraints.violation(x) <= VIOLATION_TOL
    return inside and ok and math.isfinite(psi) and psi < problem.failure_penalty


class AbstractOptimizer(abc.ABC):
    """An optimizer: ``minimize(problem, x0=None, checkpoint=None, resume=None) -> OptimizationResult``.

    ``lockstep`` optimizers (population methods) also speak ``begin(problem) -> run`` with
    ask / tell / stop / result / state_dict / load_state_dict, so that a study can advance
    several of them with one batched simulation per generation (:func:`tsopt.optim.population.minimize_lockstep`).
    """

    name: str = ""
    lockstep: bool = False

    @abc.abstractmethod
    def minimize(
        self, problem: DesignProblem, x0: np.ndarray | None = None, checkpoint=None, resume: dict | None = None
    ) -> OptimizationResult:
        """Minimize psi from ``x0`` (scaled; default the nominal design).

        Args:
            checkpoint: ``fn(state)`` called with a plain-data (JSON-able) state as the run progresses.
            resume: a state given to ``checkpoint`` earlier; the run continues from it.
        """

    #: the optimizer uses gradients (it minimizes the problem's gradient_criterion)
    uses_gradients: bool = False

    def _record(self, problem, x, psi, psi0, t0, stop, history, seed=None, runs=()) -> OptimizationResult:
        """The run's record, built in one place so that every optimizer reports the same fields
        the same way (counters from the problem, ``x`` clipped into the box, feasibility judged
        by one rule)."""
        x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
        every_failed = every_evaluation_failed(problem)
        if every_failed:  # the optimizer saw only penalties: its own message would claim success
            stop = f"{every_failed}; the optimizer's own message: {stop}"
            psi = psi0 = math.nan  # the penalty is no value of psi: null in the records
        objective = (problem.gradient_criterion.describe()
                     if self.uses_gradients and problem.gradient_criterion is not problem.criterion else "")
        return OptimizationResult(objective=objective,
            concept=problem.name, optimizer=self.name, params=problem.params(x), x=x.tolist(),
            psi=float(psi), psi_initial=float(psi0), n_simulations=problem.n_simulations,
            n_gradients=problem.n_gradients, wall_s=time.perf_counter() - t0, stop_reason=stop,
            feasible=_feasible(x, float(psi), problem), history=history, n_failed=problem.n_failed,
            failure_reasons=dict(problem.failure_reasons), seed=seed, max_violation=problem.constraints.violation(x),
            n_hessp=problem.n_hessp, paths=problem.paths(), every_evaluation_failed=bool(every_failed),
            runs=list(runs),
        )
