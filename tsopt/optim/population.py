"""Population optimizers: CMA-ES (pycma) and scipy's stochastic global optimizers (differential
evolution, dual annealing), each generation's population one batched simulation.

CMA-ES speaks ask / tell / stop / result (pycma's interface); :func:`minimize_lockstep` advances
several CMA-ES runs together so that their populations share that solve. Differential evolution
and dual annealing share one driver, :func:`minimize_global`, which a frozen :class:`GlobalSearch`
tells how to call scipy's optimizer; the optimizer classes hold their settings and that call only.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import final

import numpy as np
from scipy.optimize import differential_evolution, dual_annealing

from tsopt.integrate.ode import check_memory
from tsopt.optim.base import AbstractOptimizer, BudgetSpent, bounds_only, finite, positive_int
from tsopt.optim.constraints import VIOLATION_TOL
from tsopt.optim.problem import DesignProblem, evaluate_many
from tsopt.optim.result import OptimizationResult

log = logging.getLogger("tsopt")


# -- CMA-ES ----------------------------------------------------------------------------------------

def _pycma_default_popsize(dim: int) -> int:
    """pycma's default population, ``4 + int(3 ln h)`` (its option ``popsize``)."""
    return 4 + int(3 * math.log(dim))


def _pycma_bytes(popsize: int, dim: int) -> int:
    """What pycma holds for a population of ``popsize`` members of ``dim`` variables over one
    ask / tell (its weights, the sampled lists and arrays, the sorted fitness). Measured (peak RSS
    growth, cma 4.6.0, popsize 2 x 10^5): 84 B per member for the strategy itself, 967 B over one
    ask / tell at dim 2, 1486 B at dim 10."""
    return popsize * (840 + 65 * dim)


def check_generation_memory(key: str, value: int, members: int, problem: DesignProblem, population_bytes: int) -> None:
    """Refuse a population whose generation (the optimizer's own arrays, ``population_bytes``, and
    the batched solve of its ``members`` designs) needs more memory than is available, before the
    optimizer allocates any of it; the message names ``key=value`` (the setting as a config spells
    it). Calibrated on ``tsopt system=tmd concept=structural optimizer=cmaes optimizer.popsize=200000
    optimizer.maxiter=1``: peak RSS 675 MiB against 471 MiB at popsize 6, i.e. 1.07 kB per member;
    the estimate is 1.4 kB (pycma's and the solve's peaks do not coincide: an upper bound)."""
    solve = problem.batch_memory(members)
    check_memory(f"{key}={value}: one generation of {members} designs", population_bytes + solve,
                 f"{population_bytes / 2**30:.3g} GiB in the optimizer, {solve / 2**30:.3g} GiB for their batched solve",
                 f"give a smaller {key}")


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


@final
class CMAES(AbstractOptimizer):
    """CMA-ES (the ``cma`` package) on the unit box with pycma's own bound handling.

    Args:
        sigma0: initial step size in scaled units (pycma advises ~1/4 of the box).
        popsize: population size, >= 2 (pycma recombines the best half; ``None``: pycma's
            default ``4 + 3 ln h``). A population whose generation does not fit in the available
            memory is refused when the run begins, before pycma allocates it.
        maxiter: generations. tolfun, tolx: pycma's stop tolerances.
        seed: random seed (>= 1); the same seed gives the same run.
        max_simulations: all simulations of the run, restarts included (``None``: no limit); a
            generation that would exceed it is not asked.
        checkpoint_every: generations between ``checkpoint`` calls of :meth:`minimize`.
        restarts: restarts after the first run stops (pycma's ``restarts``); each restart is a
            fresh strategy from a uniformly drawn start in the box (``restart_from="random"``,
            drawn from the run's own generator) or from the run's start (``"start"``, pycma's
            ``fmin`` default).
        bipop: how the restarts' populations are chosen, as pycma's ``fmin`` does it. ``False``
            (IPOP-CMA-ES, Auger and Hansen 2005): the population of restart ``i`` is
            ``popsize0 * incpopsize**i``. ``True`` (BIPOP-CMA-ES, Hansen 2009): a restart is
            "large" (population ``popsize0 * incpopsize**j`` for the ``j``-th large one, sigma0,
            ``maxiter``) unless the evaluations of the small runs so far are fewer than those of
            the large ones; then it is "small": sigma ``sigma0 * 0.01**U``, population
            ``int(popsize0 * (incpopsize**j)**(U'**2))`` and at most ``0.5 * (evaluations of the
            large runs) / population`` generations (``U``, ``U'`` uniform in [0, 1]). As in
            pycma, ``restarts`` counts the large restarts only; the small ones come between them.
        incpopsize: the population factor per (large) restart.
        restart_from: ``random`` or ``start`` (see ``restarts``).

    Every generation of every restart is one batched solve (the ask / tell form of :meth:`begin`,
    so restarting runs advance in lockstep too); the record's ``runs`` lists each restart's
    population, sigma0, generations, evaluations, best psi and stop reason.
    """

    name = "cmaes"
    lockstep = True

    def __init__(
        self, sigma0: float = 0.25, popsize: int | None = None, maxiter: int = 150,
        tolfun: float = 1e-9, tolx: float = 1e-6, seed: int = 1, max_simulations: int | None = None,
        checkpoint_every: int = 10, restarts: int = 0, bipop: bool = False, incpopsize: float = 2.0,
        restart_from: str = "random",
    ) -> None:
        if not 0 < float(sigma0) <= 1:
            raise ValueError(f"cmaes.sigma0={sigma0} must be in (0, 1] (scaled units)")
        self.sigma0 = float(sigma0)
        self.popsize = None if popsize is None else positive_int("cmaes", "popsize", popsize)
        if self.popsize is not None and self.popsize < 2:
            raise ValueError(f"cmaes.popsize={popsize} must be an integer >= 2 (pycma recombines at least 2 members), "
                             "or null for pycma's default")
        self.maxiter = positive_int("cmaes", "maxiter", maxiter)
        self.tolfun, self.tolx = float(tolfun), float(tolx)
        self.seed = positive_int("cmaes", "seed", seed)
        self.max_simulations = None if max_simulations is None else positive_int("cmaes", "max_simulations", max_simulations)
        self.checkpoint_every = positive_int("cmaes", "checkpoint_every", checkpoint_every)
        if int(restarts) != restarts or restarts < 0:
            raise ValueError(f"cmaes.restarts={restarts} must be an integer >= 0")
        self.restarts, self.bipop = int(restarts), bool(bipop)
        if not float(incpopsize) >= 1:
            raise ValueError(f"cmaes.incpopsize={incpopsize} must be >= 1 (the population factor per restart)")
        self.incpopsize = float(incpopsize)
        if restart_from not in ("random", "start"):
            raise ValueError(f"cmaes.restart_from='{restart_from}' is unknown; allowed: ['random', 'start']")
        self.restart_from = restart_from

    def begin(self, problem: DesignProblem, x0: np.ndarray | None = None) -> CMAESRun:
        """Start a run (ask / tell / stop / result)."""
        return CMAESRun(self, problem, x0)

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        run = self.begin(problem, x0)
        if resume is not None:
            run.load_state_dict(resume)
        save = None if checkpoint is None else (lambda states: checkpoint(states[0]))
        return minimize_lockstep([run], save, self.checkpoint_every, resumed=resume is not None)[0]


@final
class CMAESRun:
    """One CMA-ES run in ask / tell form (see :class:`CMAES`), its restarts included."""

    def __init__(self, opt: CMAES, problem: DesignProblem, x0=None) -> None:
        self.opt, self.problem = opt, problem
        popsize0 = opt.popsize or _pycma_default_popsize(problem.dim)
        largest = int(popsize0 * opt.incpopsize**opt.restarts)  # the last IPOP / large BIPOP restart's
        if opt.popsize is not None or opt.restarts:  # pycma's default 4 + 3 ln h is small
            key, value = ("cmaes.popsize", opt.popsize) if not opt.restarts else ("cmaes.restarts", opt.restarts)
            check_generation_memory(key, value, largest, problem, _pycma_bytes(largest, problem.dim))
        self.x0 = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        # pycma draws from opts["randn"]; by default numpy's global generator, which runs in
        # lockstep would share. Each run owns a RandomState seeded with its seed instead: runs
        # advanced together draw what they would draw alone, and a checkpoint needs only the
        # fitness values told so far (the strategy is rebuilt by replaying them, see state_dict).
        # The restarts' draws (BIPOP's U, a random start) come from it too.
        self.random = np.random.RandomState(opt.seed)
        problem.reset_counters()
        import cma  # ~0.5 s (its scipy.stats and matplotlib): only a CMA-ES run pays it

        self._cma = cma
        self.t0 = time.perf_counter()
        self.psi0: float | None = None
        self.history: list[dict] = []
        self.best, self.xbest = math.inf, self.x0.copy()
        self.fitness: list[list[float]] = []  # per generation, what tell gave pycma
        self.asked = hashlib.sha256()  # of every population asked, to verify a replay
        # the evaluations this run asked for (the start's included): the restarts' and the budget's
        # decisions use this count, not the problem's counters, so that a replay repeats them
        self.evaluations = 1
        # pycma's fmin bookkeeping of the restarts (irun, runs_with_small, small_i, large_i)
        self.irun, self.runs_with_small, self.small_evals, self.large_evals = 0, 0, [], []
        self.runs: list[dict] = []  # each finished strategy's record (the first run, then the restarts)
        self.done = False  # the last strategy stopped and no restart followed
        self._start_strategy(self.x0, opt.sigma0, opt.popsize, opt.maxiter, "first")
        self.popsize0, self.maxiter0 = self.es.popsize, opt.maxiter

    def _start_strategy(self, x0: np.ndarray, sigma0: float, popsize: int | None, maxiter: float, kind: str) -> None:
        """A fresh pycma strategy (the first run or a restart) and its constraint handler."""
        opt, problem = self.opt, self.problem
        opts = {
            "bounds": [0.0, 1.0], "randn": self.random.randn, "maxiter": maxiter,
            "tolfun": opt.tolfun, "tolx": opt.tolx, "verbose": -9, "verb_disp": 0, "verb_log": 0,
        }
        if popsize:
            opts["popsize"] = popsize
        if problem.dim == 1:
            # pycma 4.6 raises "not yet initialized (dimension needed)" in 1-D whenever it
            # clips the std to maxstd; an infinite maxstd switches that clipping off.
            opts["maxstd"] = math.inf
        self.es = self._cma.CMAEvolutionStrategy(np.asarray(x0, dtype=float).tolist(), sigma0, opts)
        self.kind, self.run_x0, self.run_sigma0, self.run_evals0 = kind, np.array(x0, dtype=float), sigma0, self.evaluations
        self.run_best = math.inf
        # constraints: pycma's augmented Lagrangian turns (psi, g) into the fitness it is told;
        # psi of the population is evaluated in one batch first, the AL looks it up per member
        self._psi_of: dict[bytes, float] = {}
        self.al = (self._cma.ConstrainedFitnessAL(lambda x: self._psi_of[np.asarray(x, dtype=float).tobytes()],
                                                  problem.constraints.pycma_g, archives=False, logging=0)
                   if len(problem.constraints) else None)

    @property
    def generations(self) -> int:
        """Generations told so far, over all restarts (one fitness list each)."""
        return len(self.fitness)

    def ask(self) -> np.ndarray:
        X = np.array(self.es.ask())
        self.asked.update(np.ascontiguousarray(X, dtype=float).tobytes())
        return X

    def _tell(self, X: np.ndarray, psi) -> None:
        f = [float(v) for v in psi]
        self.es.tell(list(X), f)
        self.fitness.append(f)
        self.evaluations += len(f)
        if self.al is None:
            self.run_best = min(self.run_best, min(f))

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
            self.run_best = min([self.run_best, *(float(psi[i]) for i in candidates)])
        for i in candidates:
            if psi[i] < self.best:
                self.best, self.xbest = float(psi[i]), np.array(X[i])
        entry = {"iteration": self.generations, "n_simulations": self.problem.n_simulations, "psi_best": finite(self.best),
                 "elapsed_s": round(time.perf_counter() - self.t0, 3)}
        self.history.append(entry)
        self.problem.notify(self.opt.name, entry)
        restart = f" run {self.irun} ({self.kind}, popsize {self.es.popsize})" if self.opt.restarts else ""
        log.info(
            "[%s cmaes]%s gen %3d  sims %4d  best psi %.10g  sigma %.2e  (%.1f s)", self.problem.name, restart,
            self.generations, self.problem.n_simulations, self.best, self.es.sigma, time.perf_counter() - self.t0,
        )

    def start_value(self, psi0: float) -> None:
        """Record psi of the start (evaluated by the driver); the run's clock starts here."""
        self.psi0 = float(psi0)
        if psi0 < self.best and self.problem.constraints.violation(self.x0) <= VIOLATION_TOL:
            self.best = float(psi0)
        entry = {"iteration": 0, "n_simulations": self.problem.n_simulations, "psi_best": finite(self.best),
                 "elapsed_s": 0.0}
        self.history.append(entry)
        self.problem.notify(self.opt.name, entry)

    def state_dict(self) -> dict:
        """Everything needed to continue this run bit for bit, as plain data (JSON-able): the
        fitness values told to pycma per generation (the strategy is rebuilt from the seed by
        replaying them, restarts included, so no pickled object is ever loaded) and a digest of
        what it asked."""
        return {"seed": self.opt.seed, "fitness": [list(f) for f in self.fitness],
                "asked_sha256": self.asked.hexdigest(), "psi0": self.psi0, "history": list(self.history),
                "best": self.best, "xbest": self.xbest.tolist(), "counters": self.problem.counters(),
                "elapsed": time.perf_counter() - self.t0}

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` (on a run just begun with the same optimizer settings
        and problem): replays the told fitness values through ask / tell without simulating."""
        if self.generations != 0:
            raise ValueError("load_state_dict needs a run that has not started (begin() a new one)")
        if self.al is not None:
            raise ValueError("a constrained CMA-ES run cannot be resumed (the augmented Lagrangian's coefficients "
                             "are not part of the checkpoint); start the run afresh")
        if state.get("seed") != self.opt.seed:
            raise ValueError(f"CMA-ES checkpoint of seed {state.get('seed')} given to a run of seed {self.opt.seed}")
        for f in state["fitness"]:
            self.stop()  # as the driver does before every ask (it restarts where a run ended)
            self._tell(self.ask(), f)
        if self.asked.hexdigest() != state["asked_sha256"]:
            raise ValueError("the CMA-ES checkpoint does not replay to the populations it was taken from "
                             "(other optimizer settings, start or pycma version); start the run afresh")
        self.psi0, self.history = state["psi0"], list(state["history"])
        self.best, self.xbest = state["best"], np.asarray(state["xbest"], dtype=float)
        self.problem.load_counters(state["counters"])
        self.t0 = time.perf_counter() - state["elapsed"]

    def _finish_strategy(self, stop: dict) -> None:
        """Record the strategy that just stopped (pycma's fmin bookkeeping after a run)."""
        evals = self.evaluations - self.run_evals0
        if self.opt.bipop:
            (self.small_evals if self.kind in ("first", "small") else self.large_evals).append(evals)
        self.runs.append({
            "run": self.irun, "kind": self.kind, "popsize": int(self.es.popsize), "sigma0": self.run_sigma0,
            "x0": self.run_x0.tolist(), "generations": self.es.countiter, "evaluations": evals,
            "psi_best": finite(self.run_best), "stop_reason": ", ".join(f"{k}={v}" for k, v in stop.items()),
        })
        self.irun += 1

    def _restart(self) -> bool:
        """Start the next restart where pycma's fmin would (``False``: the restarts are spent, or
        the budget would not hold one generation of it)."""
        opt = self.opt
        if self.irun - self.runs_with_small > opt.restarts:
            return False
        sigma, maxiter = opt.sigma0, self.maxiter0
        if opt.bipop and sum(self.small_evals) < max(1, sum(self.large_evals)):
            self.runs_with_small += 1
            kind = "small"
            sigma = opt.sigma0 * 0.01 ** self.random.uniform()
            multiplier = opt.incpopsize ** (self.irun - self.runs_with_small)
            popsize = int(self.popsize0 * multiplier ** (self.random.uniform() ** 2))
            maxiter = min(self.maxiter0, 0.5 * sum(self.large_evals) / popsize)
        else:
            kind = "large" if opt.bipop else "ipop"
            popsize = int(self.popsize0 * opt.incpopsize ** (self.irun - self.runs_with_small))
        popsize = max(2, popsize)
        ms = opt.max_simulations
        if ms is not None and self.evaluations + popsize > ms:
            return False
        x0 = self.random.uniform(0.0, 1.0, self.problem.dim) if opt.restart_from == "random" else self.x0
        self._start_strategy(x0, sigma, popsize, maxiter, kind)
        log.info("[%s cmaes] restart %d (%s): popsize %d, sigma0 %.3g, at most %.4g generations, from %s",
                 self.problem.name, self.irun, kind, popsize, sigma, maxiter, np.array2string(x0, precision=3))
        return True

    def stop(self) -> dict:
        """pycma's stop conditions of the running strategy, after restarting it where it stopped
        and restarts remain (so ``{}`` while the run goes on); ``max_simulations`` where the next
        generation would exceed the budget."""
        st = dict(self.es.stop())
        if st and not self.done:
            self._finish_strategy(st)
            if self._restart():
                st = dict(self.es.stop())
            else:
                self.done = True
        ms = self.opt.max_simulations
        if ms is not None and self.evaluations + self.es.popsize > ms:
            st["max_simulations"] = ms
        return st

    def result(self) -> OptimizationResult:
        st = self.stop()
        stop = ", ".join(f"{k}={v}" for k, v in st.items()) or "not stopped"
        if not self.done:  # stopped by the budget (or not at all): the running strategy's record
            self._finish_strategy(st)
            self.done = True
        if self.opt.restarts:
            kinds = [r["kind"] for r in self.runs]
            counts = ", ".join(f"{kinds.count(k)} {k}" for k in ("first", "ipop", "large", "small") if k in kinds)
            best_run = min(self.runs, key=lambda r: math.inf if r["psi_best"] is None else r["psi_best"])["run"]
            stop = (f"{len(self.runs)} CMA-ES runs ({'BIPOP' if self.opt.bipop else 'IPOP'}, restarts={self.opt.restarts}: "
                    f"{counts}; best from run {best_run}); the last stopped on {stop}")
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
            self.problem, self.xbest, self.best, self.psi0, self.t0, stop, self.history, seed=self.opt.seed,
            runs=self.runs if self.opt.restarts else [],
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



# -- scipy's stochastic global optimizers --------------------------------------------------------------

@final
@dataclass(frozen=True)
class GlobalSearch:
    """One of scipy's stochastic global optimizers on the unit box, as :func:`minimize_global` runs it.

    Attributes:
        seed: the optimizer's seed, as the record reports it.
        max_simulations: stop once this many designs were simulated (``None``: no limit); checked
            before each batch, so a batch may end beyond it.
        run: ``run(problem, f, x0, callback) -> str``: scipy's optimizer on ``f`` (batched psi
            of designs ``(m, h)``) from ``x0``, calling ``callback()`` after each of its
            iterations; returns scipy's stop message.
    """

    seed: int
    max_simulations: int | None
    run: Callable[[DesignProblem, Callable[[np.ndarray], np.ndarray], np.ndarray, Callable[..., None]], str]


def minimize_global(opt: AbstractOptimizer, search: GlobalSearch, problem: DesignProblem, x0=None,
                    resume: dict | None = None) -> OptimizationResult:
    """Run ``search`` for ``opt`` (whose name labels the history and the record).

    No checkpoint is taken and ``resume`` is refused: scipy offers no way to save and restore
    these optimizers' internal state, so an interrupted run restarts (a finished run of a study
    is kept, as for every optimizer). History: one entry per scipy callback (a DE generation,
    an annealing minimum).
    """
    bounds_only(opt, problem)
    if resume is not None:
        raise ValueError(f"{opt.name}: scipy cannot restore this optimizer's state; start the run afresh")
    x0 = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
    problem.reset_counters()
    t0 = time.perf_counter()
    psi0 = float(problem.evaluate(x0[None])[0])
    state = {"best": psi0, "x": x0.copy()}
    history = [{"iteration": 0, "n_simulations": problem.n_simulations, "psi_best": psi0, "elapsed_s": 0.0}]
    problem.notify(opt.name, history[0])

    def f(U):
        """psi of designs ``U`` ``(m, h)`` in one batched solve (best kept, budget checked)."""
        if search.max_simulations is not None and problem.n_simulations >= search.max_simulations:
            raise BudgetSpent()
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
        problem.notify(opt.name, entry)
        log.info("[%s %s] iter %3d  sims %4d  best psi %.10g  (%.1f s)", problem.name, opt.name,
                 entry["iteration"], problem.n_simulations, state["best"], elapsed)

    try:
        stop = search.run(problem, f, x0, callback)
    except BudgetSpent:
        stop = f"max_simulations={search.max_simulations}"
    if history[-1]["n_simulations"] != problem.n_simulations:  # the work after the last callback
        callback()
    return opt._record(problem, state["x"], state["best"], psi0, t0, stop, history, seed=search.seed)


@final
class DifferentialEvolution(AbstractOptimizer):
    """``scipy.optimize.differential_evolution`` with ``vectorized=True``: each generation's
    population is one batched simulation. Checkpoint and resume: see :func:`minimize_global`.

    Args:
        maxiter: generations. popsize: population multiplier (scipy: popsize x dimensions
            designs; refused before scipy allocates it where a generation does not fit in the
            available memory). tol: scipy's relative convergence tolerance. polish: finish with scipy's
            L-BFGS-B on finite differences (off by default: use optimizer=lbfgsb for exact
            gradients). seed, max_simulations: as for CMA-ES.
    """

    name = "de"

    def __init__(self, maxiter: int = 100, popsize: int = 15, tol: float = 1e-8, polish: bool = False, seed: int = 1,
                 max_simulations: int | None = None) -> None:
        self.maxiter = positive_int(self.name, "maxiter", maxiter)
        self.seed = positive_int(self.name, "seed", seed)
        self.max_simulations = None if max_simulations is None else positive_int(self.name, "max_simulations", max_simulations)
        self.popsize = positive_int("de", "popsize", popsize)
        self.tol, self.polish = float(tol), bool(polish)

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        members = self.popsize * problem.dim
        # scipy holds the population, its trials and their energies: a few (members, h) float64 arrays
        check_generation_memory("de.popsize", self.popsize, members, problem, 4 * 8 * members * (problem.dim + 1))
        return minimize_global(self, GlobalSearch(self.seed, self.max_simulations, self._search), problem, x0, resume)

    def _search(self, problem, f, x0, callback) -> str:
        res = differential_evolution(
            lambda U: f(np.asarray(U).T), problem.space.unit_bounds(), maxiter=self.maxiter, popsize=self.popsize,
            tol=self.tol, polish=self.polish, seed=self.seed, x0=x0, vectorized=True, updating="deferred",
            callback=callback,
        )
        return str(res.message)


@final
class DualAnnealing(AbstractOptimizer):
    """``scipy.optimize.dual_annealing``: generalized simulated annealing (the paper's ASA
    family) with a local search after each annealing step (scipy's L-BFGS-B on finite
    differences; ``no_local_search=True`` gives plain annealing). One design per simulation.
    Checkpoint and resume: see :func:`minimize_global`.

    Args:
        maxiter: annealing iterations. no_local_search: see above. seed, max_simulations: as
            for CMA-ES.
    """

    name = "dual_annealing"

    def __init__(self, maxiter: int = 200, no_local_search: bool = False, seed: int = 1,
                 max_simulations: int | None = 2000) -> None:
        self.maxiter = positive_int(self.name, "maxiter", maxiter)
        self.seed = positive_int(self.name, "seed", seed)
        self.max_simulations = None if max_simulations is None else positive_int(self.name, "max_simulations", max_simulations)
        self.no_local_search = bool(no_local_search)

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        return minimize_global(self, GlobalSearch(self.seed, self.max_simulations, self._search), problem, x0, resume)

    def _search(self, problem, f, x0, callback) -> str:
        res = dual_annealing(
            lambda u: float(f(u)[0]), problem.space.unit_bounds(), maxiter=self.maxiter, seed=self.seed, x0=x0,
            no_local_search=self.no_local_search, callback=lambda x, e, context: callback(),
        )
        return str(res.message[0] if isinstance(res.message, list) else res.message)
