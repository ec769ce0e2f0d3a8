"""The two integration backends behind :func:`tsopt.integrate.simulate`: scipy's ``solve_ivp``
(numpy right-hand sides in the CPU hot loop) and torchdiffeq (torch: autograd, adjoint, GPU).

A failed solve is a NaN trajectory plus its reason, never an exception.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
import torchdiffeq
from scipy.integrate import solve_ivp
from torch import nn

from tsopt.dynamics.base import namespace
from tsopt.integrate.solver import Solver


def freeze(xp, out, alive):
    """Zero the derivative of batch members outside the model's domain (``alive`` False)."""
    return out if alive is None or bool(alive.all()) else xp.where(alive[..., None], out, 0.0)


class Extended(nn.Module):
    """``[x, q]' = [f, F]`` with frozen invalid members (an ``nn.Module`` for odeint_adjoint).

    Array-generic: evaluates in numpy (scipy backend) or torch, whichever ``s`` is.
    """

    def __init__(self, system, criterion, p, n, counter):
        super().__init__()
        self.system, self.criterion, self.p, self.n, self.counter = system, criterion, p, n, counter

    def forward(self, t, s):
        self.counter[0] += 1
        xp = namespace(s)
        x = s[..., : self.n]
        f = self.system.rhs(t, x, self.p)
        out = xp.concatenate([f, self.criterion.integrand(t, x, f, self.p)], axis=-1)
        return freeze(xp, out, self.system.valid(x, self.p))


def to_numpy(p: Mapping[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in p.items()}


def _solve_scipy(func, s0: torch.Tensor, t: torch.Tensor, solver: Solver):
    """``solve_ivp`` on ``func``, which evaluates in numpy (its parameters are numpy arrays)."""
    shape = tuple(s0.shape)

    def fun(ti, y):
        return func.forward(ti, y.reshape(shape)).reshape(-1)

    t_np = t.detach().cpu().numpy()
    sol = solve_ivp(
        fun, (float(t_np[0]), float(t_np[-1])), s0.detach().cpu().numpy().reshape(-1),
        method=solver.method, t_eval=t_np, rtol=solver.rtol, atol=solver.atol,
    )
    if sol.status < 0 or sol.y.shape[1] != len(t_np):
        return None, f"scipy {solver.method} failed: {sol.message}"
    out = torch.from_numpy(np.ascontiguousarray(sol.y.T)).to(s0.device).view(len(t_np), *shape)
    return out, ""


def _solve_torchdiffeq(func, s0, t, solver: Solver, adjoint: bool, adjoint_params=()):
    kwargs = dict(rtol=solver.rtol, atol=solver.atol, method=solver.method, options=dict(solver.options))
    try:
        if adjoint:
            out = torchdiffeq.odeint_adjoint(
                func, s0, t, adjoint_params=tuple(adjoint_params), adjoint_options=dict(norm="seminorm"), **kwargs
            )
        else:
            out = torchdiffeq.odeint(func, s0, t, **kwargs)
    except AssertionError as err:  # torchdiffeq signals step-size underflow this way
        return None, f"torchdiffeq {solver.method} failed: {err}"
    return out, ""


def integrate(func, s0, t, solver: Solver, mode: str | None, leaves=()):
    """Solve with the solver's backend; a failed solve is a NaN trajectory plus its reason."""
    if solver.backend == "scipy":
        sol, reason = _solve_scipy(func, s0.detach(), t, solver)
    elif mode in ("backprop", "adjoint"):
        sol, reason = _solve_torchdiffeq(func, s0, t, solver, adjoint=mode == "adjoint", adjoint_params=leaves)
    else:
        with torch.no_grad():
            sol, reason = _solve_torchdiffeq(func, s0, t, solver, adjoint=False)
    if sol is None:
        sol = torch.full((len(t),) + tuple(s0.shape), float("nan"), dtype=s0.dtype, device=s0.device)
    return sol, reason
