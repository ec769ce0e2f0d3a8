# torchdiffeq dopri5 at the issue's accuracy yardstick (rtol 1e-8, atol 1e-10).
defaults:
  - solver_schema
  - _self_

backend: torchdiffeq
method: dopri5
rtol: 1.0e-8
atol: 1.0e-10
