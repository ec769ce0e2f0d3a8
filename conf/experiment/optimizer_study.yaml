# @package _global_
# Deterministic against stochastic optimizers: every optimizer on the three
# concepts of one system from one random start per seed. `tsopt -m experiment=optimizer_study`
# sweeps system x optimizer x seed (the sweeper params below; narrow them on the command line,
# e.g. system=tmd start.seed=1,2). experiments/optimizers/analyze.py turns the sweep directory
# into the table and the convergence figure of experiments/optimizers/README.md.
defaults:
  - /optimizer@benchmark.optimizer_configs.lbfgsb: lbfgsb
  - /optimizer@benchmark.optimizer_configs.slsqp: slsqp
  - /optimizer@benchmark.optimizer_configs.trust_constr: trust_constr
  - /optimizer@benchmark.optimizer_configs.newton: newton
  - /optimizer@benchmark.optimizer_configs.multistart: multistart
  - /optimizer@benchmark.optimizer_configs.multistart_clustered: multistart
  - /optimizer@benchmark.optimizer_configs.screen: screen
  - /optimizer@benchmark.optimizer_configs.cmaes: cmaes
  - /optimizer@benchmark.optimizer_configs.cmaes_bipop: cmaes
  - /optimizer@benchmark.optimizer_configs.de: de
  - /optimizer@benchmark.optimizer_configs.dual_annealing: dual_annealing
  - /concept@benchmark.concept_configs.controller: controller
  - /concept@benchmark.concept_configs.structural: structural
  - /concept@benchmark.concept_configs.global: global
  - /benchmark: benchmark_schema

experiment_name: optimizer_study
# every optimizer of a seed starts from the same uniform draw in the bounds
start:
  kind: random
  seed: 1
figures: false  # 160 runs: the analysis script draws the one figure that compares them
progress: false
benchmark:
  name: optimizer_study
  concepts: [controller, structural, global]
  optimizers: [lbfgsb]  # one optimizer per job; the sweep below sets it
  lockstep: false  # each CMA-ES run on its own, so that its wall time is its own
  optimizer_configs:
    # the stochastic optimizers draw from the seed of the start
    # the first study's multi-start: 4 starts of a Latin hypercube, none dropped
    multistart: {seed: "${start.seed}", n_starts: 4, sampler: lhs, cluster_radius: 0.0}
    # issue 23's global searches (experiments/optimizers/README.md, "Global searches")
    multistart_clustered: {seed: "${start.seed}", n_starts: 64, sampler: sobol, cluster_radius: 0.05}
    screen: {seed: "${start.seed}"}
    cmaes_bipop: {seed: "${start.seed}", restarts: 6, bipop: true, max_simulations: 10000}
    cmaes: {seed: "${start.seed}"}
    de: {seed: "${start.seed}", popsize: 10, maxiter: 60}
    dual_annealing: {seed: "${start.seed}", max_simulations: 800}

hydra:
  sweep:
    dir: multirun/optimizer_study/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${system.name}/${benchmark.optimizers.0}/seed${start.seed}
  sweeper:
    params:
      system: pendulum,tmd
      benchmark.optimizers: "[lbfgsb],[slsqp],[trust_constr],[newton],[multistart],[cmaes],[de],[dual_annealing]"
      start.seed: range(1,11)
