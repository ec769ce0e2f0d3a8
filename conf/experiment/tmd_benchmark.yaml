# @package _global_
# The paper's three-concept comparison (section 4) on the tuned mass damper, a linear system
# whose passive (structural) optimum is known in closed form: three concepts x {L-BFGS-B, CMA-ES}.
defaults:
  - /optimizer@benchmark.optimizer_configs.lbfgsb: lbfgsb
  - /optimizer@benchmark.optimizer_configs.cmaes: cmaes
  - /concept@benchmark.concept_configs.controller: controller
  - /concept@benchmark.concept_configs.structural: structural
  - /concept@benchmark.concept_configs.global: global
  - /benchmark: benchmark_schema
  - override /system: tmd

experiment_name: tmd_benchmark
benchmark:
  name: tmd_benchmark
  concepts: [controller, structural, global]
  optimizers: [lbfgsb, cmaes]
