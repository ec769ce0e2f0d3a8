# Multi-start L-BFGS-B (or SLSQP): one local run per start (the nominal design and n_starts - 1
# seeded points of a Latin hypercube, Sobol or uniform sampler), their evaluations simulated
# together, one batched solve per round; starts that run into a found basin are dropped
# (optimizer.cluster_radius > 0). tsopt.MultiStartLBFGSB.
defaults:
  - multistart_schema
  - _self_
