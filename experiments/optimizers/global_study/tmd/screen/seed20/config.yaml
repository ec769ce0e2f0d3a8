system:
  name: tmd
  model:
    _target_: tsopt.TunedMassDamper
    mass_ratio: 0.05
    m1: 1.0
    k1: 1.0
    k_a:
      value: null
      lower: null
      upper: null
    c_a:
      value: null
      lower: null
      upper: null
    g:
      value: null
      lower: null
      upper: null
    t_end: 300.0
  criterion:
    _target_: tsopt.SquaredStateIntegral
    state: x1
    weight: 1.0
  report:
    _target_: tsopt.systems.tmd.report.TMDReport
  final_condition: null
concept:
  name: global
  groups:
  - structural
  - control
optimizer:
  _target_: tsopt.LBFGSB
  maxiter: 100
  maxfun: 150
  ftol: 1.0e-09
  gtol: 1.0e-06
sensitivity:
  method: forward
  fd_step: 1.0e-06
solver:
  _target_: tsopt.Solver
  backend: auto
  method: DOP853
  rtol: 1.0e-10
  atol: 1.0e-12
  adjoint_grid: 201
  max_steps: 200000
  max_wall_s: null
  compile: false
  control_tangents: true
  tangents: symbolic
  split_directions: true
  threads: null
tight:
  rtol: 1.0e-11
  atol: 1.0e-13
start:
  kind: random
  seed: 20
benchmark:
  name: optimizer_study
  concepts:
  - controller
  - structural
  - global
  optimizers:
  - screen
  lockstep: false
  concept_configs:
    controller:
      name: controller
      groups:
      - control
    structural:
      name: structural
      groups:
      - structural
    global:
      name: global
      groups:
      - structural
      - control
  optimizer_configs:
    lbfgsb:
      _target_: tsopt.LBFGSB
      maxiter: 100
      maxfun: 150
      ftol: 1.0e-09
      gtol: 1.0e-06
    slsqp:
      _target_: tsopt.SLSQP
      maxiter: 100
      maxfun: 150
      ftol: 1.0e-09
      gtol: 1.0e-06
    trust_constr:
      _target_: tsopt.TrustConstr
      maxiter: 100
      maxfun: 150
      ftol: 1.0e-09
      gtol: 1.0e-06
    newton:
      _target_: tsopt.TrustNewton
      maxiter: 100
      maxfun: 150
      max_simulations: null
      gtol: 1.0e-10
      xtol: 1.0e-10
      hessian: auto
      full_hessian: true
    multistart:
      _target_: tsopt.MultiStartLBFGSB
      n_starts: 4
      seed: ${start.seed}
      maxiter: 100
      maxfun: 150
      ftol: 1.0e-09
      gtol: 1.0e-06
      sampler: lhs
      method: L-BFGS-B
      cluster_radius: 0.0
      max_simulations: null
    multistart_clustered:
      _target_: tsopt.MultiStartLBFGSB
      n_starts: 64
      seed: ${start.seed}
      maxiter: 100
      maxfun: 150
      ftol: 1.0e-09
      gtol: 1.0e-06
      sampler: sobol
      method: L-BFGS-B
      cluster_radius: 0.05
      max_simulations: null
    screen:
      _target_: tsopt.Screen
      n_screen: 4096
      batch: 1024
      n_polish: 16
      min_distance: 0.1
      method: L-BFGS-B
      maxiter: 100
      maxfun: 150
      ftol: 1.0e-09
      gtol: 1.0e-06
      cluster_radius: 0.02
      seed: ${start.seed}
      max_simulations: null
    cmaes:
      _target_: tsopt.CMAES
      sigma0: 0.25
      popsize: null
      maxiter: 150
      tolfun: 1.0e-09
      tolx: 1.0e-06
      seed: ${start.seed}
      max_simulations: null
      restarts: 0
      bipop: false
      incpopsize: 2.0
      restart_from: random
    cmaes_bipop:
      _target_: tsopt.CMAES
      sigma0: 0.25
      popsize: null
      maxiter: 150
      tolfun: 1.0e-09
      tolx: 1.0e-06
      seed: ${start.seed}
      max_simulations: 10000
      restarts: 6
      bipop: true
      incpopsize: 2.0
      restart_from: random
    de:
      _target_: tsopt.DifferentialEvolution
      maxiter: 60
      popsize: 10
      tol: 1.0e-08
      polish: false
      seed: ${start.seed}
      max_simulations: null
    dual_annealing:
      _target_: tsopt.DualAnnealing
      maxiter: 200
      no_local_search: false
      seed: ${start.seed}
      max_simulations: 800
constraints: []
analysis: null
tracking:
  _target_: tsopt.studies.tracking.records.NullTracker
resume: false
overwrite: false
resume_other_version: false
checkpoint_every: 10
experiment_name: optimizer_study
device: cpu
threads: 1
progress: false
figures: false
plot_points: 2001
