# @package _global_
# Table 4 of the paper: three concepts x {L-BFGS-B, CMA-ES} from Table 3's original values.
# Narrow it with benchmark.concepts=[global] and/or benchmark.optimizers=[lbfgsb].
defaults:
  - /optimizer@benchmark.optimizer_configs.lbfgsb: lbfgsb
  - /optimizer@benchmark.optimizer_configs.cmaes: cmaes
  - /concept@benchmark.concept_configs.controller: controller
  - /concept@benchmark.concept_configs.structural: structural
  - /concept@benchmark.concept_configs.global: global
  - /benchmark: benchmark_schema
  - override /system: pendulum

experiment_name: pendulum_benchmark
benchmark:
  name: pendulum_benchmark
  concepts: [controller, structural, global]
  optimizers: [lbfgsb, cmaes]
