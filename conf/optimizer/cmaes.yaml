# CMA-ES (pycma), bounds by pycma's own handling; each generation is one batched solve.
defaults:
  - cmaes_schema
  - _self_
