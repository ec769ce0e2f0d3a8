"""The gradient optimizers of ``scipy.optimize.minimize``: L-BFGS-B, SLSQP, trust-constr, trust-region
Newton, and multi-start L-BFGS-B, all on exact torch gradients (``jac=True``).

One driver, :func:`minimize_scipy`, runs every single-start method: the start and resume, the
best-so-far among feasible iterates, the history, the checkpoints, the budget. What differs per
method is data, a frozen :class:`ScipyMethod` each optimizer class builds from its settings
(scipy's method name and options, the box's form, the constraints' form, exact Hessian-vector
products or none), so that an optimizer class is its settings and that description only.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import final

import numpy as np
from scipy.optimize import BFGS, Bounds, NonlinearConstraint, minimize

from tsopt.optim.base import AbstractOptimizer, BudgetSpent, bounds_only, finite, positive_int
from tsopt.optim.batched import check_local, lbfgsb_options, polish_batched, sobol_points
from tsopt.optim.constraints import VIOLATION_TOL, ConstraintSet
from tsopt.optim.hessian import METHODS as HESSIAN_METHODS
from tsopt.optim.hessian import resolve as resolve_hessian
from tsopt.optim.problem import DesignProblem, EvaluationLog

log = logging.getLogger("tsopt")

#: how far inside the unit box :class:`TrustNewton` starts from a start on its boundary: the interior
#: point's iterates keep a design on a bound there (from the tuned mass damper's nominal gain g = 0
#: it ended at psi 4.2 where L-BFGS-B found 0.247 at g's upper bound)
INTERIOR = 1e-3


# -- what a method is: the driver's input -------------------------------------------------------

@final
@dataclass(frozen=True)
class SimulationBudget:
    """What a run may spend, checked before each evaluation (scipy checks its own ``maxfun``
    only between iterations, and overshoots it).

    Attributes:
        maxfun: value+gradient evaluations.
        max_simulations: simulations of every kind, the members of Hessian solves included
            (``None``: no limit beyond ``maxfun``).
    """

    maxfun: int
    max_simulations: int | None = None

    def spent(self, problem: DesignProblem, more: int, gradient: bool) -> bool:
        """Would ``more`` simulations (a value+gradient evaluation when ``gradient``) exceed the budget?"""
        ms = self.max_simulations
        return (gradient and problem.n_gradients >= self.maxfun) or (ms is not None and problem.n_simulations + more > ms)

    def value_and_grad_spent(self, problem: DesignProblem) -> bool:
        """Would one more value+gradient evaluation exceed the budget?"""
        vg_cost = 1 + 2 * problem.dim if problem.sensitivity == "fd" else 1  # simulations per value+gradient
        return self.spent(problem, vg_cost, True)


@final
@dataclass(frozen=True)
class HessianProducts:
    """Exact products ``H(u) v`` for scipy's ``hessp`` (:meth:`DesignProblem.hessp`), within a budget.

    Attributes:
        method: a method of :data:`tsopt.optim.hessian.METHODS`, or ``auto`` (resolved per
            problem by :func:`tsopt.optim.hessian.resolve`).
        full: the first product asked at an iterate computes all ``h`` products with the unit
            vectors in one batched solve and later products there are read from that matrix (for
            a handful of design variables the whole Hessian costs about what one product does);
            else every product is its own solve.
        budget: a product that would exceed it stops the run.
    """

    method: str
    full: bool
    budget: SimulationBudget

    def for_problem(self, problem: DesignProblem) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """scipy's ``hessp(u, v)`` for ``problem``."""
        h = problem.dim
        cache: dict = {"x": None, "H": None}
        method = self.method if self.method != "auto" else resolve_hessian(
            problem.system, problem.gradient_criterion, problem.space, problem.solver)
        hv_cost = 3 if method == "fd" else 1  # simulations per Hessian-vector product

        def hessp(u, v):
            u, v = np.asarray(u, dtype=float), np.ravel(v)
            if not self.full:
                if self.budget.spent(problem, hv_cost, False):
                    raise BudgetSpent()
                return problem.hessp(u, v, method)
            if cache["x"] is None or not np.array_equal(cache["x"], u):
                if self.budget.spent(problem, h * hv_cost, False):
                    raise BudgetSpent()
                H = problem.hessp(u, np.eye(h), method)
                cache["x"], cache["H"] = u.copy(), 0.5 * (H + H.T)
            return cache["H"] @ v

        return hessp


def unit_pairs(problem: DesignProblem):
    """The unit box as ``(low, high)`` pairs per variable (L-BFGS-B's and SLSQP's form)."""
    return problem.space.unit_bounds()


def unit_box(problem: DesignProblem) -> Bounds:
    """The unit box as a ``Bounds`` object (trust-constr's form)."""
    return Bounds(np.zeros(problem.dim), np.ones(problem.dim))


def unit_box_kept(problem: DesignProblem) -> Bounds:
    """The unit box that every simulated design stays inside (``keep_feasible``)."""
    return Bounds(np.zeros(problem.dim), np.ones(problem.dim), keep_feasible=True)


def slsqp_constraints(cs: ConstraintSet) -> dict:
    """SLSQP's constraint dicts."""
    return {"constraints": cs.scipy()}


def _nonlinear(cs: ConstraintSet) -> NonlinearConstraint:
    """The constraints as one ``NonlinearConstraint`` (exact Jacobians, BFGS for their Hessians)."""
    upper = np.where(cs.kinds == "ineq", np.inf, 0.0)
    return NonlinearConstraint(cs.values, np.zeros(len(cs)), upper, jac=cs.jacobian, hess=BFGS())


def trust_constraints(cs: ConstraintSet) -> dict:
    """trust-constr's constraints; its objective's Hessian approximated by BFGS updates, which
    ``minimize`` needs once constraints are given."""
    return {"constraints": [_nonlinear(cs)], "hess": BFGS()}


def newton_constraints(cs: ConstraintSet) -> dict:
    """As :func:`trust_constraints`, without the BFGS for the objective (whose products are exact)."""
    return {"constraints": [_nonlinear(cs)]}


@final
@dataclass(frozen=True)
class ScipyMethod:
    """One method of ``scipy.optimize.minimize`` as :func:`minimize_scipy` runs it.

    Attributes:
        method: scipy's name of the method.
        maxiter: iterations of the whole run (a resumed run gets those left).
        options: scipy's options but ``maxiter``.
        budget: what evaluations may spend.
        budget_reason: the record's stop reason where the budget ended the run.
        bounds: the unit box in the form the method takes.
        constraints: ``minimize``'s constraint arguments for a problem's (non-empty) constraint
            set; ``None`` for a method that handles bounds only (a constrained problem is refused).
        hessp: exact Hessian-vector products (``None``: the method approximates the Hessian). Their
            count is reported in every history entry, log line and the stop reason.
        interior: start the iterations this far inside the box, after evaluating a start on its
            boundary there (``None``: from the start itself).
        stall_note: append :func:`_stalled`'s note to scipy's message.
    """

    method: str
    maxiter: int
    options: Mapping[str, float]
    budget: SimulationBudget
    budget_reason: str
    bounds: Callable[[DesignProblem], object] = unit_pairs
    constraints: Callable[[ConstraintSet], dict] | None = None
    hessp: HessianProducts | None = None
    interior: float | None = None
    stall_note: bool = True


def _budget_reason(maxiter: int, maxfun: int) -> str:
    return f"budget reached (maxiter={maxiter}, maxfun={maxfun})"


# -- the driver -----------------------------------------------------------------------------------

def _begin(problem: DesignProblem, x0, resume: dict | None):
    """The start, the run's state and its clock. Fresh, or resumed from a checkpoint: one with the
    evaluation log (:class:`tsopt.optim.problem.EvaluationLog`) starts again from the start and
    replays the log, keeping the history and the clock; an older one (without the log) restarts
    from its best iterate with its counters."""
    x0 = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
    problem.reset_counters()
    state = {"psi0": None, "best": math.inf, "x": x0.copy(), "it": 0, "elapsed": 0.0, "history": []}
    problem.log = EvaluationLog()
    if resume is not None and "evaluations" in resume:
        state.update(history=list(resume["history"]), elapsed=float(resume["elapsed"]))
        problem.log = EvaluationLog(resume["evaluations"])
    elif resume is not None:
        log.warning("[%s] resuming a checkpoint without an evaluation log (an older tsopt): restarting from its "
                    "best iterate, so the run will differ from an uninterrupted one", problem.name)
        state.update({k: v for k, v in resume.items() if k != "counters"})
        problem.load_counters(resume["counters"])
        state["x"] = x0 = np.asarray(state["x"], dtype=float)
    return x0, state, time.perf_counter() - state["elapsed"]


def _entry(spec: ScipyMethod, problem: DesignProblem, iteration: int, best: float, elapsed: float) -> dict:
    """One history entry (history.csv, trackers)."""
    entry = {"iteration": iteration, "n_simulations": problem.n_simulations, "psi_best": finite(best), "elapsed_s": elapsed}
    if spec.hessp is not None:
        entry["n_hessp"] = problem.n_hessp
    return entry


def _log(opt: AbstractOptimizer, spec: ScipyMethod, problem: DesignProblem, state: dict) -> None:
    if spec.hessp is None:
        log.info(
            "[%s %s] iter %3d  sims %4d  best psi %.10g  (%.1f s)", problem.name, opt.name,
            state["it"], problem.n_simulations, state["best"], state["elapsed"],
        )
    else:
        log.info("[%s %s] iter %3d  sims %4d  hessp %4d  best psi %.10g  (%.1f s)", problem.name, opt.name,
                 state["it"], problem.n_simulations, problem.n_hessp, state["best"], state["elapsed"])


def _run(opt: AbstractOptimizer, spec: ScipyMethod, problem: DesignProblem, fun, callback, x0, remaining: int, state: dict,
         first: dict) -> str:
    """scipy's ``minimize`` from ``x0``; returns its stop message."""
    kwargs: dict = {}
    if spec.hessp is not None:
        kwargs["hessp"] = spec.hessp.for_problem(problem)
    if spec.constraints is None:
        bounds_only(opt, problem)
    elif len(problem.constraints):
        kwargs.update(spec.constraints(problem.constraints))
    start = x0
    if spec.interior is not None:
        start = np.clip(x0, spec.interior, 1.0 - spec.interior)
        if state["psi0"] is None and not np.array_equal(start, x0):
            fun(x0)  # psi of the start itself, then the interior point starts inside the box
    with warnings.catch_warnings():
        if spec.method == "trust-constr":
            # the BFGS approximation of a linear constraint's (zero) Hessian skips its update and
            # says so on every iteration; harmless
            warnings.filterwarnings("ignore", message="delta_grad == 0.0", category=UserWarning)
        res = minimize(fun, start, jac=True, method=spec.method, bounds=spec.bounds(problem), callback=callback,
                       options={"maxiter": remaining, **spec.options}, **kwargs)
    if not spec.stall_note:
        return str(res.message)
    return str(res.message) + _stalled(problem, x0, first.get("g0"), state["psi0"])


def minimize_scipy(opt: AbstractOptimizer, spec: ScipyMethod, problem: DesignProblem, x0=None, checkpoint=None,
                   resume: dict | None = None):
    """Run ``spec`` for ``opt`` (whose name labels the history and the record).

    ``checkpoint(state)``, when given, is called after every iteration with a JSON-able state
    that holds every evaluation so far; ``resume=state`` starts again from the start and is served
    those evaluations (no simulation) until scipy asks for a new one, so the resumed run ends bit
    for bit where the uninterrupted one ends (scipy's quasi-Newton memory is rebuilt from the
    same values). The history, the log lines and the checkpoints of replayed iterations are not
    repeated.
    """
    x0, state, t0 = _begin(problem, x0, resume)
    history: list[dict] = state["history"]
    first: dict = {}  # the gradient at the start (not part of the checkpoint)

    def fun(u):
        if spec.budget.value_and_grad_spent(problem):
            raise BudgetSpent()
        psi, g = problem.value_and_grad(u)
        first.setdefault("g0", np.asarray(g, dtype=float))
        # the best-so-far: the lowest psi among iterates that satisfy the constraints
        if psi < state["best"] and problem.constraints.violation(u) <= VIOLATION_TOL:
            state["best"], state["x"] = psi, np.array(u, dtype=float)
        state["last"] = (psi, np.array(u, dtype=float))
        if state["psi0"] is None:
            state["psi0"] = psi
            if not history:  # a replayed start has its entry already
                history.append(_entry(spec, problem, 0, state["best"], 0.0))
                problem.notify(opt.name, history[-1])
        return psi, g

    def callback(*args):
        state["it"] += 1
        if state["it"] < len(history):  # a replayed iteration: its entry, log line and checkpoint exist
            return
        state["elapsed"] = time.perf_counter() - t0
        history.append(_entry(spec, problem, state["it"], state["best"], round(state["elapsed"], 3)))
        problem.notify(opt.name, history[-1])
        _log(opt, spec, problem, state)
        if checkpoint is not None:
            checkpoint({**{k: v for k, v in state.items() if k != "last"}, "x": state["x"].tolist(),
                        "counters": problem.counters(), "evaluations": problem.log.entries})

    remaining = spec.maxiter - state["it"]
    try:
        if remaining <= 0:
            raise BudgetSpent()
        stop = _run(opt, spec, problem, fun, callback, x0, remaining, state, first)
    except BudgetSpent:
        stop = spec.budget_reason
    finally:
        problem.log = None
    if not math.isfinite(state["best"]) and "last" in state:  # no iterate was feasible: report the last
        state["best"], state["x"] = state["last"][0], state["last"][1]
    state.pop("last", None)
    if spec.hessp is not None:
        stop += f"; {problem.n_gradients} value+gradient evaluations, {problem.n_hessp} Hessian-vector products"
    return opt._record(problem, state["x"], state["best"], state["psi0"], t0, stop, history)


def _stalled(problem: DesignProblem, x0: np.ndarray, g, psi0) -> str:
    """A note for a run that ended where it started with one evaluation although the projected
    gradient there is not zero: SLSQP declares convergence so when its first step fails under a
    very large gradient (experiments/optimizers/README.md), and its message alone would claim success."""
    if g is None or problem.n_gradients > 1 or len(problem.constraints):
        return ""
    x0 = np.asarray(x0, dtype=float)
    pg = np.where(((x0 <= 0.0) & (g > 0)) | ((x0 >= 1.0) & (g < 0)), 0.0, g)
    size = float(np.max(np.abs(pg))) if len(pg) else 0.0
    if size <= 1e-6 * max(1.0, abs(float(psi0 or 0.0))):
        return ""
    return (f"; but it did not move from its start, where the projected gradient is {size:.3g} (scaled units): "
            "not a minimum (try optimizer=lbfgsb)")


# -- the optimizers ----------------------------------------------------------------------------------

@final
class LBFGSB(AbstractOptimizer):
    """``scipy.optimize.minimize(method="L-BFGS-B", jac=True, bounds=unit box)``.

    Checkpoint and resume: see :func:`minimize_scipy`.

    Args:
        maxiter: iterations. maxfun: value+gradient evaluations.
        ftol, gtol: scipy's relative-reduction and projected-gradient tolerances (scaled units).
    """

    name = "lbfgsb"
    uses_gradients = True

    def __init__(self, maxiter: int = 100, ftol: float = 1e-9, gtol: float = 1e-6, maxfun: int = 150) -> None:
        self.maxiter = positive_int(self.name, "maxiter", maxiter)
        self.maxfun = positive_int(self.name, "maxfun", maxfun)
        self.ftol, self.gtol = float(ftol), float(gtol)

    def minimize(self, problem, x0=None, checkpoint=None, resume: dict | None = None):
        spec = ScipyMethod("L-BFGS-B", self.maxiter, lbfgsb_options(self.ftol, self.gtol, self.maxfun),
                           SimulationBudget(self.maxfun), _budget_reason(self.maxiter, self.maxfun))
        return minimize_scipy(self, spec, problem, x0, checkpoint, resume)


@final
class SLSQP(AbstractOptimizer):
    """Sequential quadratic programming, ``scipy.optimize.minimize(method="SLSQP")``.

    The paper's deterministic optimizer is an SQP method (NLPQL, Schittkowski); SLSQP is its
    scipy counterpart. Checkpoint and resume: see :func:`minimize_scipy`.

    Args:
        maxiter, maxfun, ftol: as :class:`LBFGSB`. gtol: unused (SLSQP stops on ``ftol``).
    """

    name = "slsqp"
    uses_gradients = True

    def __init__(self, maxiter: int = 100, ftol: float = 1e-9, gtol: float = 1e-6, maxfun: int = 150) -> None:
        self.maxiter = positive_int(self.name, "maxiter", maxiter)
        self.maxfun = positive_int(self.name, "maxfun", maxfun)
        self.ftol, self.gtol = float(ftol), float(gtol)

    def minimize(self, problem, x0=None, checkpoint=None, resume: dict | None = None):
        spec = ScipyMethod("SLSQP", self.maxiter, {"ftol": self.ftol}, SimulationBudget(self.maxfun),
                           _budget_reason(self.maxiter, self.maxfun), constraints=slsqp_constraints)
        return minimize_scipy(self, spec, problem, x0, checkpoint, resume)


@final
class TrustConstr(AbstractOptimizer):
    """Trust-region interior point / SQP, ``scipy.optimize.minimize(method="trust-constr")``,
    with the constraints as one ``NonlinearConstraint`` (exact Jacobians) and the bounds as
    ``Bounds``; the Hessian of the Lagrangian is approximated by BFGS updates.

    ``ftol`` is unused; the method stops on ``gtol`` (optimality) or ``xtol`` (step size).
    Checkpoint and resume: see :func:`minimize_scipy`.
    """

    name = "trust_constr"
    uses_gradients = True

    def __init__(self, maxiter: int = 100, ftol: float = 1e-9, gtol: float = 1e-6, maxfun: int = 150) -> None:
        self.maxiter = positive_int(self.name, "maxiter", maxiter)
        self.maxfun = positive_int(self.name, "maxfun", maxfun)
        self.ftol, self.gtol = float(ftol), float(gtol)

    def minimize(self, problem, x0=None, checkpoint=None, resume: dict | None = None):
        options = {"gtol": self.gtol, "xtol": 1e-10, "initial_barrier_parameter": 1e-4, "initial_barrier_tolerance": 1e-4}
        spec = ScipyMethod("trust-constr", self.maxiter, options, SimulationBudget(self.maxfun),
                           _budget_reason(self.maxiter, self.maxfun), bounds=unit_box, constraints=trust_constraints)
        return minimize_scipy(self, spec, problem, x0, checkpoint, resume)


@final
class TrustNewton(AbstractOptimizer):
    """Trust-region Newton with exact second-order information:
    ``scipy.optimize.minimize(method="trust-constr", jac=True, hessp=..., bounds=Bounds(0, 1,
    keep_feasible=True))``, the products ``H(u) v`` from :meth:`DesignProblem.hessp`
    (:mod:`tsopt.optim.hessian`: directional second-order sensitivities on the compiled and scipy
    backends, reverse over reverse on torchdiffeq). Constraints are taken as
    :class:`TrustConstr` takes them (exact Jacobians, BFGS for their Hessians).

    Every simulated design stays inside the box (``keep_feasible``); a start on the boundary is
    evaluated there and the iterations start :data:`INTERIOR` inside. With ``full_hessian`` the
    first product asked at an iterate computes all ``h`` products with the unit vectors in one
    batched solve and scipy's conjugate-gradient products there are read from that matrix (for a
    handful of design variables the whole Hessian costs about what one product does); else every
    product is its own solve. Checkpoint and resume as :class:`LBFGSB`.

    Args:
        maxiter: iterations. maxfun: value+gradient evaluations.
        max_simulations: all simulations, the members of the Hessian solves included (``None``:
            no limit beyond ``maxfun``); a product that would exceed it stops the run.
        gtol: optimality tolerance (gradient of the barrier Lagrangian, scaled units).
        xtol: trust-radius tolerance (scaled units).
        hessian: a method of :data:`tsopt.optim.hessian.METHODS` (``auto``: see :func:`tsopt.optim.hessian.resolve`).
        full_hessian: see above.
    """

    name = "newton"
    uses_gradients = True

    def __init__(self, maxiter: int = 100, gtol: float = 1e-10, xtol: float = 1e-10, maxfun: int = 150,
                 max_simulations: int | None = None, hessian: str = "auto", full_hessian: bool = True) -> None:
        self.maxiter = positive_int(self.name, "maxiter", maxiter)
        self.maxfun = positive_int(self.name, "maxfun", maxfun)
        self.gtol = float(gtol)
        self.xtol = float(xtol)
        if not self.xtol > 0:
            raise ValueError(f"newton.xtol={xtol} must be > 0")
        if hessian not in HESSIAN_METHODS:
            raise ValueError(f"newton.hessian='{hessian}' is unknown; allowed: {list(HESSIAN_METHODS)}")
        self.hessian, self.full_hessian = hessian, bool(full_hessian)
        self.max_simulations = None if max_simulations is None else positive_int("newton", "max_simulations", max_simulations)

    def minimize(self, problem, x0=None, checkpoint=None, resume: dict | None = None):
        budget = SimulationBudget(self.maxfun, self.max_simulations)
        # The interior point's multiplier estimates make its optimality small near an active bound
        # before the iterate gets there: with scipy's barrier defaults it stopped at k = 0.9996 of the
        # box where the pendulum's controller optimum is the bound (psi 4e-5 relative above
        # L-BFGS-B's). A small barrier from the start and gtol 1e-10 reach it to 2e-6 (psi 2e-7 above).
        options = {"gtol": self.gtol, "xtol": self.xtol, "initial_barrier_parameter": 1e-8, "initial_barrier_tolerance": 1e-8}
        spec = ScipyMethod(
            "trust-constr", self.maxiter, options, budget,
            f"budget reached (maxiter={self.maxiter}, maxfun={self.maxfun}, max_simulations={self.max_simulations})",
            bounds=unit_box_kept, constraints=newton_constraints,
            hessp=HessianProducts(self.hessian, self.full_hessian, budget), interior=INTERIOR, stall_note=False,
        )
        return minimize_scipy(self, spec, problem, x0, checkpoint, resume)


@final
class MultiStartLBFGSB(AbstractOptimizer):
    """L-BFGS-B (or SLSQP) from many starts whose evaluations are simulated as one batch.

    One scipy loop per start runs in its own thread; each asks for psi and its gradient at its own
    point and waits. When every live start has asked, their points are simulated in one batched
    solve with sensitivities (:meth:`DesignProblem.evaluate_with_grad`) and the answers are handed
    back, so a round of ``k`` starts costs about one solve of a batch of ``k`` (the compiled backend
    spreads the members over the cores); see :func:`tsopt.optim.batched.polish_batched`. Each start
    is the same L-BFGS-B as :class:`LBFGSB` would run alone from it, until it is dropped.

    Args:
        n_starts: number of starts: the nominal design (or ``x0``) and ``n_starts - 1`` points of
            ``sampler`` in the unit box.
        sampler: ``lhs`` (a scrambled Latin hypercube, ``scipy.stats.qmc``), ``sobol`` (a scrambled
            Sobol sequence) or ``random`` (uniform), each seeded by ``seed``.
        method: ``L-BFGS-B`` or ``SLSQP`` (the latter stops on ``ftol``).
        cluster_radius: starts that run into a basin already found are dropped after the round in
            which that shows: a live start whose best point lies within this distance (scaled
            units) of the minimum of a start that stopped at a stationary point, with no higher
            psi (``0``: none is dropped).
        max_simulations: solves of the whole run (``None``: no limit); a round that would exceed it
            is not solved and its starts stop.
        maxiter, maxfun, ftol, gtol: per start, as :class:`LBFGSB`.

    The record's ``runs`` lists every start (its start and best point, psi, evaluations and status
    ``converged``, ``stopped``, ``maxfun``, ``dropped`` or ``budget``); ``stop_reason`` counts them
    and the distinct minima the converged starts found.
    """

    name = "multistart"
    uses_gradients = True
    SAMPLERS = ("lhs", "sobol", "random")

    # defaults by measurement (experiments/optimizers/README.md, "Global searches"): 64 Sobol starts
    # and cluster_radius 0.05 reach the pendulum's best global basin from 20/20 random starts; 64
    # keeps a round one batch of 64 where a solve is expensive (the tether)
    def __init__(self, n_starts: int = 64, seed: int = 1, maxiter: int = 100, ftol: float = 1e-9, gtol: float = 1e-6,
                 maxfun: int = 150, sampler: str = "sobol", method: str = "L-BFGS-B", cluster_radius: float = 0.05,
                 max_simulations: int | None = None) -> None:
        self.n_starts = positive_int("multistart", "n_starts", n_starts)
        self.seed = positive_int("multistart", "seed", seed)
        self.maxiter = positive_int("multistart", "maxiter", maxiter)
        self.maxfun = positive_int("multistart", "maxfun", maxfun)
        self.ftol, self.gtol = float(ftol), float(gtol)
        if sampler not in self.SAMPLERS:
            raise ValueError(f"multistart.sampler='{sampler}' is unknown; allowed: {list(self.SAMPLERS)}")
        self.sampler = sampler
        self.method, self.cluster_radius = check_local("multistart", method, cluster_radius)
        self.max_simulations = None if max_simulations is None else positive_int("multistart", "max_simulations", max_simulations)
        if self.max_simulations is not None and self.max_simulations < self.n_starts:
            raise ValueError(f"multistart.max_simulations={max_simulations} cannot hold one round of the "
                             f"n_starts={self.n_starts} starts")

    def starts(self, problem: DesignProblem, x0=None) -> np.ndarray:
        """``(n_starts, h)``: the nominal design first, then the sampler's points."""
        first = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        n, d = self.n_starts - 1, problem.dim
        if n == 0:
            rest = np.empty((0, d))
        elif self.sampler == "lhs":
            from scipy.stats import qmc  # scipy.stats costs ~0.4 s to import: only a multi-start run pays it

            rest = qmc.LatinHypercube(d=d, seed=self.seed).random(n)
        elif self.sampler == "sobol":
            rest = sobol_points(d, n, self.seed)
        else:
            rest = np.random.default_rng(self.seed).uniform(0.0, 1.0, (n, d))
        return np.vstack([first[None], np.asarray(rest, dtype=float).reshape(-1, d)])

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        bounds_only(self, problem)
        if resume is not None:
            raise ValueError("multistart: scipy cannot restore its L-BFGS-B states; start the run afresh")
        X0 = self.starts(problem, x0)
        problem.reset_counters()
        t0 = time.perf_counter()
        out = polish_batched(problem, X0, name=self.name, method=self.method, maxiter=self.maxiter, ftol=self.ftol,
                             gtol=self.gtol, maxfun=self.maxfun, cluster_radius=self.cluster_radius,
                             max_simulations=self.max_simulations, t0=t0)
        best = out.starts[out.start]
        stop = f"{out.summary()}: {best['message']}"
        return self._record(problem, out.x, out.psi, out.psi0, t0, stop, out.history, seed=self.seed, runs=out.starts)
