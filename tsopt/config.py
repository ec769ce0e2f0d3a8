"""Typed schemas of the Hydra config groups, stored in Hydra's ConfigStore.

Each YAML file in ``conf/`` starts from one of these schemas (``defaults: [<name>_schema]``),
so a misspelled key is an error that names it instead of a silently ignored setting.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore


@dataclass
class ParamConf:
    value: float = 0.0
    lower: float = 0.0
    upper: float = 1.0


@dataclass
class PendulumConf:
    _target_: str = "tsopt.ElasticPendulum"
    m: float = 1.0  # kg
    g: float = 9.81  # m/s^2
    theta0_deg: float = 30.0  # deg
    r_eq: float = 1.5  # m
    W_ini: float = 8.0  # N m
    c: ParamConf = field(default_factory=lambda: ParamConf(20.0, 10.0, 40.0))  # N/m
    d: ParamConf = field(default_factory=lambda: ParamConf(1.0, 0.1, 10.0))  # N s/m
    k: ParamConf = field(default_factory=lambda: ParamConf(1.0, -4.0, 4.0))  # m/(s rad^2)
    r0_branch: str = "compressed"
    t_end: float = 100.0  # s
    r_min: float = 0.01  # m


@dataclass
class SquaredStateConf:
    _target_: str = "tsopt.SquaredStateIntegral"
    state: str = "theta"
    weight: float = 1.0


@dataclass
class SystemConf:
    name: str = "pendulum"
    model: Any = None
    criterion: Any = None


@dataclass
class ConceptConf:
    name: str = "global"
    groups: list[str] = field(default_factory=lambda: ["structural", "control"])


@dataclass
class LBFGSBConf:
    _target_: str = "tsopt.LBFGSB"
    maxiter: int = 100
    maxfun: int = 150
    ftol: float = 1e-9  # relative reduction per iteration (scipy), in scaled units
    gtol: float = 1e-6


@dataclass
class SLSQPConf:
    _target_: str = "tsopt.SLSQP"
    maxiter: int = 100
    maxfun: int = 150
    ftol: float = 1e-9  # relative reduction per iteration (scipy), in scaled units
    gtol: float = 1e-6


@dataclass
class CMAESConf:
    _target_: str = "tsopt.CMAES"
    sigma0: float = 0.25
    popsize: Optional[int] = None
    maxiter: int = 150
    tolfun: float = 1e-9
    tolx: float = 1e-6
    seed: int = 1
    max_simulations: Optional[int] = None


@dataclass
class SensitivityConf:
    method: str = "forward"
    fd_step: float = 1e-4


@dataclass
class SolverConf:
    _target_: str = "tsopt.Solver"  # top-level name: tsopt.simulate is also the function
    backend: str = "scipy"
    method: str = "DOP853"
    rtol: float = 1e-7
    atol: float = 1e-9
    adjoint_grid: int = 201


@dataclass
class TightConf:
    """Tolerances of the re-evaluation of starts and optima (reported as psi_tight)."""

    rtol: float = 1e-11
    atol: float = 1e-13


@dataclass
class NoTrackingConf:
    _target_: str = "tsopt.tracking.AbstractTracker"


@dataclass
class MLflowConf:
    _target_: str = "tsopt.tracking.MLflowTracker"
    uri: Optional[str] = None  # None: sqlite store outputs/mlflow.db below the working directory
    experiment: str = "tsopt"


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
    benchmark: Optional[BenchmarkConf] = None
    # A simulation study instead of an optimization: {fn: "package.module.function", ...};
    # run(cfg) calls fn(cfg, output_dir) and returns its record.
    analysis: Optional[Any] = None
    tracking: Any = None
    resume: Any = False  # true: continue the checkpoint in the run dir; a path: continue that run
    checkpoint_every: int = 10  # CMA-ES generations between checkpoints (L-BFGS-B: every iteration)
    experiment_name: str = "single"
    device: str = "cpu"
    threads: int = 1  # torch threads: the tensors are tiny, more threads only add overhead
    progress: bool = True
    figures: bool = True
    plot_points: int = 2001  # output points of the trajectory figures


def register_configs() -> None:
    """Store the schemas (idempotent); called before Hydra composes."""
    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    cs.store(group="system", name="pendulum_schema", node=SystemConf(model=PendulumConf(), criterion=SquaredStateConf()))
    cs.store(group="concept", name="concept_schema", node=ConceptConf)
    cs.store(group="optimizer", name="lbfgsb_schema", node=LBFGSBConf)
    cs.store(group="optimizer", name="slsqp_schema", node=SLSQPConf)
    cs.store(group="optimizer", name="cmaes_schema", node=CMAESConf)
    cs.store(group="sensitivity", name="sensitivity_schema", node=SensitivityConf)
    cs.store(group="solver", name="solver_schema", node=SolverConf)
    cs.store(group="benchmark", name="benchmark_schema", node=BenchmarkConf)
    cs.store(group="tracking", name="none_schema", node=NoTrackingConf)
    cs.store(group="tracking", name="mlflow_schema", node=MLflowConf)
