# torchdiffeq dopri8 in torch: needed for sensitivity=backprop|adjoint, and for device=cuda.
defaults:
  - solver_schema
  - _self_

backend: torchdiffeq
method: dopri8
rtol: 1.0e-8
atol: 1.0e-10
