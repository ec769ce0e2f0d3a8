system:
  name: tss
  model:
    _target_: tsopt.systems.tss.TetheredSatelliteSystem
    'n': ${system.n}
    altitude: 400000.0
    mu: 398600441800000.0
    M_S: 415000.0
    I_S:
    - 100000000.0
    - 200000000.0
    - 280000000.0
    h_S: 10.0
    M_P: 170.0
    I_P:
    - 17.0
    - 14.0
    - 14.0
    L_T: 20000.0
    rho_T: 0.0003
    EA:
      value: 31548.6
      lower: 10000.0
      upper: 100000.0
    D:
      value: 2500.0
      lower: 0.0
      upper: 5000.0
    a_P:
      value: 0.4
      lower: 0.05
      upper: 1.0
    control: longitudinal
    k1:
      value: 0.0
      lower: -0.5
      upper: 10.0
    k2:
      value: 10.0
      lower: 0.0
      upper: 1000.0
    k3:
      value: 0.0
      lower: -1000.0
      upper: 1000.0
    k4:
      value: 0.0
      lower: -100000.0
      upper: 100000.0
    k5:
      value: 0.0
      lower: -100000000.0
      upper: 100000000.0
    pt1: true
    omega_E: 1.0
    slack: false
    in_plane_deg: 40.0
    out_of_plane_deg: 0.0
    longitudinal_m: 5.0
    payload_spin:
    - 0.0
    - 0.0
    - 0.0
    t_end: 800.0
    reference_offset: true
    max_strain: 2.0
    winch_reference: equilibrium
    normalized_gains: true
    offset_energy_fixed: true
  criterion:
    _target_: tsopt.systems.tss.TSSEnergyCriterion
    weight_kinetic: 1.0
    weight_elastic: 1.0
  report:
    _target_: tsopt.systems.tss.report.TSSLongitudinalReport
  final_condition: null
  'n': 20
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
  atol: 1.0e-08
  adjoint_grid: 201
  max_steps: 200000
  max_wall_s: null
  compile: false
  control_tangents: true
  tangents: symbolic
  split_directions: true
  threads: null
tight:
  rtol: 1.0e-12
  atol: 1.0e-10
start:
  kind: nominal
  seed: 1
benchmark:
  name: tss_codesign
  concepts:
  - global
  optimizers:
  - screen
  lockstep: true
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
      ftol: 1.0e-07
      gtol: 1.0e-06
    cmaes:
      _target_: tsopt.CMAES
      sigma0: 0.25
      popsize: null
      maxiter: 40
      tolfun: 1.0e-09
      tolx: 1.0e-06
      seed: 1
      max_simulations: null
      restarts: 0
      bipop: false
      incpopsize: 2.0
      restart_from: random
    screen:
      _target_: tsopt.Screen
      n_screen: 511
      batch: 128
      n_polish: 4
      min_distance: 0.2
      method: L-BFGS-B
      maxiter: 100
      maxfun: 40
      ftol: 1.0e-07
      gtol: 1.0e-06
      cluster_radius: 0.02
      seed: 1
      max_simulations: null
constraints: []
analysis: null
tracking:
  _target_: tsopt.studies.tracking.records.NullTracker
resume: false
overwrite: false
resume_other_version: false
checkpoint_every: 10
experiment_name: tss_codesign
device: cpu
threads: 1
progress: true
figures: true
plot_points: 801
