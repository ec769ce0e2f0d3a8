"""The result of a simulation, and the one place a solve's failures become its outcome."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from tsopt.integrate.backends import resolve
from tsopt.integrate.ode import Budget, SolvePath, batch_size
from tsopt.integrate.sensitivities import AbstractGradientMethod, Problem, Solution
from tsopt.integrate.solver import Solver

log = logging.getLogger("tsopt")


@dataclass
class Trajectory:
    """Result of :func:`tsopt.integrate.simulation`.

    Attributes:
        t: output times ``(T,)`` (s).
        x: states ``(T, B, n)``.
        integrals: criterion integrals ``(T, B, n_F)``.
        psi: criterion ``(B,)`` (NaN where failed); carries autograd in backprop/adjoint mode.
        failed: ``(B,)`` bool; ``reasons`` gives a message per failed design.
        params: the prepared parameters the solve used (real parts).
        nfev: right-hand-side evaluations (batched evaluations count once).
        path: what ran (:class:`~tsopt.integrate.ode.SolvePath`: backend, kernel, tangents,
            method, tolerances); under a final condition the final solve's.
        dpsi: ``{name: (B,)}`` forward sensitivities of psi (``sensitivity="forward"``).
        dx: ``{name: (T, B, n)}`` forward state sensitivities (``sensitivity="forward"``).
        t_end: under a final condition (eq. 3, :mod:`tsopt.integrate.events`), each member's
            end time ``(B,)`` (s): its event, or ``system.t_end`` where none was required.
        x_end: under a final condition, each member's state at ``t_end`` ``(B, n)``.
        dt_end: ``{name: (B,)}`` sensitivities of ``t_end`` (final condition, ``"forward"``).
        event: ``(B,)`` bool, under a final condition: the member ended at its event.
        budget: the solve's :class:`~tsopt.integrate.ode.Budget` (:meth:`backward_budget`).
        stats: what the solve cost where the backend counts it: ``steps`` (summed over the
            members), ``nfev``, and scipy's ``njev`` and ``nlu`` (implicit methods).
    """

    t: torch.Tensor
    x: torch.Tensor
    integrals: torch.Tensor
    psi: torch.Tensor
    failed: torch.Tensor
    reasons: list[str]
    params: dict[str, torch.Tensor]
    nfev: int = 0
    path: SolvePath | None = None
    dpsi: dict[str, torch.Tensor] | None = None
    dx: dict[str, torch.Tensor] | None = None
    t_end: torch.Tensor | None = None
    x_end: torch.Tensor | None = None
    dt_end: dict[str, torch.Tensor] | None = None
    event: torch.Tensor | None = None
    budget: Budget | None = None
    stats: dict = dataclasses.field(default_factory=dict)

    @property
    def batch(self) -> int:
        return self.x.shape[1]

    def backward_budget(self):
        """A context in which an adjoint backward pass through this trajectory's ``psi`` runs
        under ``solver.max_wall_s`` of its own (its re-integration raises
        :class:`~tsopt.integrate.ode.BudgetSpent` past it); nothing without a budget."""
        return self.budget.backward() if self.budget is not None else contextlib.nullcontext()


def finish(system, values: Mapping[str, torch.Tensor], sol: Solution, nfev: int, budget: Budget | None) -> Trajectory:
    """The trajectory of a gradient method's solution: a member is failed where its state or psi
    is not finite (with its solver's reason, or ``"non-finite state or criterion"``) or its end
    state leaves the model's domain (``system.invalid_reason``); a failed member's psi and
    ``dpsi`` are NaN. Forward sensitivities are attached to the autograd graph of the
    parameters they belong to, so ``psi.backward()`` fills ``model.c.grad`` as backprop does."""
    x, psi, dpsi = sol.x, sol.psi, sol.dpsi
    failed = ~torch.isfinite(x[-1]).all(-1) | ~torch.isfinite(psi.detach())
    reasons = [r or "non-finite state or criterion" for r in sol.reasons]
    alive = system.valid(x[-1].detach(), sol.params)
    if alive is not None:
        for b in torch.nonzero(~alive & ~failed).flatten().tolist():
            reasons[b] = system.invalid_reason
        failed = failed | ~alive
    if bool(failed.any()):
        nan = torch.full_like(psi, float("nan"))
        psi = torch.where(failed, nan, psi)
        if dpsi is not None:
            dpsi = {k: torch.where(failed, nan.detach(), v) for k, v in dpsi.items()}
    if dpsi is not None and any(values[k].requires_grad for k in dpsi):
        # Attach the forward sensitivities to the autograd graph of the parameters they belong
        # to: the value is psi, d psi_b / d v = dpsi_b.
        psi = psi.detach() + sum(
            (values[k] - values[k].detach()) * torch.where(failed, 0.0, g) for k, g in dpsi.items() if values[k].requires_grad
        )
    reasons = [r if bool(fl) else "" for r, fl in zip(reasons, failed.tolist())]
    return Trajectory(
        t=sol.t, x=x, integrals=sol.q, psi=psi, failed=failed, reasons=reasons, params=sol.params,
        nfev=nfev, path=sol.path, dpsi=dpsi, dx=sol.dx, budget=budget, stats=sol.stats,
    )


def output_times(system, t_eval, device) -> torch.Tensor:
    """The output times of a solve: ``t_eval`` checked, or ``[0, system.t_end]``."""
    if t_eval is None:
        return torch.tensor([0.0, float(system.t_end)], dtype=torch.float64, device=device)
    t = torch.as_tensor(t_eval, dtype=torch.float64, device=device)
    if t.ndim != 1 or len(t) < 2 or not bool((t[1:] > t[:-1]).all()):
        raise ValueError("t_eval must be an increasing 1-d sequence of at least 2 times")
    return t


def solve(system, criterion, params, t_eval, solver: Solver, method: AbstractGradientMethod) -> Trajectory:
    """One simulation to ``system.t_end``: the parameter values, the backend
    (:func:`tsopt.integrate.backends.resolve`, once), the gradient method's solve on it and
    :func:`finish`. The path that ran is logged at debug level and kept in the trajectory."""
    criterion.bind(system)
    values = system.values(params)
    B = batch_size(values)
    ref = next(iter(values.values())) if values else torch.zeros((), dtype=torch.float64)
    t = output_times(system, t_eval, ref.device)
    prepared = system.prepare(values)
    backend = resolve(solver, system, criterion, values, prepared, method.kind, method.autograd)
    budget = Budget(solver)
    counter = [0]
    sol = method.solve(Problem(system, criterion, values, B, t, t_eval is not None, solver, budget, counter, prepared),
                       backend)
    if log.isEnabledFor(logging.DEBUG):  # describe() costs more than the check
        log.debug("solve of %d member(s) of %s: %s", B, type(system).__name__, sol.path.describe())
    return finish(system, values, sol, counter[0], budget)
