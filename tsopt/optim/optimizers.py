"""Optimizers on a :class:`DesignProblem`: L-BFGS-B and SLSQP (scipy), CMA-ES (pycma).

All work on the same scaled coordinates and return one :class:`OptimizationResult`. CMA-ES
speaks ask / tell / stop / result (pycma's interface) and evaluates each generation's whole
population in one batched simulation; :func:`minimize_lockstep` advances several CMA-ES runs
together so that their populations share that solve.
"""

from __future__ import annotations

import abc
import contextlib
import hashlib
import logging
import math
import threading
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import cma
import numpy as np
from scipy.optimize import (
    BFGS,
    Bounds,
    NonlinearConstraint,
    OptimizeResult,
    differential_evolution,
    dual_annealing,
    minimize,
)
from scipy.stats import qmc

from tsopt.optim.constraints import VIOLATION_TOL
from tsopt.optim.hessian import METHODS as HESSIAN_METHODS
from tsopt.optim.hessian import resolve as resolve_hessian
from tsopt.optim.problem import DesignProblem, evaluate_many
from tsopt.optim.result import OptimizationResult

log = logging.getLogger("tsopt")


def _positive_int(owner: str, key: str, value) -> int:
    if int(value) != value or value < 1:
        raise ValueError(f"{owner}.{key}={value} must be an integer >= 1")
    return int(value)


def _feasible(x: np.ndarray, psi: float, problem: DesignProblem) -> bool:
    inside = bool(np.all(x >= -1e-12) and np.all(x <= 1 + 1e-12))
    ok = problem.constraints.violation(x) <= VIOLATION_TOL
    return inside and ok and math.isfinite(psi) and psi < problem.failure_penalty


@contextlib.contextmanager
def _no_pycma_files():
    """pycma's augmented Lagrangian builds its file loggers on its first evaluation, whatever
    ``logging=0`` says later: they create an empty ``outcmaes/`` below the working directory
    (and, with ``logging=0``, write nothing into it). The folder, where this call created it and
    it is still empty, is removed again: only public behaviour of pycma and the standard library
    (pycma's own switch is a private module attribute)."""
    folder = Path("outcmaes")
    existed = folder.exists()
    try:
        yield
    finally:
        if not existed:
            with contextlib.suppress(OSError):  # not empty (someone else's files), or gone already
                folder.rmdir()


def _finite(v: float) -> float | None:
    """A history value: ``None`` for the ``inf`` of "no feasible design yet" (JSON has no inf)."""
    return v if math.isfinite(v) else None


def _bounds_only(opt: AbstractOptimizer, problem: DesignProblem) -> None:
    """Refuse a constrained problem in an optimizer that handles bounds only."""
    if len(problem.constraints):
        raise ValueError(f"optimizer {opt.name} handles bounds only, and problem '{problem.name}' has "
                         f"{len(problem.constraints)} constraint(s): use slsqp, trust_constr or cmaes")


class AbstractOptimizer(abc.ABC):
    """An optimizer: ``minimize(problem, x0=None, checkpoint=None, resume=None) -> OptimizationResult``.

    ``lockstep`` optimizers (population methods) also speak ``begin(problem) -> run`` with
    ask / tell / stop / result / state_dict / load_state_dict, so that a study can advance
    several of them with one batched simulation per generation (:func:`minimize_lockstep`).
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

    def _record(self, problem, x, psi, psi0, t0, stop, history, seed=None) -> OptimizationResult:
        x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
        objective = (problem.gradient_criterion.describe()
                     if self.uses_gradients and problem.gradient_criterion is not problem.criterion else "")
        return OptimizationResult(objective=objective,
            concept=problem.name, optimizer=self.name, params=problem.params(x), x=x.tolist(),
            psi=float(psi), psi_initial=float(psi0), n_simulations=problem.n_simulations,
            n_gradients=problem.n_gradients, wall_s=time.perf_counter() - t0, stop_reason=stop,
            feasible=_feasible(x, float(psi), problem), history=history, n_failed=problem.n_failed,
            failure_reasons=dict(problem.failure_reasons), seed=seed, max_violation=problem.constraints.violation(x),
            n_hessp=problem.n_hessp, paths=problem.paths(),
        )


class _ScipyGradient(AbstractOptimizer):
    """Shared driver of the gradient-based scipy methods (exact torch gradients, jac=True).

    ``checkpoint(state)``, when given, is called after every iteration with a JSON-able state;
    ``minimize(..., resume=state)`` restarts from its best iterate with the history and counters
    kept (scipy's quasi-Newton memory is not restored, so a resumed run is close to, not bit
    for bit equal to, an uninterrupted one).
    """

    uses_gradients = True

    method = ""

    def __init__(self, maxiter: int = 100, ftol: float = 1e-9, gtol: float = 1e-6, maxfun: int = 150) -> None:
        self.maxiter = _positive_int(self.name, "maxiter", maxiter)
        self.maxfun = _positive_int(self.name, "maxfun", maxfun)
        self.ftol, self.gtol = float(ftol), float(gtol)

    def _options(self, maxiter: int) -> dict:
        return {"maxiter": maxiter, "ftol": self.ftol}

    def _bounds(self, problem):
        return problem.space.unit_bounds()

    def _constraints(self, problem) -> dict:
        """``minimize``'s constraint arguments (bounds-only methods refuse constraints)."""
        _bounds_only(self, problem)
        return {}

    @staticmethod
    def _begin(problem, x0, resume: dict | None):
        """The start, the run's state (fresh, or a checkpoint's with its counters) and its clock."""
        x0 = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        problem.reset_counters()
        state = {"psi0": None, "best": math.inf, "x": x0.copy(), "it": 0, "elapsed": 0.0, "history": []}
        if resume is not None:
            state.update({k: v for k, v in resume.items() if k != "counters"})
            problem.load_counters(resume["counters"])
            state["x"] = x0 = np.asarray(state["x"], dtype=float)
        return x0, state, time.perf_counter() - state["elapsed"]

    def _over_budget(self, problem) -> bool:
        """Would one more value+gradient evaluation exceed the budget?"""
        return problem.n_gradients >= self.maxfun

    def _budget_reason(self) -> str:
        return f"budget reached (maxiter={self.maxiter}, maxfun={self.maxfun})"

    def _entry(self, problem, iteration: int, best: float, elapsed: float) -> dict:
        """One history entry (history.csv, trackers)."""
        return {"iteration": iteration, "n_simulations": problem.n_simulations, "psi_best": _finite(best),
                "elapsed_s": elapsed}

    def _log(self, problem, state: dict) -> None:
        log.info(
            "[%s %s] iter %3d  sims %4d  best psi %.10g  (%.1f s)", problem.name, self.name,
            state["it"], problem.n_simulations, state["best"], state["elapsed"],
        )

    def _run(self, problem, fun, callback, x0, remaining: int, state: dict, first: dict) -> str:
        """scipy's ``minimize`` from ``x0``; returns its stop message."""
        res = minimize(
            fun, x0, jac=True, method=self.method, bounds=self._bounds(problem),
            callback=callback, options=self._options(remaining), **self._constraints(problem),
        )
        return str(res.message) + _stalled(problem, x0, first.get("g0"), state["psi0"])

    def _stop(self, problem, stop: str) -> str:
        """The record's stop reason from scipy's message (or the budget's)."""
        return stop

    def minimize(self, problem, x0=None, checkpoint=None, resume: dict | None = None):
        x0, state, t0 = self._begin(problem, x0, resume)
        history: list[dict] = state["history"]
        first: dict = {}  # the gradient at the start (not part of the checkpoint)

        def fun(u):
            if self._over_budget(problem):
                raise _Budget()
            psi, g = problem.value_and_grad(u)
            first.setdefault("g0", np.asarray(g, dtype=float))
            # the best-so-far: the lowest psi among iterates that satisfy the constraints
            if psi < state["best"] and problem.constraints.violation(u) <= VIOLATION_TOL:
                state["best"], state["x"] = psi, np.array(u, dtype=float)
            state["last"] = (psi, np.array(u, dtype=float))
            if state["psi0"] is None:
                state["psi0"] = psi
                history.append(self._entry(problem, 0, state["best"], 0.0))
                problem.notify(self.name, history[-1])
            return psi, g

        def callback(*args):
            state["it"] += 1
            state["elapsed"] = time.perf_counter() - t0
            history.append(self._entry(problem, state["it"], state["best"], round(state["elapsed"], 3)))
            problem.notify(self.name, history[-1])
            self._log(problem, state)
            if checkpoint is not None:
                checkpoint({**{k: v for k, v in state.items() if k != "last"}, "x": state["x"].tolist(),
                            "counters": problem.counters()})

        remaining = self.maxiter - state["it"]
        try:
            if remaining <= 0:
                raise _Budget()
            stop = self._run(problem, fun, callback, x0, remaining, state, first)
        except _Budget:
            stop = self._budget_reason()
        if not math.isfinite(state["best"]) and "last" in state:  # no iterate was feasible: report the last
            state["best"], state["x"] = state["last"][0], state["last"][1]
        state.pop("last", None)
        return self._record(problem, state["x"], state["best"], state["psi0"], t0, self._stop(problem, stop), history)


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


class _Budget(Exception):
    pass


class LBFGSB(_ScipyGradient):
    """``scipy.optimize.minimize(method="L-BFGS-B", jac=True, bounds=unit box)``.

    Args:
        maxiter: iterations. maxfun: value+gradient evaluations.
        ftol, gtol: scipy's relative-reduction and projected-gradient tolerances (scaled units).
    """

    name = "lbfgsb"
    method = "L-BFGS-B"

    def _options(self, maxiter):
        return {"maxiter": maxiter, "ftol": self.ftol, "gtol": self.gtol, "maxfun": self.maxfun}


class MultiStartLBFGSB(AbstractOptimizer):
    """L-BFGS-B from several starts whose evaluations are simulated as one batch.

    One L-BFGS-B (scipy) per start runs in its own thread; each asks for psi and its gradient at
    its own point and waits. When every live start has asked, their points are simulated in one
    batched solve with sensitivities (:meth:`DesignProblem.evaluate_with_grad`) and the answers
    are handed back, so a round of ``k`` starts costs about one solve of a batch of ``k``
    (the compiled backend spreads the members over the cores). The threads only wait on each
    other: scipy's loop is Python, the solve runs in the coordinating thread. Each start is the
    same L-BFGS-B as :class:`LBFGSB` would run alone from it.

    Args:
        n_starts: number of starts: the nominal design (or ``x0``) and ``n_starts - 1`` points of a
            scrambled Latin hypercube in the unit box (``scipy.stats.qmc``, seeded).
        seed: the hypercube's seed.
        maxiter, maxfun, ftol, gtol: per start, as :class:`LBFGSB`.
    """

    name = "multistart"
    uses_gradients = True

    def __init__(self, n_starts: int = 8, seed: int = 1, maxiter: int = 100, ftol: float = 1e-9, gtol: float = 1e-6,
                 maxfun: int = 150) -> None:
        self.n_starts = _positive_int("multistart", "n_starts", n_starts)
        self.seed = _positive_int("multistart", "seed", seed)
        self.maxiter = _positive_int("multistart", "maxiter", maxiter)
        self.maxfun = _positive_int("multistart", "maxfun", maxfun)
        self.ftol, self.gtol = float(ftol), float(gtol)

    def starts(self, problem: DesignProblem, x0=None) -> np.ndarray:
        """``(n_starts, h)``: the nominal design first, then the hypercube's points."""
        first = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        rest = qmc.LatinHypercube(d=problem.dim, seed=self.seed).random(self.n_starts - 1) if self.n_starts > 1 else []
        return np.vstack([first[None], np.asarray(rest, dtype=float).reshape(-1, problem.dim)])

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        _bounds_only(self, problem)
        if resume is not None:
            raise ValueError("multistart: scipy cannot restore its L-BFGS-B states; start the run afresh")
        X0 = self.starts(problem, x0)
        k = len(X0)
        problem.reset_counters()
        t0 = time.perf_counter()
        cv = threading.Condition()
        asked: dict[int, np.ndarray] = {}
        answers: dict[int, tuple[float, np.ndarray]] = {}
        finished: dict[int, object] = {}
        best = {"psi": math.inf, "x": X0[0].copy(), "start": 0}
        history: list[dict] = []
        options = {"maxiter": self.maxiter, "ftol": self.ftol, "gtol": self.gtol, "maxfun": self.maxfun}

        asks = [0] * k  # value+gradient evaluations per start: maxfun is a hard budget, as for LBFGSB

        def make_fun(i):
            def fun(u):
                if asks[i] >= self.maxfun:
                    raise _Budget()  # scipy checks maxfun only between iterations, and overshoots it
                asks[i] += 1
                with cv:
                    asked[i] = np.array(u, dtype=float)
                    cv.notify_all()
                    cv.wait_for(lambda: i in answers)
                    return answers.pop(i)
            return fun

        def work(i):
            try:
                out = minimize(make_fun(i), X0[i], jac=True, method="L-BFGS-B", bounds=problem.space.unit_bounds(),
                               options=options)
            except _Budget:
                out = OptimizeResult(success=False, message=f"budget reached (maxfun={self.maxfun})")
            except BaseException as err:  # handed to the coordinator, which re-raises it
                out = err
            with cv:
                finished[i] = out
                cv.notify_all()

        threads = [threading.Thread(target=work, args=(i,), daemon=True, name=f"multistart-{i}") for i in range(k)]
        for th in threads:
            th.start()
        psi0 = None
        rounds = 0
        while True:
            with cv:
                cv.wait_for(lambda: len(asked) + len(finished) == k)
                if len(finished) == k:
                    break
                batch = dict(asked)
                asked.clear()
            ids = sorted(batch)
            U = np.stack([batch[i] for i in ids])
            ev = problem.evaluate_with_grad(U)
            reply = {}
            for j, i in enumerate(ids):
                if ev.failed[j]:
                    reply[i] = (problem.failure_penalty, np.zeros(problem.dim))
                    continue
                reply[i] = (float(ev.psi[j]), np.asarray(ev.grad[j], dtype=float))
                if reply[i][0] < best["psi"]:
                    best.update(psi=reply[i][0], x=U[j].copy(), start=i)
            if psi0 is None and 0 in reply:
                psi0 = reply[0][0]
            rounds += 1
            entry = {"iteration": rounds, "n_simulations": problem.n_simulations, "psi_best": _finite(best["psi"]),
                     "elapsed_s": round(time.perf_counter() - t0, 3)}
            history.append(entry)
            problem.notify(self.name, entry)
            log.info("[%s multistart] round %3d  %d of %d starts asked  sims %4d  best psi %.10g (start %d)  (%.1f s)",
                     problem.name, rounds, len(ids), k, problem.n_simulations, best["psi"], best["start"],
                     time.perf_counter() - t0)
            with cv:
                answers.update(reply)
                cv.notify_all()
        for th in threads:
            th.join()
        errors = [v for v in finished.values() if isinstance(v, BaseException)]
        if errors:
            raise errors[0]
        converged = sum(bool(finished[i].success) for i in range(k))
        stop = (f"{converged} of {k} starts converged in {rounds} batched rounds; best from start {best['start']}: "
                f"{finished[best['start']].message}")
        return self._record(problem, best["x"], best["psi"], psi0, t0, stop, history, seed=self.seed)


class SLSQP(_ScipyGradient):
    """Sequential quadratic programming, ``scipy.optimize.minimize(method="SLSQP")``.

    The paper's deterministic optimizer is an SQP method (NLPQL, Schittkowski); SLSQP is its
    scipy counterpart.
    """

    name = "slsqp"
    method = "SLSQP"

    def _constraints(self, problem) -> dict:
        return {"constraints": problem.constraints.scipy()} if len(problem.constraints) else {}


class TrustConstr(_ScipyGradient):
    """Trust-region interior point / SQP, ``scipy.optimize.minimize(method="trust-constr")``,
    with the constraints as one ``NonlinearConstraint`` (exact Jacobians) and the bounds as
    ``Bounds``; the Hessian of the Lagrangian is approximated by BFGS updates.

    ``ftol`` is unused; the method stops on ``gtol`` (optimality) or ``xtol`` (step size).
    """

    name = "trust_constr"
    method = "trust-constr"

    def _options(self, maxiter):
        return {"maxiter": maxiter, "gtol": self.gtol, "xtol": 1e-10, "initial_barrier_parameter": 1e-4,
                "initial_barrier_tolerance": 1e-4}

    def _bounds(self, problem):
        return Bounds(np.zeros(problem.dim), np.ones(problem.dim))

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        with warnings.catch_warnings():
            # the BFGS approximation of a linear constraint's (zero) Hessian skips its update and
            # says so on every iteration; harmless
            warnings.filterwarnings("ignore", message="delta_grad == 0.0", category=UserWarning)
            return super().minimize(problem, x0, checkpoint, resume)

    def _constraints(self, problem) -> dict:
        cs = problem.constraints
        if not len(cs):
            return {}
        ineq = cs.kinds == "ineq"
        lower = np.zeros(len(cs))
        upper = np.where(ineq, np.inf, 0.0)
        return {"constraints": [NonlinearConstraint(cs.values, lower, upper, jac=cs.jacobian, hess=BFGS())],
                "hess": BFGS()}


#: how far inside the unit box :class:`TrustNewton` starts from a start on its boundary: the interior
#: point's iterates keep a design on a bound there (from the tuned mass damper's nominal gain g = 0
#: it ended at psi 4.2 where L-BFGS-B found 0.247 at g's upper bound)
INTERIOR = 1e-3


class TrustNewton(_ScipyGradient):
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
    method = "trust-constr"

    def __init__(self, maxiter: int = 100, gtol: float = 1e-10, xtol: float = 1e-10, maxfun: int = 150,
                 max_simulations: int | None = None, hessian: str = "auto", full_hessian: bool = True) -> None:
        super().__init__(maxiter=maxiter, gtol=gtol, maxfun=maxfun)
        self.xtol = float(xtol)
        if not self.xtol > 0:
            raise ValueError(f"newton.xtol={xtol} must be > 0")
        if hessian not in HESSIAN_METHODS:
            raise ValueError(f"newton.hessian='{hessian}' is unknown; allowed: {list(HESSIAN_METHODS)}")
        self.hessian, self.full_hessian = hessian, bool(full_hessian)
        self.max_simulations = None if max_simulations is None else _positive_int("newton", "max_simulations", max_simulations)

    def _spent(self, problem, more: int, gradient: bool) -> bool:
        """Would ``more`` simulations (a value+gradient evaluation when ``gradient``) exceed a budget?"""
        ms = self.max_simulations
        return (gradient and problem.n_gradients >= self.maxfun) or (ms is not None and problem.n_simulations + more > ms)

    def _over_budget(self, problem) -> bool:
        vg_cost = 1 + 2 * problem.dim if problem.sensitivity == "fd" else 1  # simulations per value+gradient
        return self._spent(problem, vg_cost, True)

    def _budget_reason(self) -> str:
        return f"budget reached (maxiter={self.maxiter}, maxfun={self.maxfun}, max_simulations={self.max_simulations})"

    def _entry(self, problem, iteration, best, elapsed):
        return {**super()._entry(problem, iteration, best, elapsed), "n_hessp": problem.n_hessp}

    def _log(self, problem, state):
        log.info("[%s newton] iter %3d  sims %4d  hessp %4d  best psi %.10g  (%.1f s)", problem.name,
                 state["it"], problem.n_simulations, problem.n_hessp, state["best"], state["elapsed"])

    def _stop(self, problem, stop):
        return stop + f"; {problem.n_gradients} value+gradient evaluations, {problem.n_hessp} Hessian-vector products"

    def _run(self, problem, fun, callback, x0, remaining, state, first):
        h = problem.dim
        cache: dict = {"x": None, "H": None}
        method = self.hessian if self.hessian != "auto" else resolve_hessian(
            problem.system, problem.gradient_criterion, problem.space, problem.solver)
        hv_cost = 3 if method == "fd" else 1  # simulations per Hessian-vector product

        def hessp(u, v):
            u, v = np.asarray(u, dtype=float), np.ravel(v)
            if not self.full_hessian:
                if self._spent(problem, hv_cost, False):
                    raise _Budget()
                return problem.hessp(u, v, method)
            if cache["x"] is None or not np.array_equal(cache["x"], u):
                if self._spent(problem, h * hv_cost, False):
                    raise _Budget()
                H = problem.hessp(u, np.eye(h), method)
                cache["x"], cache["H"] = u.copy(), 0.5 * (H + H.T)
            return cache["H"] @ v

        extra = {}
        cs = problem.constraints
        if len(cs):  # as TrustConstr, without its BFGS for the objective (whose products are exact here)
            upper = np.where(cs.kinds == "ineq", np.inf, 0.0)
            extra["constraints"] = [NonlinearConstraint(cs.values, np.zeros(len(cs)), upper, jac=cs.jacobian, hess=BFGS())]
        # The interior point's multiplier estimates make its optimality small near an active bound
        # before the iterate gets there: with scipy's barrier defaults it stopped at k = 0.9996 of the
        # box where the pendulum's controller optimum is the bound (psi 4e-5 relative above
        # L-BFGS-B's). A small barrier from the start and gtol 1e-10 reach it to 2e-6 (psi 2e-7 above).
        options = {"maxiter": remaining, "gtol": self.gtol, "xtol": self.xtol, "initial_barrier_parameter": 1e-8,
                   "initial_barrier_tolerance": 1e-8}
        inner = np.clip(x0, INTERIOR, 1.0 - INTERIOR)
        if state["psi0"] is None and not np.array_equal(inner, x0):
            fun(x0)  # psi of the start itself, then the interior point starts inside the box
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="delta_grad == 0.0", category=UserWarning)
            res = minimize(fun, inner, jac=True, hessp=hessp, method=self.method,
                           bounds=Bounds(np.zeros(h), np.ones(h), keep_feasible=True), callback=callback,
                           options=options, **extra)
        return str(res.message)


class CMAES(AbstractOptimizer):
    """CMA-ES (the ``cma`` package) on the unit box with pycma's own bound handling.

    Args:
        sigma0: initial step size in scaled units (pycma advises ~1/4 of the box).
        popsize: population size (``None``: pycma's default ``4 + 3 ln h``).
        maxiter: generations. tolfun, tolx: pycma's stop tolerances.
        seed: random seed (>= 1); the same seed gives the same run.
        max_simulations: stop after this many simulations (``None``: no limit).
        checkpoint_every: generations between ``checkpoint`` calls of :meth:`minimize`.
    """

    name = "cmaes"
    lockstep = True

    def __init__(
        self, sigma0: float = 0.25, popsize: int | None = None, maxiter: int = 150,
        tolfun: float = 1e-9, tolx: float = 1e-6, seed: int = 1, max_simulations: int | None = None,
        checkpoint_every: int = 10,
    ) -> None:
        if not 0 < float(sigma0) <= 1:
            raise ValueError(f"cmaes.sigma0={sigma0} must be in (0, 1] (scaled units)")
        self.sigma0 = float(sigma0)
        self.popsize = None if popsize is None else _positive_int("cmaes", "popsize", popsize)
        self.maxiter = _positive_int("cmaes", "maxiter", maxiter)
        self.tolfun, self.tolx = float(tolfun), float(tolx)
        self.seed = _positive_int("cmaes", "seed", seed)
        self.max_simulations = None if max_simulations is None else _positive_int("cmaes", "max_simulations", max_simulations)
        self.checkpoint_every = _positive_int("cmaes", "checkpoint_every", checkpoint_every)

    def begin(self, problem: DesignProblem, x0: np.ndarray | None = None) -> CMAESRun:
        """Start a run (ask / tell / stop / result)."""
        return CMAESRun(self, problem, x0)

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        run = self.begin(problem, x0)
        if resume is not None:
            run.load_state_dict(resume)
        save = None if checkpoint is None else (lambda states: checkpoint(states[0]))
        return minimize_lockstep([run], save, self.checkpoint_every, resumed=resume is not None)[0]


class CMAESRun:
    """One CMA-ES run in ask / tell form (see :class:`CMAES`)."""

    def __init__(self, opt: CMAES, problem: DesignProblem, x0=None) -> None:
        self.opt, self.problem = opt, problem
        self.x0 = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        # pycma draws from opts["randn"]; by default numpy's global generator, which runs in
        # lockstep would share. Each run owns a RandomState seeded with its seed instead: runs
        # advanced together draw what they would draw alone, and a checkpoint needs only the
        # fitness values told so far (the strategy is rebuilt by replaying them, see state_dict).
        self.random = np.random.RandomState(opt.seed)
        opts = {
            "bounds": [0.0, 1.0], "randn": self.random.randn, "maxiter": opt.maxiter,
            "tolfun": opt.tolfun, "tolx": opt.tolx, "verbose": -9, "verb_disp": 0, "verb_log": 0,
        }
        if opt.popsize:
            opts["popsize"] = opt.popsize
        if problem.dim == 1:
            # pycma 4.6 raises "not yet initialized (dimension needed)" in 1-D whenever it
            # clips the std to maxstd; an infinite maxstd switches that clipping off.
            opts["maxstd"] = math.inf
        problem.reset_counters()
        self.es = cma.CMAEvolutionStrategy(self.x0.tolist(), opt.sigma0, opts)
        self.t0 = time.perf_counter()
        self.psi0: float | None = None
        self.history: list[dict] = []
        self.best, self.xbest = math.inf, self.x0.copy()
        self.fitness: list[list[float]] = []  # per generation, what tell gave pycma
        # constraints: pycma's augmented Lagrangian turns (psi, g) into the fitness it is told;
        # psi of the population is evaluated in one batch first, the AL looks it up per member
        self._psi_of: dict[bytes, float] = {}
        self.al = (cma.ConstrainedFitnessAL(lambda x: self._psi_of[np.asarray(x, dtype=float).tobytes()],
                                            problem.constraints.pycma_g, archives=False, logging=0)
                   if len(problem.constraints) else None)
        self.asked = hashlib.sha256()  # of every population asked, to verify a replay

    def ask(self) -> np.ndarray:
        X = np.array(self.es.ask())
        self.asked.update(np.ascontiguousarray(X, dtype=float).tobytes())
        return X

    def _tell(self, X: np.ndarray, psi) -> None:
        f = [float(v) for v in psi]
        self.es.tell(list(X), f)
        self.fitness.append(f)

    def tell(self, X: np.ndarray, psi: np.ndarray) -> None:
        if self.al is None:
            self._tell(X, psi)
            candidates = range(len(psi))
        else:
            X = np.asarray(X, dtype=float)
            self._psi_of = {x.tobytes(): float(v) for x, v in zip(X, psi)}
            with _no_pycma_files():
                self._tell(X, [self.al(x) for x in X])
                self.al.update(self.es)
            # the best-so-far is the best *feasible* design (the AL fitness changes over time)
            candidates = [i for i in range(len(psi)) if self.problem.constraints.violation(X[i]) <= VIOLATION_TOL]
        for i in candidates:
            if psi[i] < self.best:
                self.best, self.xbest = float(psi[i]), np.array(X[i])
        gen = self.es.countiter
        entry = {"iteration": gen, "n_simulations": self.problem.n_simulations, "psi_best": _finite(self.best),
                 "elapsed_s": round(time.perf_counter() - self.t0, 3)}
        self.history.append(entry)
        self.problem.notify(self.opt.name, entry)
        log.info(
            "[%s cmaes] gen %3d  sims %4d  best psi %.10g  sigma %.2e  (%.1f s)", self.problem.name, gen,
            self.problem.n_simulations, self.best, self.es.sigma, time.perf_counter() - self.t0,
        )

    def start_value(self, psi0: float) -> None:
        """Record psi of the start (evaluated by the driver); the run's clock starts here."""
        self.psi0 = float(psi0)
        if psi0 < self.best and self.problem.constraints.violation(self.x0) <= VIOLATION_TOL:
            self.best = float(psi0)
        entry = {"iteration": 0, "n_simulations": self.problem.n_simulations, "psi_best": _finite(self.best),
                 "elapsed_s": 0.0}
        self.history.append(entry)
        self.problem.notify(self.opt.name, entry)

    def state_dict(self) -> dict:
        """Everything needed to continue this run bit for bit, as plain data (JSON-able): the
        fitness values told to pycma per generation (the strategy is rebuilt from the seed by
        replaying them, so no pickled object is ever loaded) and a digest of what it asked."""
        return {"seed": self.opt.seed, "fitness": [list(f) for f in self.fitness],
                "asked_sha256": self.asked.hexdigest(), "psi0": self.psi0, "history": list(self.history),
                "best": self.best, "xbest": self.xbest.tolist(), "counters": self.problem.counters(),
                "elapsed": time.perf_counter() - self.t0}

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` (on a run just begun with the same optimizer settings
        and problem): replays the told fitness values through ask / tell without simulating."""
        if self.es.countiter != 0:
            raise ValueError("load_state_dict needs a run that has not started (begin() a new one)")
        if self.al is not None:
            raise ValueError("a constrained CMA-ES run cannot be resumed (the augmented Lagrangian's coefficients "
                             "are not part of the checkpoint); start the run afresh")
        if state.get("seed") != self.opt.seed:
            raise ValueError(f"CMA-ES checkpoint of seed {state.get('seed')} given to a run of seed {self.opt.seed}")
        for f in state["fitness"]:
            self.es.stop()  # as the driver does before every ask
            self._tell(self.ask(), f)
        if self.asked.hexdigest() != state["asked_sha256"]:
            raise ValueError("the CMA-ES checkpoint does not replay to the populations it was taken from "
                             "(other optimizer settings, start or pycma version); start the run afresh")
        self.psi0, self.history = state["psi0"], list(state["history"])
        self.best, self.xbest = state["best"], np.asarray(state["xbest"], dtype=float)
        self.problem.load_counters(state["counters"])
        self.t0 = time.perf_counter() - state["elapsed"]

    def stop(self) -> dict:
        st = dict(self.es.stop())
        ms = self.opt.max_simulations
        if ms is not None and self.problem.n_simulations >= ms:
            st["max_simulations"] = ms
        return st

    def result(self) -> OptimizationResult:
        stop = ", ".join(f"{k}={v}" for k, v in self.stop().items()) or "not stopped"
        if self.al is not None:
            # the augmented Lagrangian's mean is its answer (pycma advises xfavorite): an equality
            # constraint is met in the limit, rarely by a sampled member to 1e-6; evaluate it
            # (one simulation) and take it where it is feasible and better, or nothing feasible was seen
            xf = np.clip(np.asarray(self.es.result.xfavorite, dtype=float), 0.0, 1.0)
            psi_f = float(self.problem.evaluate(xf[None])[0])
            cs = self.problem.constraints
            if not math.isfinite(self.best) or (cs.violation(xf) <= VIOLATION_TOL and psi_f < self.best):
                self.best, self.xbest = psi_f, xf
        return self.opt._record(
            self.problem, self.xbest, self.best, self.psi0, self.t0, stop, self.history, seed=self.opt.seed
        )


def _shareable(runs: Sequence[CMAESRun]) -> bool:
    p0 = runs[0].problem
    return all(r.problem.system is p0.system and r.problem.criterion is p0.criterion and r.problem.solver == p0.solver for r in runs)


def minimize_lockstep(
    runs: Sequence[CMAESRun], checkpoint=None, checkpoint_every: int = 10, resumed: bool = False
) -> list[OptimizationResult]:
    """Advance CMA-ES runs together; each generation of all runs is one batched simulation.

    Runs whose problems do not share system, criterion and solver are evaluated per run.
    ``checkpoint(states)`` is called every ``checkpoint_every`` generations with
    ``[run.state_dict() for run in runs]`` (a consistent snapshot of all runs); pass
    ``resumed=True`` after ``load_state_dict`` to continue without re-evaluating the starts.
    Continuing from a snapshot gives bit for bit the result of an uninterrupted run.
    """
    def evaluate(active, X):
        if _shareable(active):
            return evaluate_many([r.problem for r in active], X)
        return [r.problem.evaluate(x) for r, x in zip(active, X)]

    if not resumed:
        t0 = time.perf_counter()
        for r in runs:
            r.t0 = t0
        for r, psi0 in zip(runs, evaluate(list(runs), [r.x0[None] for r in runs])):
            r.start_value(psi0[0])
    generation = 0
    while True:
        active = [r for r in runs if not r.stop()]
        if not active:
            break
        X = [r.ask() for r in active]
        for r, x, f in zip(active, X, evaluate(active, X)):
            r.tell(x, f)
        generation += 1
        if checkpoint is not None and generation % checkpoint_every == 0:
            checkpoint([r.state_dict() for r in runs])
    return [r.result() for r in runs]


class _ScipyGlobal(AbstractOptimizer):
    """Shared driver of scipy's stochastic global optimizers on the unit box.

    ``checkpoint`` is not called and ``resume`` is refused: scipy offers no way to save and
    restore their internal state, so an interrupted run restarts (a finished run of a study
    is kept, as for every optimizer). History: one entry per scipy callback (a DE generation,
    an annealing minimum).
    """

    def __init__(self, maxiter: int = 100, seed: int = 1, max_simulations: int | None = None) -> None:
        self.maxiter = _positive_int(self.name, "maxiter", maxiter)
        self.seed = _positive_int(self.name, "seed", seed)
        self.max_simulations = None if max_simulations is None else _positive_int(self.name, "max_simulations", max_simulations)

    @abc.abstractmethod
    def _run(self, problem, f, x0, callback) -> str:
        """Run scipy's optimizer on ``f`` (batched psi of designs ``(m, h)``) from ``x0``;
        return its stop message."""

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        _bounds_only(self, problem)
        if resume is not None:
            raise ValueError(f"{self.name}: scipy cannot restore this optimizer's state; start the run afresh")
        x0 = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        problem.reset_counters()
        t0 = time.perf_counter()
        psi0 = float(problem.evaluate(x0[None])[0])
        state = {"best": psi0, "x": x0.copy()}
        history = [{"iteration": 0, "n_simulations": problem.n_simulations, "psi_best": psi0, "elapsed_s": 0.0}]
        problem.notify(self.name, history[0])

        def f(U):
            """psi of designs ``U`` ``(m, h)`` in one batched solve (best kept, budget checked)."""
            if self.max_simulations is not None and problem.n_simulations >= self.max_simulations:
                raise _Budget()
            U = np.atleast_2d(np.clip(U, 0.0, 1.0))
            psi = problem.evaluate(U)
            i = int(np.argmin(psi))
            if psi[i] < state["best"]:
                state["best"], state["x"] = float(psi[i]), np.array(U[i])
            return psi

        def callback(*args, **kwargs):
            elapsed = time.perf_counter() - t0
            entry = {"iteration": len(history), "n_simulations": problem.n_simulations, "psi_best": state["best"],
                     "elapsed_s": round(elapsed, 3)}
            history.append(entry)
            problem.notify(self.name, entry)
            log.info("[%s %s] iter %3d  sims %4d  best psi %.10g  (%.1f s)", problem.name, self.name,
                     entry["iteration"], problem.n_simulations, state["best"], elapsed)

        try:
            stop = self._run(problem, f, x0, callback)
        except _Budget:
            stop = f"max_simulations={self.max_simulations}"
        if history[-1]["n_simulations"] != problem.n_simulations:  # the work after the last callback
            callback()
        return self._record(problem, state["x"], state["best"], psi0, t0, stop, history, seed=self.seed)


class DifferentialEvolution(_ScipyGlobal):
    """``scipy.optimize.differential_evolution`` with ``vectorized=True``: each generation's
    population is one batched simulation.

    Args:
        maxiter: generations. popsize: population multiplier (scipy: popsize x dimensions
            designs). tol: scipy's relative convergence tolerance. polish: finish with scipy's
            L-BFGS-B on finite differences (off by default: use optimizer=lbfgsb for exact
            gradients). seed, max_simulations: as for CMA-ES.
    """

    name = "de"

    def __init__(self, maxiter: int = 100, popsize: int = 15, tol: float = 1e-8, polish: bool = False, seed: int = 1,
                 max_simulations: int | None = None) -> None:
        super().__init__(maxiter, seed, max_simulations)
        self.popsize = _positive_int("de", "popsize", popsize)
        self.tol, self.polish = float(tol), bool(polish)

    def _run(self, problem, f, x0, callback):
        res = differential_evolution(
            lambda U: f(np.asarray(U).T), problem.space.unit_bounds(), maxiter=self.maxiter, popsize=self.popsize,
            tol=self.tol, polish=self.polish, seed=self.seed, x0=x0, vectorized=True, updating="deferred",
            callback=callback,
        )
        return str(res.message)


class DualAnnealing(_ScipyGlobal):
    """``scipy.optimize.dual_annealing``: generalized simulated annealing (the paper's ASA
    family) with a local search after each annealing step (scipy's L-BFGS-B on finite
    differences; ``no_local_search=True`` gives plain annealing). One design per simulation.

    Args:
        maxiter: annealing iterations. no_local_search: see above. seed, max_simulations: as
            for CMA-ES.
    """

    name = "dual_annealing"

    def __init__(self, maxiter: int = 200, no_local_search: bool = False, seed: int = 1,
                 max_simulations: int | None = 2000) -> None:
        super().__init__(maxiter, seed, max_simulations)
        self.no_local_search = bool(no_local_search)

    def _run(self, problem, f, x0, callback):
        res = dual_annealing(
            lambda u: float(f(u)[0]), problem.space.unit_bounds(), maxiter=self.maxiter, seed=self.seed, x0=x0,
            no_local_search=self.no_local_search, callback=lambda x, e, context: callback(),
        )
        return str(res.message[0] if isinstance(res.message, list) else res.message)


OPTIMIZERS = {"lbfgsb": LBFGSB, "multistart": MultiStartLBFGSB, "slsqp": SLSQP, "trust_constr": TrustConstr, "cmaes": CMAES,
              "de": DifferentialEvolution, "dual_annealing": DualAnnealing, "newton": TrustNewton}


def get_optimizer(name: str, **kwargs) -> AbstractOptimizer:
    """Build a registered optimizer by name; raises ``KeyError`` listing the known ones."""
    if name not in OPTIMIZERS:
        raise KeyError(f"unknown optimizer '{name}'; known: {sorted(OPTIMIZERS)}")
    return OPTIMIZERS[name](**kwargs)


def register_optimizer(name: str, cls) -> None:
    OPTIMIZERS[name] = cls
