"""Diagnostic (not a benchmark): accuracy of the adjoint gradient vs ``Solver.adjoint_grid``.

pendulum_speed.py measures the adjoint gradient ~800x less accurate than backprop through the
same dopri8 solve (5.2e-5 vs 6.7e-8 at t_end=100 s). This probe, at t_end=10 s (where backward re-integration over the whole
horizon is still stable, so ``adjoint_grid=2`` can be compared), prints the gradient error of
``value_and_grad(method="adjoint")`` for a few output grids, with the forward pass forced onto
the grid points (torchdiffeq ``step_t``) to rule out the 4th-order dense-output interpolation,
and backprop at the same tolerance. Public API only.

    PYTHONPATH=. python experiments/benchmarks/adjoint_probe.py     # ~1-2 min (no timings)
    PYTHONPATH=. python experiments/benchmarks/adjoint_probe.py [--t-end 10]   # shorter horizon: smoke run
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.optim.gradients import value_and_grad
from tsopt.params import DesignSpace
from tsopt.systems.pendulum import ElasticPendulum


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--t-end", type=float, default=10.0, help="horizon in s (default 10; shorter = smoke run)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t_end = args.t_end
    system = ElasticPendulum(t_end=t_end)
    criterion = SquaredStateIntegral("theta")
    space = DesignSpace.for_concept(system, "global")
    u = space.start()
    g_ref = value_and_grad(system, criterion, space, u, solver=Solver("scipy", "DOP853", 1e-12, 1e-14)).grad[0]
    grid = torch.linspace(0.0, t_end, 201, dtype=torch.float64)
    ref = simulate(system, criterion, t_eval=grid, solver=Solver("scipy", "DOP853", 1e-12, 1e-14))
    tol = dict(rtol=1e-8, atol=1e-10)
    # step_t=None: torchdiffeq's own behaviour, grid points read off the dense output (the
    # default before issue 9); tsopt's default now lands a step on every grid point
    interp = simulate(system, criterion, t_eval=grid, solver=Solver("torchdiffeq", "dopri8", **tol, options={"step_t": None}))
    stepped = simulate(system, criterion, t_eval=grid, solver=Solver("torchdiffeq", "dopri8", **tol))
    print(f"t_end={t_end:g} s, nominal design, dopri8 rtol 1e-8 atol 1e-10; gradient error = max_i relative "
          "vs scipy DOP853 rtol 1e-12 forward sensitivities")
    print(f"max state error on the 201-point grid: interpolated {float((interp.x - ref.x).abs().max()):.1e}, "
          f"with step_t {float((stepped.x - ref.x).abs().max()):.1e}")
    rows = [
        ("backprop", "backprop", Solver("torchdiffeq", "dopri8", **tol)),
        ("adjoint, adjoint_grid=201 (tsopt default: steps on the grid)", "adjoint", Solver("torchdiffeq", "dopri8", **tol)),
        ("adjoint, adjoint_grid=201, interpolated (before issue 9)", "adjoint",
         Solver("torchdiffeq", "dopri8", **tol, options={"step_t": None})),
        ("adjoint, adjoint_grid=21", "adjoint", Solver("torchdiffeq", "dopri8", **tol, adjoint_grid=21)),
        ("adjoint, adjoint_grid=2", "adjoint", Solver("torchdiffeq", "dopri8", **tol, adjoint_grid=2)),
    ]
    print(f"{'':62s} {'grad err':>9s}")
    for name, method, solver in rows:
        ev = value_and_grad(system, criterion, space, u, solver=solver, method=method)
        print(f"{name:62s} {float(np.max(np.abs(ev.grad[0] - g_ref) / np.abs(g_ref))):9.1e}")


if __name__ == "__main__":
    main()
