"""Typed schemas of the Hydra config groups, stored in Hydra's ConfigStore.

Each YAML file in ``conf/`` starts from one of these schemas (``defaults: [<name>_schema]``),
so a misspelled key is an error that names it instead of a silently ignored setting.

This module holds the generic schemas (solver, optimizers, sensitivity, concept, generic and
multi-criteria, tracking, the top-level config) and the pieces a system's schema is built
from (:class:`SystemConf`, :class:`ParamConf`, :class:`DerivedParamConf`,
:func:`constructor_defaults`). A system's own schemas live in its package
(``tsopt/systems/<name>/config.py``); :func:`register_configs` stores those that the systems
registry lists (``tsopt.systems.SCHEMAS``), without naming a system here.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from hydra.utils import get_method

from tsopt.criteria import SlidingModeEffort
from tsopt.integrate.solver import Solver
from tsopt.optim import CMAES, LBFGSB, SLSQP, DifferentialEvolution, DualAnnealing, MultiStartLBFGSB, Screen, TrustConstr, TrustNewton
from tsopt.optim.multicriteria import Lexicographic
from tsopt.systems import SCHEMAS


def constructor_defaults(cls) -> dict:
    """The keyword defaults of ``cls``'s constructor: each default is stated once, in the model
    (optimizer, solver, criterion), and the schemas read it from there (so YAML, schema and API
    cannot disagree)."""
    return {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items() if p.default is not p.empty}


_SOLVER = constructor_defaults(Solver)
_LBFGSB, _SLSQP, _CMAES = constructor_defaults(LBFGSB), constructor_defaults(SLSQP), constructor_defaults(CMAES)
_TRUST, _MULTI = constructor_defaults(TrustConstr), constructor_defaults(MultiStartLBFGSB)
_DE, _DA = constructor_defaults(DifferentialEvolution), constructor_defaults(DualAnnealing)
_NEWTON, _SCREEN = constructor_defaults(TrustNewton), constructor_defaults(Screen)


@dataclass
class ParamConf:
    value: float = 0.0
    lower: float = 0.0
    upper: float = 1.0


@dataclass
class DerivedParamConf:
    """A design parameter whose ``null`` entries take the model's derived default."""

    value: Optional[float] = None
    lower: Optional[float] = None
    upper: Optional[float] = None


@dataclass
class SquaredStateConf:
    _target_: str = "tsopt.SquaredStateIntegral"
    state: str = "theta"
    weight: float = 1.0


@dataclass
class SystemConf:
    """The ``system`` group: a model, its criterion and report. A system's schemas fill it in
    (``tsopt/systems/<name>/config.py``), or subclass it for keys of their own (the tether's ``system.n``)."""

    name: str = "pendulum"
    model: Any = None
    criterion: Any = None
    report: Any = None  # a tsopt.studies.report.StudyReport subclass (_target_); None: the generic report
    # eq. (3): end each simulation at a root of H_end(t, x, p) instead of at t_end (the horizon),
    # e.g. {_target_: tsopt.ZeroCrossing, state: theta, count: 4}; None: at t_end
    final_condition: Any = None


@dataclass
class ConceptConf:
    name: str = "global"
    groups: list[str] = field(default_factory=lambda: ["structural", "control"])


@dataclass
class LBFGSBConf:
    _target_: str = "tsopt.LBFGSB"
    maxiter: int = _LBFGSB["maxiter"]
    maxfun: int = _LBFGSB["maxfun"]
    ftol: float = _LBFGSB["ftol"]  # relative reduction per iteration (scipy), in scaled units
    gtol: float = _LBFGSB["gtol"]


@dataclass
class SLSQPConf:
    _target_: str = "tsopt.SLSQP"
    maxiter: int = _SLSQP["maxiter"]
    maxfun: int = _SLSQP["maxfun"]
    ftol: float = _SLSQP["ftol"]  # relative reduction per iteration (scipy), in scaled units
    gtol: float = _SLSQP["gtol"]


@dataclass
class MultiStartConf:
    _target_: str = "tsopt.MultiStartLBFGSB"
    n_starts: int = _MULTI["n_starts"]  # the nominal design + n_starts - 1 seeded points of the sampler
    seed: int = _MULTI["seed"]
    maxiter: int = _MULTI["maxiter"]  # per start
    maxfun: int = _MULTI["maxfun"]
    ftol: float = _MULTI["ftol"]
    gtol: float = _MULTI["gtol"]
    sampler: str = _MULTI["sampler"]  # lhs | sobol | random
    method: str = _MULTI["method"]  # L-BFGS-B | SLSQP
    cluster_radius: float = _MULTI["cluster_radius"]  # scaled units; 0: no start is dropped
    max_simulations: Optional[int] = _MULTI["max_simulations"]  # solves of the whole run


@dataclass
class ScreenConf:
    _target_: str = "tsopt.Screen"
    n_screen: int = _SCREEN["n_screen"]  # Sobol points screened (besides the start)
    batch: int = _SCREEN["batch"]  # designs per screening solve
    n_polish: int = _SCREEN["n_polish"]  # the best distinct screened points polished
    min_distance: float = _SCREEN["min_distance"]  # the picks' least pairwise distance (scaled units)
    method: str = _SCREEN["method"]  # L-BFGS-B | SLSQP
    maxiter: int = _SCREEN["maxiter"]  # per pick
    maxfun: int = _SCREEN["maxfun"]
    ftol: float = _SCREEN["ftol"]
    gtol: float = _SCREEN["gtol"]
    cluster_radius: float = _SCREEN["cluster_radius"]
    seed: int = _SCREEN["seed"]
    max_simulations: Optional[int] = _SCREEN["max_simulations"]  # screen and polish together


@dataclass
class TrustConstrConf:
    _target_: str = "tsopt.TrustConstr"
    maxiter: int = _TRUST["maxiter"]
    maxfun: int = _TRUST["maxfun"]
    ftol: float = _TRUST["ftol"]  # unused by trust-constr (it stops on gtol or its step size)
    gtol: float = _TRUST["gtol"]  # optimality (Lagrangian gradient) tolerance, scaled units


@dataclass
class ConstraintConf:
    """h(p) >= 0 (kind: ineq) or g(p) = 0 (kind: eq): expr over the parameter names, or fun
    (dotted path of a callable taking {name: tensor}); see tsopt.optim.constraints."""

    expr: Optional[str] = None
    fun: Optional[str] = None
    kind: str = "ineq"
    name: Optional[str] = None


@dataclass
class CMAESConf:
    _target_: str = "tsopt.CMAES"
    sigma0: float = _CMAES["sigma0"]
    popsize: Optional[int] = _CMAES["popsize"]
    maxiter: int = _CMAES["maxiter"]
    tolfun: float = _CMAES["tolfun"]
    tolx: float = _CMAES["tolx"]
    seed: int = _CMAES["seed"]
    max_simulations: Optional[int] = _CMAES["max_simulations"]  # all restarts together
    restarts: int = _CMAES["restarts"]  # IPOP / BIPOP restarts after the first run (pycma's fmin)
    bipop: bool = _CMAES["bipop"]  # false: IPOP (population x incpopsize per restart); true: BIPOP
    incpopsize: float = _CMAES["incpopsize"]
    restart_from: str = _CMAES["restart_from"]  # random (uniform in the box) | start


@dataclass
class DEConf:
    _target_: str = "tsopt.DifferentialEvolution"
    maxiter: int = _DE["maxiter"]
    popsize: int = _DE["popsize"]  # x the number of free parameters
    tol: float = _DE["tol"]
    polish: bool = _DE["polish"]
    seed: int = _DE["seed"]
    max_simulations: Optional[int] = _DE["max_simulations"]


@dataclass
class DualAnnealingConf:
    _target_: str = "tsopt.DualAnnealing"
    maxiter: int = _DA["maxiter"]
    no_local_search: bool = _DA["no_local_search"]
    seed: int = _DA["seed"]
    max_simulations: Optional[int] = _DA["max_simulations"]


@dataclass
class NewtonConf:
    """Trust-region Newton (scipy trust-constr) with exact Hessian-vector products (tsopt.optim.hessian)."""

    _target_: str = "tsopt.TrustNewton"
    maxiter: int = _NEWTON["maxiter"]
    maxfun: int = _NEWTON["maxfun"]  # value+gradient evaluations
    max_simulations: Optional[int] = _NEWTON["max_simulations"]  # all simulations, Hessian solves' members included
    gtol: float = _NEWTON["gtol"]  # optimality tolerance, scaled units
    xtol: float = _NEWTON["xtol"]  # trust-radius tolerance, scaled units
    hessian: str = _NEWTON["hessian"]  # auto | second_order | reverse | fd (tsopt.optim.hessian.METHODS)
    full_hessian: bool = _NEWTON["full_hessian"]  # all h products per iterate in one batched solve


@dataclass
class SensitivityConf:
    method: str = "forward"
    fd_step: float = 1e-6  # scaled units; batched stencils share steps, so small steps stay accurate


@dataclass
class SolverConf:
    _target_: str = "tsopt.Solver"
    backend: str = _SOLVER["backend"]
    method: str = _SOLVER["method"]
    rtol: float = _SOLVER["rtol"]
    atol: float = _SOLVER["atol"]
    adjoint_grid: int = _SOLVER["adjoint_grid"]
    max_steps: int = _SOLVER["max_steps"]
    max_wall_s: Optional[float] = _SOLVER["max_wall_s"]
    compile: bool = _SOLVER["compile"]  # torchdiffeq adaptive RK: each step one torch.compile'd graph
    control_tangents: bool = _SOLVER["control_tangents"]  # compiled forward sensitivities: tangents in the error norm
    tangents: str = _SOLVER["tangents"]  # compiled forward tangents: symbolic (generated jvp/dual) | complex (complex step)
    split_directions: bool = _SOLVER["split_directions"]  # control_tangents=false: directions over idle threads
    threads: Optional[int] = _SOLVER["threads"]  # compiled DOP853: threads a batch is spread over (null: numba's)


@dataclass
class TightConf:
    """Tolerances of the re-evaluation of starts and optima (reported as psi_tight)."""

    rtol: float = 1e-11
    atol: float = 1e-13


@dataclass
class StartConf:
    """Where every optimization of the run starts: ``nominal`` (the model's values, e.g. Table 3)
    or ``random`` (uniform in the bounds, drawn from ``seed``; see DesignSpace.random_start)."""

    kind: str = "nominal"  # nominal | random
    seed: int = 1


@dataclass
class NoTrackingConf:
    _target_: str = "tsopt.studies.tracking.records.NullTracker"


@dataclass
class MLflowConf:
    _target_: str = "tsopt.studies.tracking.mlflow.MLflowTracker"
    uri: Optional[str] = None  # None: sqlite store outputs/mlflow.db below the working directory
    experiment: str = "tsopt"
    retry_s: float = 60.0  # how long a call retries while the SQLite store is locked by another process
    connect_timeout_s: float = 3.0  # an http(s) tracking server not answering within this is skipped


@dataclass
class BenchmarkConf:
    name: str = "pendulum_benchmark"
    concepts: list[str] = field(default_factory=lambda: ["controller", "structural", "global"])
    optimizers: list[str] = field(default_factory=lambda: ["lbfgsb", "cmaes"])
    lockstep: bool = True  # CMA-ES runs of all concepts share one batched solve per generation
    concept_configs: dict[str, Any] = field(default_factory=dict)
    optimizer_configs: dict[str, Any] = field(default_factory=dict)


@dataclass
class Config:
    system: SystemConf = field(default_factory=SystemConf)
    concept: ConceptConf = field(default_factory=ConceptConf)
    optimizer: Any = None
    sensitivity: SensitivityConf = field(default_factory=SensitivityConf)
    solver: SolverConf = field(default_factory=SolverConf)
    tight: TightConf = field(default_factory=TightConf)
    start: StartConf = field(default_factory=StartConf)
    benchmark: Optional[BenchmarkConf] = None
    # constraints on the design variables of every problem of the run (eqs. 4-5, 7), e.g.
    #   constraints='[{expr: "40 - c - 5 * k"}]'  (h(p) >= 0); kind: eq for g(p) = 0
    constraints: list[ConstraintConf] = field(default_factory=list)
    # A simulation study instead of an optimization: {fn: "package.module.function", ...};
    # run(cfg) calls fn(cfg, output_dir) and returns its record.
    analysis: Optional[Any] = None
    tracking: Any = None
    resume: Any = False  # true: continue the checkpoint in the run dir; a path: continue that run
    overwrite: bool = False  # true: replace a completed run (results.json) in the run dir instead of refusing
    # true: resume a run whose checkpoint was written by other code (another commit, edited
    # sources); refused otherwise. Recorded in provenance.json's resumptions.
    resume_other_version: bool = False
    checkpoint_every: int = 10  # CMA-ES generations between checkpoints (L-BFGS-B: every iteration)
    experiment_name: str = "single"
    device: str = "cpu"
    threads: int = 1  # torch threads: the tensors are tiny, more threads only add overhead
    progress: bool = True
    figures: bool = True
    plot_points: int = 2001  # output points of the trajectory figures


def register_configs() -> None:
    """Store the schemas (idempotent); called before Hydra composes.

    The generic schemas, then every system's: each entry of ``tsopt.systems.SCHEMAS`` is the
    dotted path of a function returning ``{(group, name): node}``.
    """
    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    cs.store(group="concept", name="concept_schema", node=ConceptConf)
    cs.store(group="optimizer", name="lbfgsb_schema", node=LBFGSBConf)
    cs.store(group="optimizer", name="slsqp_schema", node=SLSQPConf)
    cs.store(group="optimizer", name="trust_constr_schema", node=TrustConstrConf)
    cs.store(group="optimizer", name="multistart_schema", node=MultiStartConf)
    cs.store(group="optimizer", name="screen_schema", node=ScreenConf)
    cs.store(group="optimizer", name="cmaes_schema", node=CMAESConf)
    cs.store(group="optimizer", name="de_schema", node=DEConf)
    cs.store(group="optimizer", name="dual_annealing_schema", node=DualAnnealingConf)
    cs.store(group="optimizer", name="newton_schema", node=NewtonConf)
    cs.store(group="sensitivity", name="sensitivity_schema", node=SensitivityConf)
    cs.store(group="solver", name="solver_schema", node=SolverConf)
    cs.store(group="benchmark", name="benchmark_schema", node=BenchmarkConf)
    cs.store(group="tracking", name="none_schema", node=NoTrackingConf)
    cs.store(group="tracking", name="mlflow_schema", node=MLflowConf)
    cs.store(group="optimizer", name="lexicographic_schema", node=LexicographicConf)
    for path in SCHEMAS.values():
        for (group, name), node in get_method(path)().items():
            cs.store(group=group, name=name, node=node)


# -- multi-criteria -------------------------------------------------------------------------------------------

_EFFORT = constructor_defaults(SlidingModeEffort)
_LEX = constructor_defaults(Lexicographic)


@dataclass
class SlidingModeEffortConf:
    """Control effort int u''^2 dt of the suspension law, eq. (34) (tsopt.SlidingModeEffort)."""

    _target_: str = "tsopt.SlidingModeEffort"
    gain: str = _EFFORT["gain"]  # parameter name of k
    angle: str = _EFFORT["angle"]  # state names the law reads
    angle_rate: str = _EFFORT["angle_rate"]
    weight: float = _EFFORT["weight"]


@dataclass
class MultiCriteriaConf:
    """A vector of criteria psi_1..psi_n, scalarized (tsopt.multi_criteria, paper section 2.1).

    scalarization: weighted_sum (weights), min_max (weights, reference, scale, rho) or
    goal_attainment (goals, weights, rho); a key the method does not take must stay null.
    rho: sharpness of the Kreisselmeier-Steinhauser surrogate gradient optimizers get for the
    max-type methods (null: the class default). The hierarchical method is optimizer=lexicographic.
    """

    _target_: str = "tsopt.multi_criteria"
    criteria: list[Any] = field(default_factory=list)
    scalarization: str = "weighted_sum"
    weights: Optional[list[float]] = None
    goals: Optional[list[float]] = None
    reference: Optional[list[float]] = None
    scale: Optional[list[float]] = None
    rho: Optional[float] = None


@dataclass
class LexicographicConf:
    """Hierarchical multi-criteria optimization (tsopt.Lexicographic) of a multi-criteria system.criterion:
    its members in priority order, each stage bounded by psi_j <= psi_j* + slack |psi_j*| + tolerance."""

    _target_: str = "tsopt.Lexicographic"
    slack: Any = _LEX["slack"]  # relative, one number or one per bounding stage
    tolerance: Any = _LEX["tolerance"]  # absolute, likewise
    order: Optional[list[int]] = _LEX["order"]  # member indices in priority order; null: as listed
    stage: Any = field(default_factory=SLSQPConf)  # the optimizer of every stage: tsopt.SLSQP | TrustConstr | CMAES
