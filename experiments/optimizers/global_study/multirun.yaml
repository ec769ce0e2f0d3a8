hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: /work/main/experiments/optimizers/global_study
    subdir: ${system.name}/${benchmark.optimizers.0}/seed${start.seed}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      system: pendulum,tmd
      benchmark.optimizers: '[lbfgsb],[slsqp],[trust_constr],[newton],[multistart],[cmaes],[de],[dual_annealing]'
      start.seed: range(1,11)
  help:
    app_name: tsopt
    header: "tsopt: differentiable-physics optimization of nonlinear structural vibration\
      \ control\n(elastic pendulum, tuned mass damper, tethered satellite system);\
      \ the paper's controller,\nstructural and global concepts are one config choice.\
      \ Everything is a key=value override:\n\n  tsopt system=pendulum concept=global\
      \ optimizer=cmaes        one optimization run\n  tsopt experiment=pendulum_benchmark\
      \                         the paper's Table 4 study\n  tsopt -m concept=structural,global\
      \ optimizer=cmaes,lbfgsb   a sweep of 4 runs\n  tsopt experiment=pendulum_benchmark\
      \ resume=<run dir>        continue a killed run\n  tsopt --cfg job         \
      \                                    print the composed config\n  tsopt-gather\
      \ <multirun dir>                                 tabulate a sweep"
    footer: 'Other top-level keys: device (cpu, cuda), threads, progress, figures,
      plot_points,

      tight.rtol and tight.atol (the re-evaluation), resume, overwrite, checkpoint_every,

      start.kind (nominal, random) and start.seed (where every optimization starts).

      A run writes into outputs/<date>/<time>/ (hydra.run.dir=<dir> to choose it).

      README.md describes the results, tracking=mlflow and the Python API;

      tsopt --hydra-help shows Hydra''s own options.'
    template: '${hydra.help.header}


      == Config groups (group=choice; * marks the one in use) ==

      ${tsopt_groups:}


      ${hydra.help.footer}'
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    run_dir_check:
      _target_: tsopt.cli.RunDirCheck
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.sweep.dir=/work/main/experiments/optimizers/global_study
    - hydra.mode=MULTIRUN
    task:
    - experiment=optimizer_study
    - benchmark.optimizers=[multistart_clustered],[screen],[cmaes_bipop]
    - start.seed=range(1,21)
  job:
    name: cli
    chdir: false
    override_dirname: benchmark.optimizers=[multistart_clustered],[screen],[cmaes_bipop],experiment=optimizer_study,start.seed=range(1,21)
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /tmp/wt
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: tsopt.conf
      schema: pkg
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      experiment: optimizer_study
      benchmark: benchmark_schema
      concept@benchmark.concept_configs.global: global
      concept@benchmark.concept_configs.structural: structural
      concept@benchmark.concept_configs.controller: controller
      optimizer@benchmark.optimizer_configs.dual_annealing: dual_annealing
      optimizer@benchmark.optimizer_configs.de: de
      optimizer@benchmark.optimizer_configs.cmaes_bipop: cmaes
      optimizer@benchmark.optimizer_configs.cmaes: cmaes
      optimizer@benchmark.optimizer_configs.screen: screen
      optimizer@benchmark.optimizer_configs.multistart_clustered: multistart
      optimizer@benchmark.optimizer_configs.multistart: multistart
      optimizer@benchmark.optimizer_configs.newton: newton
      optimizer@benchmark.optimizer_configs.trust_constr: trust_constr
      optimizer@benchmark.optimizer_configs.slsqp: slsqp
      optimizer@benchmark.optimizer_configs.lbfgsb: lbfgsb
      tracking: none
      solver: default
      sensitivity: forward
      optimizer: lbfgsb
      concept: global
      system: pendulum
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
system:
  name: pendulum
  model:
    _target_: tsopt.ElasticPendulum
    m: 1.0
    g: 9.81
    theta0_deg: 30.0
    r_eq: 1.5
    W_ini: 8.0
    c:
      value: 20.0
      lower: 10.0
      upper: 40.0
    d:
      value: 1.0
      lower: 0.1
      upper: 10.0
    k:
      value: 1.0
      lower: -4.0
      upper: 4.0
    r0_branch: compressed
    W_ini_reading: literal
    t_end: 100.0
    r_min: 0.01
  criterion:
    _target_: tsopt.SquaredStateIntegral
    state: theta
    weight: 1.0
  report:
    _target_: tsopt.systems.pendulum.report.PendulumReport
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
  seed: 1
benchmark:
  name: optimizer_study
  concepts:
  - controller
  - structural
  - global
  optimizers:
  - lbfgsb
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
