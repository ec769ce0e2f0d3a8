# Trust-region Newton (scipy trust-constr) with exact gradients and exact Hessian-vector products
# (tsopt.optim.hessian: directional second-order sensitivities; reverse over reverse on torchdiffeq);
# takes the run's constraints like trust_constr. experiments/benchmarks/README.md compares it
# with L-BFGS-B.
defaults:
  - newton_schema
  - _self_
