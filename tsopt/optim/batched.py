"""Local optimizers from many starts whose evaluations are batched solves, and the searches built on
them: :func:`polish_batched` (the loop), :class:`Screen` (a space-filling screen of the box, then
the best distinct points polished). :class:`tsopt.optim.scipy_family.MultiStartLBFGSB` runs the
same loop from a Latin hypercube or Sobol set of starts.

Why threads and not one vectorized optimizer: scipy's L-BFGS-B and SLSQP are sequential loops that
ask for one point at a time; no well-kept library offers a batched L-BFGS-B with bounds that runs
the same iterations (scipy's is the reference the project's records compare against). Each start's
scipy loop runs in its own thread and waits for its answer; the coordinating thread gathers every
live start's question into one batched solve with sensitivities.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import final

import numpy as np
from scipy.optimize import OptimizeResult, minimize

from tsopt.optim.base import AbstractOptimizer, BudgetSpent, bounds_only, finite, positive_int
from tsopt.optim.problem import DesignProblem

log = logging.getLogger("tsopt")

#: the local methods a batched multi-start runs (scipy's names)
LOCAL_METHODS = ("L-BFGS-B", "SLSQP")


def lbfgsb_options(ftol: float, gtol: float, maxfun: int) -> dict:
    """L-BFGS-B's options but ``maxiter``: one definition, so that each start of a batched
    multi-start is the L-BFGS-B :class:`tsopt.optim.scipy_family.LBFGSB` runs."""
    return {"ftol": ftol, "gtol": gtol, "maxfun": maxfun}


def check_local(owner: str, method: str, cluster_radius: float) -> tuple[str, float]:
    """``(method, cluster_radius)`` of a search built on :func:`polish_batched`, checked; errors
    name ``owner.key`` as a config spells it."""
    if method not in LOCAL_METHODS:
        raise ValueError(f"{owner}.method='{method}' is unknown; allowed: {list(LOCAL_METHODS)}")
    if not 0 <= float(cluster_radius) < 1:
        raise ValueError(f"{owner}.cluster_radius={cluster_radius} must be in [0, 1) (scaled units)")
    return method, float(cluster_radius)


def _append_entry(problem: DesignProblem, name: str, history: list[dict], best: float, t0: float) -> dict:
    """One history entry (iterations counted from 1), appended and handed to the problem's callbacks."""
    entry = {"iteration": len(history) + 1, "n_simulations": problem.n_simulations, "psi_best": finite(best),
             "elapsed_s": round(time.perf_counter() - t0, 3)}
    history.append(entry)
    problem.notify(name, entry)
    return entry


class _Dropped(Exception):  # noqa: N818 -- a control-flow signal, not an error
    """Raised inside a start's objective to end its scipy loop: the start is in a found basin."""


class _Stopped(Exception):  # noqa: N818
    """Raised inside a start's objective when the coordinating thread failed: the start ends."""


class _OutOfBudget(Exception):  # noqa: N818
    """Raised inside a start's objective: the run's ``max_simulations`` cannot hold its question."""


@final
@dataclass
class PolishOutcome:
    """What :func:`polish_batched` found: the best design, each start's record, the distinct minima."""

    x: np.ndarray
    psi: float
    start: int
    psi0: float | None
    rounds: int
    history: list[dict]
    starts: list[dict]
    minima: list[dict] = field(default_factory=list)

    def summary(self) -> str:
        counts: dict[str, int] = {}
        for s in self.starts:
            counts[s["status"]] = counts.get(s["status"], 0) + 1
        told = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        return (f"{len(self.starts)} starts in {self.rounds} batched rounds ({told}); {len(self.minima)} distinct "
                f"minima; best from start {self.start}")


def _scipy_options(method: str, maxiter: int, ftol: float, gtol: float, maxfun: int) -> dict:
    if method == "L-BFGS-B":
        return {"maxiter": maxiter, **lbfgsb_options(ftol, gtol, maxfun)}
    return {"maxiter": maxiter, "ftol": ftol}


def distinct_minima(points: np.ndarray, psi: np.ndarray, radius: float, limit: int | None = None) -> list[int]:
    """Indices of ``points`` (sorted by ``psi``) kept greedily more than ``radius`` apart: the lowest
    first, then each next lowest that is farther than ``radius`` from every kept one (at most ``limit``)."""
    points = np.asarray(points, dtype=float)
    kept: list[int] = []
    for i in np.argsort(psi, kind="stable"):
        if not kept or np.min(np.linalg.norm(points[kept] - points[i], axis=1)) > radius:
            kept.append(int(i))
            if limit is not None and len(kept) >= limit:
                break
    return kept


def polish_batched(
    problem: DesignProblem, X0: np.ndarray, *, name: str, method: str = "L-BFGS-B", maxiter: int = 100,
    ftol: float = 1e-9, gtol: float = 1e-6, maxfun: int = 150, cluster_radius: float = 0.0,
    max_simulations: int | None = None, history: list[dict] | None = None, t0: float | None = None,
    on_round: Callable[[dict], None] | None = None,
) -> PolishOutcome:
    """Run scipy's ``method`` from every row of ``X0`` (scaled designs), each round of evaluations one
    batched solve with sensitivities.

    Args:
        name: the optimizer's name (log lines and history).
        cluster_radius: a live start whose best point lies within this distance (scaled units) of the
            minimum of a start that stopped at a stationary point, with a psi no higher, is dropped
            after the round (``0``: none is). Distances are Euclidean in the unit box.
        max_simulations: solves of the whole polish (``None``: no limit); a round that would exceed
            it is not solved, and the starts that asked stop with status ``budget``.
        history: entries to extend (the screen's before the polish); t0: the run's clock.

    The problem's counters are not reset here (a caller that screened first keeps its count).
    """
    check_local(name, method, cluster_radius)
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    k, h = X0.shape
    t0 = time.perf_counter() if t0 is None else t0
    history = [] if history is None else history
    options = _scipy_options(method, maxiter, ftol, gtol, maxfun)
    bounds = problem.space.unit_bounds()

    # the coordinator waits on `cv` for every live start to ask or finish; each start waits on its
    # own event for its answer (one event per thread: a shared notify_all would wake every
    # waiting start on every answer, quadratic in the starts)
    cv = threading.Condition()
    asked: dict[int, np.ndarray] = {}
    finished: dict[int, object] = {}
    events = [threading.Event() for _ in range(k)]
    replies: list[object] = [None] * k
    asks = [0] * k  # value + gradient evaluations per start: maxfun is a hard budget, as for LBFGSB
    dropped: dict[int, str] = {}
    own_best = [(math.inf, X0[i].copy()) for i in range(k)]  # each start's lowest psi and its point
    first_psi: list[float | None] = [None] * k
    sims0 = problem.n_simulations

    def make_fun(i):
        def fun(u):
            if asks[i] >= maxfun:
                raise BudgetSpent()  # scipy checks maxfun only between iterations, and overshoots it
            asks[i] += 1
            with cv:
                asked[i] = np.array(u, dtype=float)
                cv.notify()
            events[i].wait()
            events[i].clear()
            reply = replies[i]
            if isinstance(reply, Exception):
                raise reply
            return reply
        return fun

    def work(i):
        try:
            out = minimize(make_fun(i), X0[i], jac=True, method=method, bounds=bounds, options=options)
            out.status_name = "converged" if out.success else "stopped"
            out.stationary = bool(out.success) and _stationary(method, str(out.message))
        except BudgetSpent:
            out = OptimizeResult(success=False, message=f"budget reached (maxfun={maxfun})", status_name="maxfun")
        except _Dropped as err:
            out = OptimizeResult(success=False, message=str(err), status_name="dropped")
        except _OutOfBudget as err:
            out = OptimizeResult(success=False, message=str(err), status_name="budget")
        except BaseException as err:  # handed to the coordinator, which re-raises it
            out = err
        with cv:
            finished[i] = out
            cv.notify()

    threads = [threading.Thread(target=work, args=(i,), daemon=True, name=f"{name}-{i}") for i in range(k)]
    for th in threads:
        th.start()
    best = {"psi": math.inf, "x": X0[0].copy(), "start": 0}
    rounds = 0
    try:
        while True:
            with cv:
                cv.wait_for(lambda: len(asked) + len(finished) == k)
                if len(finished) == k:
                    break
                batch = dict(asked)
                asked.clear()
            ids = sorted(batch)
            if max_simulations is not None and problem.n_simulations - sims0 + len(ids) > max_simulations:
                for i in ids:
                    replies[i] = _OutOfBudget(f"budget reached (max_simulations={max_simulations})")
                    events[i].set()
                continue
            U = np.stack([batch[i] for i in ids])
            ev = problem.evaluate_with_grad(U)
            for j, i in enumerate(ids):
                if ev.failed[j]:
                    replies[i] = (problem.failure_penalty, np.zeros(h))
                    continue
                psi = float(ev.psi[j])
                replies[i] = (psi, np.asarray(ev.grad[j], dtype=float))
                if first_psi[i] is None:
                    first_psi[i] = psi
                if psi < own_best[i][0]:
                    own_best[i] = (psi, U[j].copy())
                if psi < best["psi"]:
                    best.update(psi=psi, x=U[j].copy(), start=i)
            if cluster_radius > 0:
                _drop_clustered(ids, own_best, finished, cluster_radius, replies, dropped)
            rounds += 1
            entry = _append_entry(problem, name, history, best["psi"], t0)
            if on_round is not None:
                on_round(entry)
            log.info("[%s %s] round %3d  %d of %d starts asked (%d dropped)  sims %4d  best psi %.10g (start %d)  (%.1f s)",
                     problem.name, name, rounds, len(ids), k, len(dropped), problem.n_simulations, best["psi"],
                     best["start"], time.perf_counter() - t0)
            for i in ids:
                events[i].set()
    except BaseException:
        # the solve or a callback raised (an error, KeyboardInterrupt): release every waiting start
        # so that no thread is left blocked on its event, then re-raise
        for i in range(k):
            replies[i] = _Stopped("the coordinating thread stopped")
            events[i].set()
        for th in threads:
            th.join()
        raise
    for th in threads:
        th.join()
    errors = [v for v in finished.values() if isinstance(v, BaseException)]
    if errors:
        raise errors[0]
    starts = []
    for i in range(k):
        out = finished[i]
        psi_i, x_i = own_best[i]
        starts.append({"start": i, "x0": X0[i].tolist(), "psi_start": finite(first_psi[i]) if first_psi[i] is not None else None,
                       "psi_best": finite(psi_i), "x_best": x_i.tolist(), "evaluations": asks[i],
                       "status": out.status_name, "stationary": bool(getattr(out, "stationary", False)),
                       "message": str(out.message)})
    conv = [s for s in starts if s["status"] == "converged"]
    minima = []
    if conv:
        P = np.array([s["x_best"] for s in conv])
        F = np.array([s["psi_best"] if s["psi_best"] is not None else math.inf for s in conv])
        radius = cluster_radius if cluster_radius > 0 else 1e-3
        for j in distinct_minima(P, F, radius):
            near = [s["start"] for s, x in zip(conv, P) if np.linalg.norm(x - P[j]) <= radius]
            minima.append({"x": P[j].tolist(), "psi": float(F[j]), "start": conv[j]["start"], "starts": len(near)})
    return PolishOutcome(best["x"], best["psi"], best["start"], first_psi[0], rounds, history, starts, minima)


def _stationary(method: str, message: str) -> bool:
    """Whether a converged start stopped at a stationary point, so that its basin counts as found.
    L-BFGS-B also converges when psi fell by less than ``ftol`` relative in an iteration ("RELATIVE
    REDUCTION OF F"), which on a flat valley happens short of the minimum: on the pendulum's
    structural concept such a stop at psi 0.84-0.88 (the minimum is 0.8386) made the other 63 of
    64 starts drop out as they reached it (experiments/optimizers/README.md). Only its projected
    gradient test marks a found basin; SLSQP's success is its KKT test."""
    return method != "L-BFGS-B" or "PROJECTED GRADIENT" in message


def _drop_clustered(ids, own_best, finished, radius, replies, dropped) -> None:
    """Replace the answers of the asking starts that lie in a found basin by :class:`_Dropped`: a
    start is dropped where its best point is within ``radius`` of the minimum of a start that
    stopped at a stationary point (:func:`_stationary`) with a psi no higher than its own.

    Only a found minimum drops a start, never another live start: with live starts as anchors
    too (the lowest of a cluster kept, the others dropped), 63 of 64 starts funnelled into one
    per basin, and where that one stopped short the basin was lost: the pendulum's structural
    concept succeeded 16/20 (20/20 with found minima only) and its global concept 16/20."""
    found = [j for j, out in finished.items() if getattr(out, "stationary", False)]
    if not found:
        return
    P = np.array([own_best[j][1] for j in found])
    F = np.array([own_best[j][0] for j in found])
    for i in ids:
        psi_i, x_i = own_best[i]
        hit = np.flatnonzero((np.linalg.norm(P - x_i, axis=1) < radius) & (F <= psi_i))
        if len(hit):
            j = int(hit[np.argmin(F[hit])])
            why = f"dropped: within {radius:g} of start {found[j]}'s minimum (psi {F[j]:.6g} <= {psi_i:.6g})"
            dropped[i] = why
            replies[i] = _Dropped(why)


def sobol_points(dim: int, n: int, seed: int) -> np.ndarray:
    """``n`` points of a scrambled Sobol sequence in the unit cube (``scipy.stats.qmc``, seeded);
    ``n`` need not be a power of two (the first ``n`` of the next power are taken)."""
    from scipy.stats import qmc  # scipy.stats costs ~0.4 s to import: only a run that samples pays it

    m = max(0, math.ceil(math.log2(max(n, 1))))
    return qmc.Sobol(d=dim, scramble=True, seed=seed).random_base2(m)[:n]


@final
class Screen(AbstractOptimizer):
    """Screen the box, then polish the best distinct points (``optimizer=screen``).

    1. **Screen**: the start and ``n_screen`` points of a scrambled Sobol sequence (seeded) are
       simulated in batches of ``batch`` (one solve each, no sensitivities).
    2. **Pick**: the lowest screened points, taken greedily so that every pick is at least
       ``min_distance`` (scaled units) from the picks before it, ``n_polish`` of them.
    3. **Polish**: L-BFGS-B (or SLSQP) from every pick, each round of the picks' evaluations one
       batched solve with sensitivities (:func:`polish_batched`), picks that run into a basin another
       pick found dropped (``cluster_radius``).

    The budget is in solves: ``max_simulations`` covers the screen and the polish together and
    must hold the screen and one round of the polish. History: one entry per screened batch, then
    one per polish round. The record's ``runs`` lists every polished pick (its screened psi, its
    result, its status) and ``stop_reason`` the distinct minima found.

    Args:
        n_screen: screened points (besides the start). batch: designs per screening solve.
        n_polish: picks polished. min_distance: the picks' least pairwise distance.
        method: ``L-BFGS-B`` or ``SLSQP``. maxiter, maxfun, ftol, gtol: per pick, as :class:`LBFGSB`.
        cluster_radius: see :func:`polish_batched` (``0``: no pick is dropped).
        seed: the Sobol scrambling's seed. max_simulations: see above (``None``: no limit).
    """

    name = "screen"
    uses_gradients = True

    def __init__(self, n_screen: int = 4096, n_polish: int = 16, min_distance: float = 0.1, batch: int = 1024,
                 method: str = "L-BFGS-B", maxiter: int = 100, maxfun: int = 150, ftol: float = 1e-9,
                 gtol: float = 1e-6, cluster_radius: float = 0.02, seed: int = 1,
                 max_simulations: int | None = None) -> None:
        self.n_screen = positive_int("screen", "n_screen", n_screen)
        self.n_polish = positive_int("screen", "n_polish", n_polish)
        self.batch = positive_int("screen", "batch", batch)
        if not 0 <= float(min_distance) < math.sqrt(3):
            raise ValueError(f"screen.min_distance={min_distance} must be in [0, sqrt(3)) (scaled units)")
        self.min_distance = float(min_distance)
        self.method, self.cluster_radius = check_local("screen", method, cluster_radius)
        self.maxiter = positive_int("screen", "maxiter", maxiter)
        self.maxfun = positive_int("screen", "maxfun", maxfun)
        self.ftol, self.gtol = float(ftol), float(gtol)
        self.seed = positive_int("screen", "seed", seed)
        self.max_simulations = None if max_simulations is None else positive_int("screen", "max_simulations", max_simulations)
        if self.max_simulations is not None and self.max_simulations < 1 + self.n_screen + self.n_polish:
            raise ValueError(
                f"screen.max_simulations={max_simulations} cannot hold the screen and one polish round: it needs at "
                f"least 1 + n_screen + n_polish = {1 + self.n_screen + self.n_polish} solves (lower screen.n_screen "
                "or screen.n_polish, or raise the budget)")

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        bounds_only(self, problem)
        if resume is not None:
            raise ValueError("screen: scipy cannot restore its local optimizers' states; start the run afresh")
        first = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        U = np.vstack([first[None], sobol_points(problem.dim, self.n_screen, self.seed)])
        problem.reset_counters()
        t0 = time.perf_counter()
        history: list[dict] = []
        psi = np.empty(len(U))
        best = math.inf
        for lo in range(0, len(U), self.batch):
            psi[lo:lo + self.batch] = problem.evaluate(U[lo:lo + self.batch])
            best = min(best, float(np.min(psi[lo:lo + self.batch])))
            _append_entry(problem, self.name, history, best, t0)
            log.info("[%s screen] screened %d of %d  best psi %.10g  (%.1f s)", problem.name, min(lo + self.batch, len(U)),
                     len(U), best, time.perf_counter() - t0)
        psi0 = float(psi[0])
        ranked = np.where(np.isfinite(psi), psi, math.inf)
        order = distinct_minima(U, ranked, self.min_distance, limit=self.n_polish)
        picks = U[order]
        budget = None if self.max_simulations is None else self.max_simulations - problem.n_simulations
        out = polish_batched(problem, picks, name=self.name, method=self.method, maxiter=self.maxiter, ftol=self.ftol,
                             gtol=self.gtol, maxfun=self.maxfun, cluster_radius=self.cluster_radius,
                             max_simulations=budget, history=history, t0=t0)
        x, fx = out.x, out.psi
        i_screen = int(np.argmin(ranked))
        if psi[i_screen] < fx:  # a screened point below every polished one (a polish that failed)
            x, fx = U[i_screen], float(psi[i_screen])
        for s, j in zip(out.starts, order):
            s["screen_index"], s["psi_screen"] = int(j), finite(float(psi[j]))
        found = "; ".join(f"psi {m['psi']:.6g} at {np.array2string(np.asarray(m['x']), precision=3)}" for m in out.minima[:5])
        stop = (f"screened {len(U)} designs, polished {len(picks)} picks at least {self.min_distance:g} apart: "
                f"{out.summary()}" + (f"; lowest minima: {found}" if found else ""))
        return self._record(problem, x, fx, psi0, t0, stop, history, seed=self.seed, runs=out.starts)
