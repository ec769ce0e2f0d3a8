"""The one result record every optimization run returns."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field


@dataclass
class OptimizationResult:
    """Outcome of one optimization run.

    Attributes:
        concept, optimizer: labels (``controller|structural|global``, ``lbfgsb|cmaes``).
        params: all design parameters in physical units (frozen ones at nominal).
        x: the optimal scaled design (free parameters only).
        psi: criterion at the optimum (optimization tolerances).
        psi_initial: criterion at the start.
        psi_tight, psi_initial_tight: the same re-evaluated at tight tolerances (or None).
        n_simulations: designs simulated; n_gradients: gradient evaluations.
        n_failed: simulations that failed (penalized), failure_reasons: counts per reason.
        wall_s: wall time (s). stop_reason: why it stopped. feasible: optimum inside bounds.
        max_violation: the largest constraint violation at the optimum (0 without constraints;
            ``feasible`` needs it <= ``tsopt.optim.constraints.VIOLATION_TOL``).
        objective: what the optimizer minimized when it is not the criterion itself (the smooth
            surrogate a gradient optimizer gets for a non-differentiable criterion); ``psi`` is
            then the surrogate's value and ``psi_tight`` the true criterion's.
        wall_shared_with: the runs (``concept/optimizer``) that advanced in lockstep with this
            one, one batched solve per generation: ``wall_s`` is the whole group's time.
        history: per iteration ``{"iteration", "n_simulations", "psi_best"}``.
        x_start: the scaled start (free parameters only), set by a study.
        n_hessp: Hessian-vector products (``optimizer=newton``; 0 for the others).
        every_evaluation_failed: every simulation of the run failed: ``psi`` and ``psi_initial``
            are then NaN (null in the records; the failure penalty is no value of psi) and
            ``stop_reason`` starts with "every evaluation failed" and the commonest reasons.
        psi_tight_failure, psi_initial_tight_failure: why the tight re-evaluation failed where
            ``psi_tight`` / ``psi_initial_tight`` is None after one was attempted (``""`` otherwise).
        runs: the searches inside this run, each a plain record: every strategy of a CMA-ES run
            with restarts (kind, popsize, sigma0, start, generations, evaluations, best psi, stop
            reason), every start of a multi-start or screen-then-polish run (start, end point,
            psi, evaluations, how it ended: converged, budget, or dropped in the basin of
            another). Empty for a single search.
        paths: what the run's solves ran, each path (backend, kernel, tangents, method, gradient,
            tolerances; :class:`tsopt.integrate.SolvePath`) with its number of solves.
    """

    concept: str
    optimizer: str
    params: dict[str, float]
    x: list[float]
    psi: float
    psi_initial: float
    n_simulations: int
    n_gradients: int
    wall_s: float
    stop_reason: str
    feasible: bool
    history: list[dict] = field(default_factory=list)
    n_failed: int = 0
    failure_reasons: dict[str, int] = field(default_factory=dict)
    wall_shared_with: list[str] = field(default_factory=list)
    max_violation: float = 0.0
    objective: str = ""
    psi_tight: float | None = None
    psi_initial_tight: float | None = None
    seed: int | None = None
    x_start: list[float] | None = None
    n_hessp: int = 0
    paths: list[dict] = field(default_factory=list)
    every_evaluation_failed: bool = False
    psi_tight_failure: str = ""
    psi_initial_tight_failure: str = ""
    runs: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v

        d = asdict(self)
        return {k: clean(v) for k, v in d.items()}
