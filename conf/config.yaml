# Primary config: `tsopt` composes this; override groups on the command line, e.g.
#   tsopt system=pendulum concept=global optimizer=cmaes
#   tsopt experiment=pendulum_benchmark
defaults:
  - config_schema
  - system: pendulum
  - concept: global
  - optimizer: lbfgsb
  - sensitivity: forward
  - solver: default
  - tracking: none
  - experiment: null
  - _self_

hydra:
  job:
    chdir: false
