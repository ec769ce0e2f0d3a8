"""Sensitivities d psi / d u of a criterion with respect to the scaled design variables.

``value_and_grad`` with ``method``:

- ``"adjoint"``: continuous adjoint through ``torchdiffeq.odeint_adjoint`` (section 2.4's
  adjoint variables), on a dense output grid.
- ``"backprop"``: reverse-mode autograd through the torchdiffeq solver.
- ``"forward"``: forward sensitivity equations integrated with the state in one batched solve
  (generated forward-mode tangents on the compiled backend, the complex step on the others, see
  :mod:`tsopt.integrate`).
- ``"fd"``: central finite differences in the scaled coordinates, all ``2 h`` perturbed
  designs in one batched solve. On the compiled backend every member is solved alone with its
  own steps, so the integration noise does *not* cancel: the step must be far above
  ``rtol``-level noise and far below the criterion's curvature scale (on the tether's Table 2
  problem the default step gives 1e-3..9e-2 relative errors, ``experiments/tss/README.md``);
  prefer ``"forward"``.

All return gradients with respect to the scaled vector ``u`` of :class:`tsopt.params.DesignSpace`
(``dpsi/du = dpsi/dp * (upper - lower)``), so every optimizer sees the same numbers. A criterion
with a final condition (:class:`tsopt.integrate.events.UntilEvent`, eq. 3) is evaluated at each
design's event by every method, and the gradient includes how the event time moves with the design.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from tsopt.criteria import AbstractCriterion
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate import BudgetSpent, ForwardSensitivity, SolvePath, Solver, get_gradient_method, simulate
from tsopt.params import DesignSpace

METHODS = ("adjoint", "backprop", "forward", "fd")


def check_sensitivity(method: str, solver: Solver) -> None:
    """The one place a sensitivity setting is checked (configs, problems, value_and_grad).

    Raises:
        ValueError: naming the method and what is allowed, or why the solver cannot run it.
    """
    if method not in METHODS:
        raise ValueError(f"sensitivity method '{method}' is unknown; allowed: {list(METHODS)}")
    if method != "fd":
        get_gradient_method(method, solver)  # backprop / adjoint need torchdiffeq


@dataclass
class Evaluation:
    """Values (and gradients) of a batch of designs.

    Attributes:
        psi: ``(B,)`` criterion (NaN where failed).
        grad: ``(B, h)`` gradient with respect to the scaled design, or ``None``.
        failed: ``(B,)`` bool. reasons: per design, ``""`` where it succeeded.
        n_simulations: designs simulated (perturbed copies for ``fd`` included).
        path: what the solve ran (:class:`tsopt.integrate.SolvePath`).
        member_failed, member_reasons: per simulated member (``n_simulations`` of them: the
            perturbed copies of ``fd`` too), where they differ from ``failed`` / ``reasons``;
            what a problem counts in ``n_failed`` (:attr:`solved_failed`).
    """

    psi: np.ndarray
    grad: np.ndarray | None
    failed: np.ndarray
    reasons: list[str]
    n_simulations: int
    path: SolvePath | None = None
    member_failed: np.ndarray | None = None
    member_reasons: list[str] | None = None

    @property
    def solved_failed(self) -> np.ndarray:
        """Failure per simulated member: every failed solve counts, a perturbed copy's too."""
        return self.failed if self.member_failed is None else self.member_failed

    @property
    def solved_reasons(self) -> list[str]:
        return self.reasons if self.member_reasons is None else self.member_reasons


def full_params(space: DesignSpace, u) -> dict[str, torch.Tensor]:
    """Overrides for every design parameter: free ones from ``u``, frozen ones nominal."""
    out = {k: p.nominal for k, p in space.frozen.items()}
    out.update(space.from_unit(u))
    return out


def _as_batch(u) -> np.ndarray:
    u = np.asarray(u, dtype=np.float64)
    return u[None] if u.ndim == 1 else u


def value_and_grad(
    system: AbstractSystem,
    criterion: AbstractCriterion,
    space: DesignSpace,
    u,
    solver: Solver | None = None,
    method: str = "forward",
    fd_step: float = 1e-4,
) -> Evaluation:
    """psi and d psi / d u for a batch of scaled designs ``u`` ``(B, h)`` (or one ``(h,)``).

    Raises:
        ValueError: for an unknown method, or backprop/adjoint with the scipy backend.
    """
    solver = solver or Solver()
    check_sensitivity(method, solver)
    U = _as_batch(u)
    B, h = U.shape
    scale = space.scale()
    if method == "forward":
        tr = simulate(system, criterion, full_params(space, U), solver=solver, sensitivity=ForwardSensitivity(space.names))
        grad = torch.stack([tr.dpsi[k] for k in space.names], dim=-1).cpu().numpy() * scale
        return Evaluation(tr.psi.cpu().numpy(), grad, tr.failed.cpu().numpy(), tr.reasons, B, tr.path)
    if method == "fd":
        eye = np.eye(h) * float(fd_step)
        pert = np.concatenate([U, (U[:, None, :] + eye).reshape(-1, h), (U[:, None, :] - eye).reshape(-1, h)])
        tr = simulate(system, criterion, full_params(space, pert), solver=solver)
        psi = tr.psi.cpu().numpy()
        plus, minus = psi[B : B + B * h].reshape(B, h), psi[B + B * h :].reshape(B, h)
        grad = (plus - minus) / (2.0 * float(fd_step))
        failed = tr.failed.cpu().numpy()
        bad = failed[:B] | ~np.isfinite(grad).all(-1)
        reasons = [r or ("a finite-difference neighbour failed" if b else "") for r, b in zip(tr.reasons[:B], bad)]
        return Evaluation(np.where(bad, np.nan, psi[:B]), grad, bad, reasons, len(pert), dataclasses.replace(tr.path, gradient="fd"),
                          member_failed=failed, member_reasons=list(tr.reasons))
    ut = torch.tensor(U, requires_grad=True)
    tr = simulate(system, criterion, full_params(space, ut), solver=solver, sensitivity=method)
    ok = ~tr.failed
    psi = tr.psi
    if bool(ok.any()):
        try:
            with tr.backward_budget():  # the adjoint re-integrates: its own max_wall_s
                (g,) = torch.autograd.grad(psi[ok].sum(), ut, allow_unused=True)
        except BudgetSpent:
            reason = (f"torchdiffeq {solver.method}: wall-time budget spent in the adjoint's backward pass "
                      f"(solver.max_wall_s={solver.max_wall_s})")
            return Evaluation(np.full(B, np.nan), np.full((B, h), np.nan), np.ones(B, dtype=bool),
                              [r or reason for r in tr.reasons], B, tr.path)  # a member's own failure keeps its reason
        grad = (g if g is not None else torch.zeros_like(ut)).detach().cpu().numpy()
    else:
        grad = np.full((B, h), np.nan)
    return Evaluation(psi.detach().cpu().numpy(), grad, tr.failed.cpu().numpy(), tr.reasons, B, tr.path)
