# Default integrator: scipy DOP853 on the numpy path, rtol 3e-8 / atol 3e-10: the cheapest
# setting checked that is at least as accurate (psi and gradient, three designs) as torchdiffeq
# dopri5 at rtol 1e-8 / atol 1e-10 (experiments/benchmarks/pendulum_accuracy.py).
defaults:
  - solver_schema
  - _self_
