"""Multi-criteria optimization beyond one scalarization (section 2.1).

A multi-criterion (:class:`tsopt.criteria.AbstractMultiCriterion`: :class:`~tsopt.WeightedSum`,
:class:`~tsopt.MinMax`, :class:`~tsopt.GoalAttainment`) is one scalar criterion, so every
optimizer minimizes it as it is. This module adds what needs more than one scalar problem, on
the same :class:`~tsopt.DesignProblem` and scaled coordinates:

- :func:`criteria_at`: the vector ``psi_1..psi_n`` of designs, from one batched solve;
- :class:`BoundedProblem`: ``min psi_k`` subject to ``psi_j(u) <= b_j``, constraints that need a
  simulation each (the design-parameter constraints of :mod:`tsopt.optim.constraints` are cheap
  functions of ``p``); the epsilon-constraint method (:func:`epsilon_constraint`) and the stages
  of the hierarchical method are such problems;
- :class:`Lexicographic`: the hierarchical (lexicographic) method, a sequence of optimizations
  where stage ``s`` minimizes the ``s``-th criterion in priority order subject to every earlier
  one staying within its slack of its own stage optimum, ``psi_j <= psi_j* + slack_j |psi_j*| +
  tolerance_j``. It is an optimizer (``optimizer=lexicographic``) on a problem whose criterion is
  a multi-criterion; its members, in order, are the priorities.

Why SQP for the bounded stages: a criterion bound is a smooth constraint whose value and exact
gradient cost one simulation with sensitivities (the problem's own ``value_and_grad``), which is
what SLSQP (the paper's SQP family) and trust-constr take, and they land on the active bound to
the solver's accuracy. An exact-penalty or augmented-Lagrangian form for CMA-ES would need a
penalty weight or many more simulations for a bound that is usually active; CMA-ES stays
possible (its stage gets pycma's augmented Lagrangian through the same constraint set,
one value simulation per population member and bound), but it is not the default.
"""

from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from tsopt.criteria import AbstractCriterion, AbstractMultiCriterion, UntilEvent
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate import Solver, simulate
from tsopt.optim.base import AbstractOptimizer
from tsopt.optim.constraints import ConstraintSet
from tsopt.optim.gradients import full_params
from tsopt.optim.population import CMAES
from tsopt.optim.problem import DesignProblem, merge_params
from tsopt.optim.result import OptimizationResult
from tsopt.optim.scipy_family import SLSQP, TrustConstr

log = logging.getLogger("tsopt")


def _multi(problem: DesignProblem, who: str) -> AbstractMultiCriterion:
    crit = problem.criterion
    if isinstance(crit, UntilEvent) and isinstance(crit.criterion, AbstractMultiCriterion) and who in _STAGED:
        raise ValueError(f"{who} does not take a final condition (system.final_condition) yet: its stages bound "
                         "each criterion alone, and the bounds would be integrated to the horizon; use a "
                         "scalarization (system.criterion.scalarization=...) with the final condition instead")
    if isinstance(crit, UntilEvent) and isinstance(crit.criterion, AbstractMultiCriterion):
        return crit.criterion
    if not isinstance(crit, AbstractMultiCriterion):
        raise ValueError(
            f"{who} needs a problem whose criterion is a vector of criteria (tsopt.WeightedSum, tsopt.MinMax, "
            f"tsopt.GoalAttainment or tsopt.multi_criteria in a config: system.criterion._target_=tsopt.multi_criteria "
            f"with criteria: [...]); problem '{problem.name}' has {type(crit).__name__}"
        )
    return crit


#: the drivers that bound criteria one by one (no final condition yet)
_STAGED = ("epsilon_constraint", "optimizer=lexicographic")


def criteria_vector(system: AbstractSystem, criterion: AbstractMultiCriterion | UntilEvent,
                    params: Mapping[str, torch.Tensor], solver: Solver | None = None) -> np.ndarray:
    """``psi_1..psi_n`` of a batch of designs ``{name: (B,)}`` in ONE solve: ``(B, n)``, NaN where
    a design failed; under a final condition (a multi-criterion in :class:`UntilEvent`) at each
    design's own event. Not counted in any problem."""
    tr = simulate(system, criterion, params, solver=solver)
    if isinstance(criterion, UntilEvent):
        criterion = criterion.criterion
        t_end, x_end = tr.t_end, tr.x_end
    else:
        t_end, x_end = float(system.t_end), tr.x[-1]
    v = criterion.vector(t_end, x_end, tr.integrals[-1], tr.params).detach().cpu().numpy()
    v = np.array(v, dtype=np.float64).reshape(tr.batch, criterion.n_criteria)
    v[tr.failed.cpu().numpy()] = np.nan
    return v


def criteria_at(problem: DesignProblem, U, solver: Solver | None = None) -> np.ndarray:
    """``psi_1..psi_n`` ``(B, n)`` of scaled designs ``U`` ``(B, h)`` of a problem with a
    multi-criterion, in one solve with ``solver`` (default the problem's); NaN where failed.
    Not counted in the problem's simulations."""
    _multi(problem, "criteria_at")
    U = np.atleast_2d(np.asarray(U, dtype=np.float64))
    return criteria_vector(problem.system, problem.criterion, full_params(problem.space, U), solver or problem.solver)


def criteria_at_many(problems: Sequence[DesignProblem], xs: Sequence, solver: Solver) -> list[list[float] | None]:
    """``[psi_1..psi_n]`` of one scaled design per problem (sharing system and criterion), all in
    one batched solve with ``solver``; ``None`` for a failed design. Not counted."""
    _multi(problems[0], "criteria_at_many")
    merged, _ = merge_params(problems, [np.asarray(x, dtype=np.float64)[None] for x in xs])
    v = criteria_vector(problems[0].system, problems[0].criterion, merged, solver)
    return [row.tolist() if np.isfinite(row).all() else None for row in v]


class _Bound:
    """``psi_j(u) <= b_j`` as an entry of a constraint list (kind and name, as a Constraint has)."""

    kind = "ineq"

    def __init__(self, criterion: AbstractCriterion, upper: float) -> None:
        self.criterion, self.upper = criterion, float(upper)
        self.name = f"{criterion.describe()} <= {self.upper:.8g}"

    def __repr__(self) -> str:
        return f"CriterionBound({self.name!r})"


def _transfer(inner: DesignProblem, owner: DesignProblem) -> None:
    """Move ``inner``'s simulation counts to ``owner`` (whose record reports them)."""
    owner.n_simulations += inner.n_simulations
    owner.n_gradients += inner.n_gradients
    owner.n_failed += inner.n_failed
    for r, k in inner.failure_reasons.items():
        owner.failure_reasons[r] = owner.failure_reasons.get(r, 0) + k
    owner.load_counters({**owner.counters(), "paths": _merged_paths(owner.paths(), inner.paths())})
    inner.reset_counters()


def _merged_paths(a: list[dict], b: list[dict]) -> list[dict]:
    """Two problems' path records as one (solves of the same path added)."""
    out: dict[tuple, dict] = {}
    for entry in (*a, *b):
        key = tuple(sorted((k, v) for k, v in entry.items() if k != "solves"))
        out.setdefault(key, {**entry, "solves": 0})["solves"] += entry["solves"]
    return list(out.values())


class CriterionBounds(ConstraintSet):
    """A problem's design constraints plus criterion bounds ``h_j = b_j - psi_j(u) >= 0``.

    It is a :class:`~tsopt.optim.constraints.ConstraintSet` (values, Jacobian, violation, SLSQP's and
    pycma's forms), so SLSQP, trust-constr and CMA-ES take it unchanged. Each bound costs one
    simulation per new design: with ``gradients=True`` (gradient optimizers) value and exact
    gradient of ``psi_j`` from one solve with sensitivities (the owner's sensitivity method; the
    surrogate's for a non-smooth ``psi_j``), else the value alone. The last few designs are
    cached, since SLSQP asks for each constraint and its Jacobian separately at the same point.
    The simulations are counted in the owner problem.

    Args:
        owner: the problem these constraints belong to (system, space, solver, sensitivity).
        base: its design-parameter constraints.
        bounds: ``[(criterion, b), ...]``.
        gradients: evaluate gradients with every value (see above).
    """

    _CACHE = 8

    def __init__(self, owner: DesignProblem, base: ConstraintSet, bounds: Sequence[tuple[AbstractCriterion, float]],
                 gradients: bool = True) -> None:
        super().__init__(base.space, base.constraints)
        self.owner, self.base, self.gradients = owner, base, bool(gradients)
        self.bounds = [(c, float(b)) for c, b in bounds]
        for c, b in self.bounds:
            if not isinstance(c, AbstractCriterion) or not math.isfinite(b):
                raise ValueError(f"criterion bound ({c!r}, {b}): give a criterion and a finite upper bound")
        self.inner = [DesignProblem(owner.system, c, owner.space, owner.solver, sensitivity=owner.sensitivity,
                                    fd_step=owner.fd_step, failure_penalty=owner.failure_penalty, name=owner.name)
                      for c, _ in self.bounds]
        self.upper = np.array([b for _, b in self.bounds], dtype=np.float64)
        self.constraints = list(base.constraints) + [_Bound(c, b) for c, b in self.bounds]
        self.kinds = np.array([c.kind for c in self.constraints])
        self._cache: OrderedDict[bytes, tuple[np.ndarray, np.ndarray | None]] = OrderedDict()

    def _criteria(self, u, grad: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``psi_j(u)`` ``(m,)`` and, with ``grad``, ``d psi_j / du`` ``(m, h)`` (cached)."""
        u = np.asarray(u, dtype=np.float64)
        key = u.tobytes()
        hit = self._cache.get(key)
        if hit is None or (grad and hit[1] is None):
            vals, grads = [], []
            for pr in self.inner:
                if grad:
                    psi, g = pr.value_and_grad(u)
                    grads.append(g)
                else:
                    psi = float(pr.evaluate(u[None])[0])
                vals.append(psi)
                _transfer(pr, self.owner)
            hit = (np.array(vals, dtype=np.float64), np.stack(grads) if grad else None)
            self._cache[key] = hit
            while len(self._cache) > self._CACHE:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return hit

    def criteria(self, u) -> np.ndarray:
        """The bounded criteria ``psi_j(u)`` ``(m,)``."""
        return self._criteria(u, self.gradients)[0]

    def values(self, u) -> np.ndarray:
        return np.concatenate([self.base.values(u), self.upper - self._criteria(u, self.gradients)[0]])

    def jacobian(self, u) -> np.ndarray:
        grads = self._criteria(u, True)[1]
        return np.concatenate([self.base.jacobian(u).reshape(-1, self.space.dim), -grads.reshape(-1, self.space.dim)])


class BoundedProblem(DesignProblem):
    """``min objective(u)`` subject to the parent's design constraints and ``psi_j(u) <= b_j``.

    The same system, design space, solver and sensitivity method as ``parent`` (so the same
    scaled coordinates). Give it to SLSQP or trust-constr (or CMA-ES); the bounded criteria's
    simulations are counted in this problem's ``n_simulations``.

    Args:
        parent: the problem to take everything but the criterion from (a ``BoundedProblem``'s
            bounds are kept).
        objective: the criterion to minimize.
        bounds: ``[(criterion, b), ...]``.
        gradients: whether the optimizer uses gradients (see :class:`CriterionBounds`).
    """

    def __init__(self, parent: DesignProblem, objective: AbstractCriterion,
                 bounds: Sequence[tuple[AbstractCriterion, float]], gradients: bool = True) -> None:
        design = parent.constraints
        if isinstance(design, CriterionBounds):
            bounds = list(design.bounds) + list(bounds)
            design = design.base
        super().__init__(parent.system, objective, parent.space, parent.solver, sensitivity=parent.sensitivity,
                         fd_step=parent.fd_step, failure_penalty=parent.failure_penalty, name=parent.name,
                         constraints=design.constraints)
        self.constraints = CriterionBounds(self, self.constraints, bounds, gradients)


def _stage_optimizer(opt: AbstractOptimizer | None, who: str) -> AbstractOptimizer:
    opt = SLSQP() if opt is None else opt
    if not isinstance(opt, (SLSQP, TrustConstr, CMAES)):
        raise ValueError(f"{who}: the optimizer {type(opt).__name__} cannot take the criterion bounds "
                         "(constraints); use tsopt.SLSQP (default), tsopt.TrustConstr or tsopt.CMAES")
    return opt


def epsilon_constraint(problem: DesignProblem, objective: int, bounds: Mapping[int, float],
                       optimizer: AbstractOptimizer | None = None, x0=None) -> OptimizationResult:
    """The epsilon-constraint method: ``min psi_objective`` s.t. ``psi_j <= bounds[j]``, with the
    members of the problem's multi-criterion (indices from 0). Sweeping a bound traces a Pareto
    front, non-convex parts included (which weighted sums miss).

    Returns:
        The optimizer's record; ``psi`` is ``psi_objective`` there, ``n_simulations`` includes
        the bounds' simulations, ``feasible`` whether the bounds hold.
    """
    crit = _multi(problem, "epsilon_constraint")
    opt = _stage_optimizer(optimizer, "epsilon_constraint")
    n = crit.n_criteria
    for j in [objective, *bounds]:
        if not (isinstance(j, (int, np.integer)) and 0 <= j < n):
            raise ValueError(f"epsilon_constraint: criterion index {j} is not in 0..{n - 1}")
    if objective in bounds:
        raise ValueError(f"epsilon_constraint: criterion {objective} is both the objective and bounded")
    stage = BoundedProblem(problem, crit.members[objective], [(crit.members[j], b) for j, b in bounds.items()],
                           gradients=opt.uses_gradients)
    stage.callbacks = problem.callbacks
    return opt.minimize(stage, x0)


def _per_stage(owner: str, key: str, value, n: int) -> list[float]:
    vals = [float(v) for v in (value if isinstance(value, Sequence) and not isinstance(value, str) else [value] * n)]
    if len(vals) != n or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise ValueError(f"{owner}.{key}={value}: give one number >= 0, or one per bounding stage ({n})")
    return vals


class Lexicographic(AbstractOptimizer):
    """Hierarchical (lexicographic) multi-criteria optimization (section 2.1).

    On a problem whose criterion is a multi-criterion with members ``psi_1..psi_n``: stage 1
    minimizes the first criterion in ``order``; stage ``s`` minimizes the ``s``-th subject to every
    earlier one ``j`` staying within ``psi_j <= psi_j* + slack_j |psi_j*| + tolerance_j`` of its
    stage optimum ``psi_j*``. Each stage starts from the previous optimum, which satisfies the new
    bound. The stages are :class:`BoundedProblem` s solved by ``stage`` (SLSQP by default; see
    the module docstring for why). A zero slack asks for the exact lexicographic optimum, which
    makes the bound active with a degenerate constraint; a small slack (the default 5 %) is the
    usual, robust form. ``tolerance`` (absolute) is for a criterion whose optimum is 0 (e.g. a
    control effort at zero gain), where a relative slack gives no room.

    The record's ``psi`` is the problem's own criterion (its scalarization, which a study also
    re-evaluates as ``psi_tight``) at the final design; ``objective`` says what was minimized,
    ``stop_reason`` gives each stage's optimum and bound, and every history entry its ``stage``.

    Args:
        slack: relative slack per bounding stage (a number for all, or one per stage but the last).
        tolerance: absolute slack, likewise.
        order: the members' indices in priority order (default: as listed); a subset is allowed.
        stage: the optimizer of every stage (``tsopt.SLSQP()`` by default, ``tsopt.TrustConstr``
            or ``tsopt.CMAES``).
    """

    name = "lexicographic"

    def __init__(self, slack: float | Sequence[float] = 0.05, tolerance: float | Sequence[float] = 0.0,
                 order: Sequence[int] | None = None, stage: AbstractOptimizer | None = None) -> None:
        self.slack, self.tolerance = slack, tolerance
        self.order = None if order is None else [int(i) for i in order]
        if self.order is not None and (not self.order or len(set(self.order)) != len(self.order)):
            raise ValueError(f"lexicographic.order={order}: give distinct criterion indices, at least one")
        self.stage = _stage_optimizer(stage, "lexicographic.stage")

    @property
    def uses_gradients(self) -> bool:
        return self.stage.uses_gradients

    def _plan(self, crit: AbstractMultiCriterion) -> tuple[list[int], list[float], list[float]]:
        n = crit.n_criteria
        order = list(range(n)) if self.order is None else self.order
        bad = [i for i in order if not 0 <= i < n]
        if bad:
            raise ValueError(f"lexicographic.order={order}: indices {bad} are not in 0..{n - 1} ({n} criteria)")
        m = max(len(order) - 1, 1)
        slack = _per_stage("lexicographic", "slack", self.slack, m)
        tol = _per_stage("lexicographic", "tolerance", self.tolerance, m)
        return order, slack, tol

    def minimize(self, problem, x0=None, checkpoint=None, resume=None):
        crit = _multi(problem, "optimizer=lexicographic")
        order, slack, tol = self._plan(crit)
        if resume is not None:
            raise ValueError("lexicographic: a hierarchical run cannot be resumed; start it afresh")
        x0 = problem.space.start() if x0 is None else np.asarray(x0, dtype=float)
        problem.reset_counters()
        t0 = time.perf_counter()
        history: list[dict] = []
        bounds: list[tuple[AbstractCriterion, float]] = []
        notes: list[str] = []
        x, last = x0, None
        for s, i in enumerate(order):
            member = crit.members[i]
            stage = BoundedProblem(problem, member, bounds, gradients=self.stage.uses_gradients)
            offset = {"it": len(history), "sims": problem.n_simulations, "t": time.perf_counter() - t0}

            def forward(_concept, _opt, entry, s=s, offset=offset):
                e = {**entry, "iteration": offset["it"] + entry["iteration"],
                     "n_simulations": offset["sims"] + entry["n_simulations"],
                     "elapsed_s": round(offset["t"] + entry.get("elapsed_s", 0.0), 3), "stage": s + 1}
                history.append(e)
                problem.notify(self.name, e)

            stage.callbacks = [forward]
            log.info("[%s lexicographic] stage %d: min %s%s", problem.name, s + 1, member.describe(),
                     "".join(f" s.t. {b.name}" for b in stage.constraints.constraints[len(problem.constraints):]))
            last = self.stage.minimize(stage, x)
            _transfer(stage, problem)
            x = np.asarray(last.x, dtype=float)
            psi_star = float(last.psi)
            text = f"stage {s + 1}: min {member.describe()} = {psi_star:.8g}"
            if bounds:
                text += " s.t. " + ", ".join(f"{c.describe()} <= {b:.8g}" for c, b in bounds)
            notes.append(text + ("" if last.feasible else " (infeasible)"))
            if s + 1 < len(order):
                bounds.append((member, psi_star + slack[s] * abs(psi_star) + tol[s]))
        both = problem.evaluate(np.stack([x0, x]))  # the problem's own criterion, start and optimum, one solve
        rec = self._record(problem, x, float(both[1]), float(both[0]), t0,
                           "; ".join(notes) + f"; last stage stopped: {last.stop_reason}", history)
        rec.objective = "lexicographic: " + " then ".join(crit.members[i].describe() for i in order)
        rec.feasible = rec.feasible and last.feasible
        rec.max_violation = max(rec.max_violation, last.max_violation)
        return rec


__all__ = ["BoundedProblem", "CriterionBounds", "Lexicographic", "criteria_at", "criteria_at_many", "criteria_vector",
           "epsilon_constraint"]


def non_dominated(points) -> np.ndarray:
    """Mask of the Pareto-optimal rows of ``points``: those that no other row dominates.

    Row ``j`` dominates row ``i`` when it is no worse in every criterion and better in at least
    one (all criteria minimized). Of identical rows only the first is kept, so every point of the
    front appears once; a row with a non-finite entry (a failed design) is never kept and
    dominates nothing.

    Args:
        points: ``(B, m)`` criterion vectors psi_1..psi_m of ``B`` designs (any array-like, e.g.
            the output of :func:`criteria_at`).

    Returns:
        ``(B,)`` bool numpy array, True for the non-dominated rows (``np.flatnonzero`` gives
        their indices).

    Raises:
        ValueError: for an array that is not 2-d with at least one criterion.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] < 1:
        raise ValueError(f"non_dominated: points must be (B, m) criterion vectors, m >= 1; got shape {P.shape}")
    keep = np.zeros(len(P), dtype=bool)
    ok = np.flatnonzero(np.isfinite(P).all(axis=-1))
    # in lexicographic order a row's dominators (and its earlier duplicates) all come before it,
    # and each of them is weakly dominated by a kept row: comparing with the kept rows suffices
    order = ok[np.lexsort(P[ok].T[::-1])]  # stable: of equal rows the lowest index first
    front, n = np.empty((len(ok), P.shape[1])), 0
    for i in order:
        if not np.any(np.all(front[:n] <= P[i], axis=-1)):
            keep[i] = True
            front[n], n = P[i], n + 1
    return keep

__all__ += ["non_dominated"]
