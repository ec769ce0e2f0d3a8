"""Values only, and reverse-mode autograd through the solver: backprop and the continuous adjoint.

- :class:`NoGradient`: values only (``sensitivity=None``), on any backend.
- :class:`Backprop`: ``torchdiffeq.odeint`` (or its compiled steps); psi carries the autograd
  graph of the solver's operations.
- :class:`Adjoint`: ``torchdiffeq.odeint_adjoint`` (the paper's adjoint variables, section 2.4),
  with the quadrature states, on a dense output grid (``Solver.adjoint_grid`` points), because
  backward re-integration of a damped system from ``t_end`` alone is unstable.
"""

from __future__ import annotations

import dataclasses

import torch

from tsopt.integrate.backends import AbstractBackend
from tsopt.integrate.ode import Task
from tsopt.integrate.sensitivities.base import AbstractGradientMethod, Problem, Solution


class _Plain(AbstractGradientMethod):
    """State and quadrature only; :attr:`autograd` says how torch differentiates the solve."""

    def _times(self, problem: Problem) -> torch.Tensor:
        return problem.t

    def solve(self, problem: Problem, backend: AbstractBackend) -> Solution:
        system, criterion, values, B = problem.system, problem.criterion, problem.values, problem.batch
        p = problem.prepared
        n, nf = system.n_state, criterion.n_integrands
        x0 = system.initial_state(p).expand(B, n)
        s0 = torch.cat([x0, x0.new_zeros(B, nf)], dim=-1)
        t = self._times(problem)
        leaves = tuple(v for v in values.values() if v.requires_grad)
        task = Task(system, criterion, s0, t, p, p, problem.budget, problem.counter, kind="values",
                    autograd=self.autograd, leaves=leaves)
        outcome = backend.solve(task)
        sol = outcome.out
        x, q = sol[..., :n], sol[..., n:]
        psi = torch.as_tensor(criterion(float(system.t_end), x[-1], q[-1], p)).expand(B)
        return Solution(t=t, x=x, q=q, psi=psi, params=p, reasons=outcome.reasons,
                        path=dataclasses.replace(outcome.path, gradient=self.name), stats=outcome.stats)


class NoGradient(_Plain):
    """Values only: the solve runs without autograd."""

    name = "none"


class Backprop(_Plain):
    """Reverse-mode autograd through the torchdiffeq solver's operations."""

    name = "backprop"
    autograd = "backprop"


class Adjoint(_Plain):
    """The continuous adjoint (the paper's adjoint variables, section 2.4)."""

    name = "adjoint"
    autograd = "adjoint"

    def _times(self, problem: Problem) -> torch.Tensor:
        # The backward re-integration needs the forward states on a fine grid whatever outputs
        # were asked for (its error grows like exp(lambda dt) per interval): the asked times are
        # merged into Solver.adjoint_grid's and picked out again in solve. With only the asked
        # times, t_eval=[0, T] gave d psi / d k1 of a tether wrong by 2x.
        t = problem.t
        grid = torch.linspace(0.0, float(t[-1]), int(problem.solver.adjoint_grid), dtype=torch.float64, device=t.device)
        return torch.unique(torch.cat([t, grid])) if problem.t_given else grid

    def solve(self, problem: Problem, backend: AbstractBackend) -> Solution:
        sol = super().solve(problem, backend)
        if not problem.t_given:
            return sol
        idx = torch.searchsorted(sol.t, problem.t)
        return dataclasses.replace(sol, t=problem.t, x=sol.x[idx], q=sol.q[idx])
