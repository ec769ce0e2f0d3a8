# Default integrator: DOP853 (compiled where the model traces, else scipy), rtol 1e-10 / atol
# 1e-12. rtol 3e-8 is the cheapest setting as accurate as torchdiffeq dopri5 at rtol 1e-8
# (experiments/benchmarks/pendulum_accuracy.py), but its psi noise (~1e-8 relative) is above
# L-BFGS-B's own stopping threshold (factr * eps = 2.2e-9): in the pendulum's narrow global
# valley L-BFGS-B then stalls at psi 0.606 (rtol 3e-8) or 0.576 (1e-9) and reaches the optimum
# 0.5437 only at 1e-10 (experiments/benchmarks/README.md). With the compiled solver 1e-10 costs
# ~2x the nfev of 3e-8 and a few milliseconds per solve.
defaults:
  - solver_schema
  - _self_
