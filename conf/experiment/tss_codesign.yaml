# @package _global_
# Co-design of the tether (EA, D, a_P) and its winch gains (k1/c_1, k2/d_1) on the deorbit back-swing:
# the paper's three concepts (controller-only, structural-only, global) x {L-BFGS-B, CMA-ES}.
#   tsopt experiment=tss_codesign hydra.run.dir=experiments/tss/codesign
defaults:
  - /optimizer@benchmark.optimizer_configs.lbfgsb: lbfgsb
  - /optimizer@benchmark.optimizer_configs.cmaes: cmaes
  - /optimizer@benchmark.optimizer_configs.screen: screen
  - /concept@benchmark.concept_configs.controller: controller
  - /concept@benchmark.concept_configs.structural: structural
  - /concept@benchmark.concept_configs.global: global
  - /benchmark: benchmark_schema
  - override /system: tss_codesign

experiment_name: tss_codesign
benchmark:
  name: tss_codesign
  concepts: [controller, structural, global]
  optimizers: [lbfgsb, cmaes]
  # budgets: a stiffer, more damped tether shrinks the explicit step, so a design costs up to ~4x
  # the nominal one; L-BFGS-B stops when psi (~1.47e7 J s) falls by less than 1e-7 relative per
  # iteration (it otherwise creeps on for ~70 iterations at 1e-8), CMA-ES after 40 generations
  optimizer_configs:
    lbfgsb:
      ftol: 1.0e-7
    cmaes:
      maxiter: 40
    # issue 23's recommended global search, sized for a design that costs ~0.1 s in a batch
    # (experiments/tss/README.md: benchmark.optimizers=[screen] benchmark.concepts=[global])
    screen:
      n_screen: 511
      batch: 128
      n_polish: 4
      min_distance: 0.2
      maxfun: 40
      ftol: 1.0e-7
solver:
  rtol: 1.0e-10                # as tss_longitudinal: psi's noise below L-BFGS-B's stopping threshold
  atol: 1.0e-8
tight:
  rtol: 1.0e-12
  atol: 1.0e-10
plot_points: 801
