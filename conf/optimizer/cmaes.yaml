# CMA-ES (pycma), bounds by pycma's own handling; each generation is one batched solve.
# optimizer.restarts=K: IPOP restarts (population x incpopsize each), optimizer.bipop=true: BIPOP,
# as pycma's fmin; optimizer.max_simulations bounds all restarts together.
defaults:
  - cmaes_schema
  - _self_
