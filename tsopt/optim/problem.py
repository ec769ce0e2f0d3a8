"""The design problem every optimizer sees: one object, one scaled coordinate system."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence

import numpy as np
import torch

from tsopt.criteria import AbstractCriterion
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate import SolvePath, Solver, simulate
from tsopt.integrate.simulation import solve_memory
from tsopt.optim.constraints import ConstraintSet, as_constraints
from tsopt.optim.gradients import Evaluation, check_sensitivity, full_params, value_and_grad
from tsopt.optim.hessian import hessian_vector_product
from tsopt.params import DesignSpace

log = logging.getLogger("tsopt")

#: Value a failed design gets: finite so that CMA-ES never sees NaN, far above any real psi so
#: it ranks last, and L-BFGS-B's line search backs off from it.
DEFAULT_FAILURE_PENALTY = 1e10


class EvaluationLog:
    """The evaluations of a deterministic optimizer's run, in order, each with the problem's
    counters after it: what the run's checkpoint holds. A resumed run starts again from its start
    and is served the recorded results (with the counters, so that budgets act as they did) until
    it asks for more than the log holds; from there it evaluates. An interrupted run so ends bit for
    bit where the uninterrupted one ends (scipy's optimizers keep no state but what they computed
    from these values)."""

    def __init__(self, recorded: Sequence[dict] = ()) -> None:
        self.entries: list[dict] = [dict(e) for e in recorded]
        self.recorded = len(self.entries)  # served before anything is evaluated
        self.position = 0

    def replayed(self, call: str, args: list) -> dict | None:
        """The recorded entry of this evaluation, or None where the recorded ones are used up."""
        if self.position >= self.recorded:
            return None
        e = self.entries[self.position]
        if e["call"] != call or e["args"] != args:
            raise ValueError(
                f"resume: evaluation {self.position + 1} of the {self.recorded} the checkpoint recorded asks for "
                f"{call} at another design than it recorded; the run cannot be replayed (another scipy or numpy "
                "version?): start it afresh, without resume")
        self.position += 1
        return e

    def add(self, call: str, args: list, out, counters: dict) -> None:
        self.entries.append({"call": call, "args": args, "out": out, "counters": counters})


class DesignProblem:
    """System + criterion + design space + solver + sensitivity method.

    Optimizers call :meth:`evaluate` (a batch of scaled designs, values only) and
    :meth:`value_and_grad` (one design, value and gradient). Both count simulations; failed
    designs get ``failure_penalty`` and are counted in ``n_failed``.

    Args:
        system, criterion: the model and psi.
        space: the free parameters (the concept).
        solver: integrator settings for the optimization.
        sensitivity: one of :data:`tsopt.optim.gradients.METHODS`.
        fd_step: step in scaled coordinates for ``sensitivity="fd"``.
        failure_penalty: psi reported for failed designs.
        name: a label for logs and results (e.g. the concept).
        constraints: ``h(p) >= 0`` / ``g(p) = 0`` on the design parameters
            (:class:`tsopt.optim.constraints.Constraint` s or their config mappings); see
            :mod:`tsopt.optim.constraints` for which optimizers take them.
    """

    def __init__(
        self,
        system: AbstractSystem,
        criterion: AbstractCriterion,
        space: DesignSpace,
        solver: Solver | None = None,
        sensitivity: str = "forward",
        fd_step: float = 1e-6,
        failure_penalty: float = DEFAULT_FAILURE_PENALTY,
        name: str = "",
        constraints: Sequence = (),
    ) -> None:
        self.system, self.criterion, self.space = system, criterion, space
        #: what gradient evaluations differentiate: the criterion, or the smooth surrogate of a
        #: non-differentiable one (values of :meth:`evaluate` are always the true criterion)
        self.gradient_criterion = criterion.surrogate()  # itself, unless it is not differentiable
        self.solver = solver or Solver()
        check_sensitivity(sensitivity, self.solver)
        self.sensitivity = sensitivity
        self.fd_step = fd_step
        self.failure_penalty = float(failure_penalty)
        self.name = name
        self.constraints = ConstraintSet(space, as_constraints(constraints))
        #: ``fn(concept, optimizer, entry)`` called with every history entry (history.csv, trackers).
        self.callbacks: list = []
        #: where value_and_grad and hessp record (and a resumed run replays) its evaluations:
        #: set by the optimizers that resume by replay (:func:`tsopt.optim.scipy_family.minimize_scipy`)
        self.log: EvaluationLog | None = None
        self.reset_counters()

    def notify(self, optimizer: str, entry: dict) -> None:
        for cb in self.callbacks:
            cb(self.name, optimizer, entry)

    def counters(self) -> dict:
        return {"n_simulations": self.n_simulations, "n_gradients": self.n_gradients, "n_failed": self.n_failed,
                "failure_reasons": dict(self.failure_reasons), "n_hessp": self.n_hessp, "paths": self.paths()}

    def load_counters(self, c: dict) -> None:
        self.n_simulations, self.n_gradients, self.n_failed = c["n_simulations"], c["n_gradients"], c["n_failed"]
        self.failure_reasons = dict(c["failure_reasons"])
        self.n_hessp = int(c.get("n_hessp", 0))
        self._paths = {}
        for entry in c.get("paths", []):
            entry = dict(entry)
            solves = int(entry.pop("solves"))
            self._paths[tuple(sorted(entry.items()))] = solves

    def reset_counters(self) -> None:
        self.n_simulations = 0
        self.n_gradients = 0
        self.n_failed = 0
        self.failure_reasons: dict[str, int] = {}
        self.n_hessp = 0  # Hessian-vector products (hessp)
        self._paths: dict[tuple, int] = {}  # what the solves ran: {path items: solves}

    def paths(self) -> list[dict]:
        """What this problem's solves ran (:class:`tsopt.integrate.SolvePath`: backend, kernel,
        tangents, method, gradient, tolerances), each with its number of solves, in order of first use."""
        return [{**dict(key), "solves": n} for key, n in self._paths.items()]

    @property
    def dim(self) -> int:
        return self.space.dim

    def batch_memory(self, batch: int) -> int:
        """Bytes one :meth:`evaluate` of ``batch`` designs holds at its peak (the estimate of
        :func:`tsopt.integrate.simulation.solve_memory`): what a population optimizer checks
        against the available memory before it allocates a population."""
        return solve_memory(self.system, self.criterion, batch)

    def _account(self, failed: np.ndarray, reasons: Sequence[str], n_sim: int, path: SolvePath | None = None) -> None:
        if path is not None:
            key = tuple(sorted(path.to_dict().items()))
            self._paths[key] = self._paths.get(key, 0) + 1
        self.n_simulations += n_sim
        self.n_failed += int(np.sum(failed))
        for r, f in zip(reasons, failed):
            if f:
                self.failure_reasons[r] = self.failure_reasons.get(r, 0) + 1

    def evaluate(self, U) -> np.ndarray:
        """psi of a batch of scaled designs ``(B, h)`` in one solve; failed ones penalized."""
        return evaluate_many([self], [U])[0]

    def value_and_grad(self, u) -> tuple[float, np.ndarray]:
        """psi and d psi / d u of one scaled design ``(h,)`` (of the surrogate, for a
        non-differentiable criterion: :attr:`gradient_criterion`)."""
        u = np.asarray(u, dtype=float)
        if self.log is not None and (e := self.log.replayed("value_and_grad", u.tolist())) is not None:
            self.load_counters(e["counters"])
            return float(e["out"][0]), np.asarray(e["out"][1], dtype=float)
        ev = value_and_grad(
            self.system, self.gradient_criterion, self.space, u, self.solver, self.sensitivity, self.fd_step,
        )
        self._account(ev.solved_failed, ev.solved_reasons, ev.n_simulations, ev.path)
        self.n_gradients += 1
        psi, g = (self.failure_penalty, np.zeros(self.dim)) if ev.failed[0] else (float(ev.psi[0]), ev.grad[0])
        if self.log is not None:
            self.log.add("value_and_grad", u.tolist(), [psi, np.asarray(g, dtype=float).tolist()], self.counters())
        return psi, g

    def evaluate_with_grad(self, U) -> Evaluation:
        """Values and gradients of a batch of designs (e.g. multi-start) in one solve."""
        ev = value_and_grad(self.system, self.gradient_criterion, self.space, U, self.solver, self.sensitivity, self.fd_step)
        self._account(ev.solved_failed, ev.solved_reasons, ev.n_simulations, ev.path)
        self.n_gradients += len(ev.psi)
        return ev

    def hessp(self, u, V, method: str = "auto") -> np.ndarray:
        """Hessian-vector products ``H(u) v`` ``(k, h)`` of :attr:`gradient_criterion` at one scaled
        design ``u`` ``(h,)`` for directions ``V`` ``(k, h)`` (or ``(h,)``: returns ``(h,)``), all
        ``k`` in one batched solve (:func:`tsopt.optim.hessian.hessian_vector_product`, ``method`` one
        of :data:`tsopt.optim.hessian.METHODS`). Counts its batch members in ``n_simulations`` and the
        products in ``n_hessp``; a failed solve gives zeros (no curvature) and is counted."""
        V = np.asarray(V, dtype=float)
        args = [np.asarray(u, dtype=float).tolist(), V.tolist(), method]
        if self.log is not None and (e := self.log.replayed("hessp", args)) is not None:
            self.load_counters(e["counters"])
            return np.asarray(e["out"], dtype=float)
        hv = hessian_vector_product(self.system, self.gradient_criterion, self.space, np.asarray(u, dtype=float),
                                    np.atleast_2d(V), self.solver, method)
        self._account(hv.failed, hv.reasons, hv.n_simulations, hv.path)
        self.n_hessp += len(hv.hv)
        out = np.where(hv.failed[:, None], 0.0, hv.hv)
        out = out[0] if V.ndim == 1 else out
        if self.log is not None:
            self.log.add("hessp", args, out.tolist(), self.counters())
        return out

    def params(self, u) -> dict[str, float]:
        """All design parameters (physical, frozen at nominal) for one scaled design."""
        return self.space.physical(u)

    def psi_at(self, u, solver: Solver) -> float:
        """psi of one design with another solver (e.g. a tight re-evaluation); not counted."""
        tr = simulate(self.system, self.criterion, full_params(self.space, np.asarray(u)[None]), solver=solver)
        return float(tr.psi[0])


def merge_params(problems: Sequence[DesignProblem], Us: Sequence) -> tuple[dict[str, torch.Tensor], list[int]]:
    """One batch of overrides for designs of several problems (frozen values per member).

    ``Us[i]`` are scaled designs ``(B_i, h_i)`` of ``problems[i]``; returns ``{name: (sum B_i,)}``
    and the sizes ``B_i``.
    """
    Us = [np.atleast_2d(np.asarray(U, dtype=np.float64)) for U in Us]
    parts = [full_params(pr.space, U) for pr, U in zip(problems, Us)]
    sizes = [len(U) for U in Us]
    merged = {k: torch.cat([part[k].expand(n) for part, n in zip(parts, sizes)]) for k in parts[0]}
    return merged, sizes


def psi_at_many(problems: Sequence[DesignProblem], xs: Sequence, solver: Solver) -> list[float]:
    """psi of one scaled design per problem with another solver (e.g. a tight re-evaluation),
    all in one batched solve; not counted; NaN where a simulation failed
    (:func:`psi_and_reasons_at_many` says why). The problems must share system and criterion."""
    psi, _ = psi_and_reasons_at_many(problems, xs, solver)
    return [math.nan if v is None else v for v in psi]


def psi_and_reasons_at_many(problems: Sequence[DesignProblem], xs: Sequence,
                            solver: Solver) -> tuple[list[float | None], list[str]]:
    """As :func:`psi_at_many`: psi per design, ``None`` where its simulation failed, and the
    failure reason per design (``""`` where it succeeded)."""
    merged, _ = merge_params(problems, [np.asarray(x, dtype=np.float64)[None] for x in xs])
    tr = simulate(problems[0].system, problems[0].criterion, merged, solver=solver)
    failed = tr.failed.cpu().numpy()
    psi = [None if f or not math.isfinite(float(v)) else float(v) for v, f in zip(tr.psi, failed)]
    reasons = [(r or "the criterion is not finite") if v is None else "" for v, r in zip(psi, tr.reasons)]
    return psi, reasons


def evaluate_many(problems: Sequence[DesignProblem], Us: Sequence) -> list[np.ndarray]:
    """Evaluate batches of several problems that share system, criterion and solver in ONE solve.

    This is how the CMA-ES runs of the three concepts advance in lockstep: their populations
    are concatenated into one batch (frozen parameters at their nominal values per member).
    """
    first = problems[0]
    for pr in problems[1:]:
        if pr.system is not first.system or pr.criterion is not first.criterion or pr.solver != first.solver:
            raise ValueError("evaluate_many needs problems that share system, criterion and solver")
    merged, sizes = merge_params(problems, Us)
    t0 = time.perf_counter()
    tr = simulate(first.system, first.criterion, merged, solver=first.solver)
    log.debug("batched solve of %d designs in %.2f s (%d rhs calls)", sum(sizes), time.perf_counter() - t0, tr.nfev)
    psi = tr.psi.cpu().numpy()
    failed = tr.failed.cpu().numpy()
    out, i = [], 0
    for pr, n in zip(problems, sizes):
        f = failed[i : i + n]
        pr._account(f, tr.reasons[i : i + n], n, tr.path)
        out.append(np.where(f, pr.failure_penalty, psi[i : i + n]))
        i += n
    return out
