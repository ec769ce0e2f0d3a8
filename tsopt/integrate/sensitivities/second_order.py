"""Directional second-order forward sensitivities: Hessian-vector products in one solve.

The first-order system ``[x, q, S, S_q]`` (the state, the criterion's integrals and their
derivatives with respect to every free design variable ``u_j``) is differentiated once more along
a direction ``v``: ``W_j = d S_j / du . v`` is integrated with it, in the same solve and under the
same error control, so the product is as accurate as the state. Its right-hand side is the complex
step *over* the traced model's forward-mode code (:attr:`tsopt.integrate.trace.TracedModel.jvp_source`):
that code is straight-line real arithmetic of complex-analytic ops, so ``Im jvp(z + i eps dz) /
eps`` is its exact directional derivative. (A complex step over the *complex-step* forward
sensitivities, ``Im grad(u + i h v) / h``, is not: the inner step already uses the imaginary part,
and nesting two steps needs multicomplex numbers, whose evaluation through their idempotent form
recovers the mixed term from a difference of real parts that differ by ``O(h^2)``: lost to
rounding for the step sizes that make the complex step exact.) The design-only pieces (the
prepared parameters, the initial state and the terminal part ``G``) get their second derivatives
by double backward in torch. Each direction is a batch member of one solve on the backend
:func:`tsopt.integrate.backends.resolve` picks for ``kind="second_order"`` (the compiled DOP853's
second-order kernel, or scipy over the same generated code in numpy).

The scaled-coordinates interface (finite differences and reverse over reverse beside it) is
:func:`tsopt.optim.hessian.hessian_vector_product`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from tsopt.integrate.backends import TraceError, resolve, traced
from tsopt.integrate.ode import COMPLEX_STEP, Budget, SolvePath, Task
from tsopt.integrate.solver import Solver

#: ``params_of(u) -> {name: tensor}``: the parameter overrides of the designs ``u`` ``(k, h)``
#: (a tensor that requires grad): the free parameters from ``u``, the frozen ones nominal.
ParamsOf = Callable[[torch.Tensor], dict]


@dataclass
class SecondOrder:
    """psi ``(k,)``, its gradient ``(k, h)`` and the products ``H v`` ``(k, h)`` with respect to
    ``u`` of a batch of (design, direction) pairs; ``failed`` ``(k,)``, a reason per member and
    the path that ran."""

    psi: np.ndarray
    grad: np.ndarray
    hv: np.ndarray
    failed: np.ndarray
    reasons: list[str]
    path: SolvePath


def _stack(values: list[torch.Tensor], k: int) -> torch.Tensor:
    return torch.stack([torch.as_tensor(v, dtype=torch.float64).expand(k) for v in values], dim=-1)


def _first_and_directional(out: torch.Tensor, ut: torch.Tensor, V: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``J = d out / du`` ``(k, m, h)`` and its directional derivative ``dJ/du . v`` ``(k, m, h)``
    of ``out(u)`` ``(k, m)``, member by member (members are independent: the gradient of a sum
    over the batch is each member's gradient). By symmetry of second derivatives
    ``d/du_j (J v) = (dJ/du . v)_j``: two backward passes per output component."""
    k, m = out.shape
    J = torch.zeros(k, m, ut.shape[1], dtype=torch.float64)
    DJ = torch.zeros_like(J)
    for i in range(m):
        if not out.requires_grad:
            break
        (g,) = torch.autograd.grad(out[:, i].sum(), ut, create_graph=True, allow_unused=True, materialize_grads=True)
        J[:, i] = g.detach()
        jv = (g * V).sum()
        if jv.requires_grad:
            (dg,) = torch.autograd.grad(jv, ut, retain_graph=True, allow_unused=True, materialize_grads=True)
            DJ[:, i] = dg
    return J, DJ


class _Design:
    """The design-only pieces of one second-order solve: prepared parameters, initial state
    and their first and directional second derivatives with respect to ``u``."""

    def __init__(self, system, params_of: ParamsOf, U, V):
        k, h = U.shape
        self.ut = torch.tensor(U, requires_grad=True)
        self.V = torch.as_tensor(V)
        self.values = system.values(params_of(self.ut))
        pp = system.prepare(self.values)
        self.keys = [key for key, v in pp.items() if isinstance(v, torch.Tensor) and v.ndim <= 1]
        self.prepared = {key: v.detach() if isinstance(v, torch.Tensor) else v for key, v in pp.items()}
        packed = _stack([pp[key] for key in self.keys], k) if self.keys else torch.zeros(k, 0, dtype=torch.float64)
        self.p, (self.Jp, self.DJp) = packed.detach(), _first_and_directional(packed, self.ut, self.V)
        x0 = system.initial_state(pp).expand(k, system.n_state)
        self.x0, (self.Jx, self.DJx) = x0.detach(), _first_and_directional(x0, self.ut, self.V)


def _state0(d: _Design, n: int, nf: int) -> torch.Tensor:
    """``[x, q, S, S_q, W, W_q]`` at t = 0, ``(k, (n + nf)(1 + 2 h))``."""
    k, h = d.ut.shape
    z = torch.zeros(k, h * nf, dtype=torch.float64)
    S0 = d.Jx.transpose(1, 2).reshape(k, h * n)  # S_j = dx0 / du_j
    W0 = d.DJx.transpose(1, 2).reshape(k, h * n)
    return torch.cat([d.x0, torch.zeros(k, nf, dtype=torch.float64), S0, z, W0, z], dim=-1)


def _rows(d: _Design, keys: list[str]) -> np.ndarray:
    """Complex parameter rows ``(k, 1 + h, n_p + h)`` of the second-order right-hand side: row 0
    the values ``+ i eps dp/du . v`` and, after the ``n_p`` parameters, ``v``; row ``1 + j`` the
    tangent ``dp/du_j + i eps d/du (dp/du_j) . v``."""
    order = [d.keys.index(key) for key in keys]
    p, Jp, DJp = d.p[:, order], d.Jp[:, order], d.DJp[:, order]
    k, h = d.ut.shape
    rows = np.zeros((k, 1 + h, len(keys) + h), dtype=np.complex128)
    rows[:, 0, : len(keys)] = (p + 1j * COMPLEX_STEP * torch.einsum("kmh,kh->km", Jp, d.V)).numpy()
    rows[:, 0, len(keys) :] = d.V.numpy()
    rows[:, 1:, : len(keys)] = (Jp + 1j * COMPLEX_STEP * DJp).transpose(1, 2).numpy()
    return rows


def solve_second_order(system, criterion, params_of: ParamsOf, U: np.ndarray, V: np.ndarray, solver: Solver) -> SecondOrder:
    """psi, d psi / du and ``H(u_b) v_b`` of the designs ``U`` ``(k, h)`` along ``V`` ``(k, h)``.

    Args:
        system, criterion: the model and its (bound) smooth criterion, integrated to ``t_end``.
        params_of: the overrides of designs ``u`` (see :data:`ParamsOf`).
        U, V: designs and directions in the coordinates ``params_of`` reads.
        solver: the settings (the compiled or the scipy backend).

    Raises:
        ValueError: for a model that does not trace into forward-mode code.
    """
    k, h = U.shape
    criterion.bind(system)
    n, nf = system.n_state, criterion.n_integrands
    d = _Design(system, params_of, U, V)
    try:
        tm = traced(system, criterion, d.values, d.prepared)
    except TraceError as err:
        raise ValueError(f"hessian method 'second_order' needs a model that traces ({err}); use method='fd', "
                         "or 'reverse' with solver.backend='torchdiffeq'") from None
    if tm.jvp_source is None:
        raise ValueError("hessian method 'second_order': the model uses an op without a derivative rule; "
                         "use method='fd', or 'reverse' with solver.backend='torchdiffeq'")
    backend = resolve(solver, system, criterion, d.values, d.prepared, kind="second_order")
    s0 = _state0(d, n, nf)
    t = torch.tensor([0.0, float(system.t_end)], dtype=torch.float64)
    counter = [0]
    task = Task(system, criterion, s0, t, d.prepared, d.prepared, Budget(solver), counter, kind="second_order", h=h,
                rows=_rows(d, tm.keys))
    outcome = backend.solve(task)
    end = outcome.out[-1]
    return _assemble(system, criterion, params_of, d, end, list(outcome.reasons), n, nf,
                     SolvePath(**{**outcome.path.to_dict(), "gradient": "second_order"}))


def _assemble(system, criterion, params_of, d: _Design, end: torch.Tensor, reasons, n, nf, path) -> SecondOrder:
    """psi, its gradient and the products from the final extended state ``(k, M)``: the
    integrals' parts are read off, the terminal part ``G(x_end, p(u))`` is differentiated twice
    in torch."""
    k, h = d.ut.shape
    m1 = n + nf
    M1 = m1 * (1 + h)
    x, q = end[:, :n], end[:, n:m1]
    S = end[:, m1 : m1 + h * n].reshape(k, h, n)
    Sq = end[:, m1 + h * n : M1].reshape(k, h, nf)
    W = end[:, M1 : M1 + h * n].reshape(k, h, n)
    Wq = end[:, M1 + h * n :].reshape(k, h, nf)
    xe, qe = x.clone().requires_grad_(True), q.clone().requires_grad_(True)
    ue = torch.tensor(d.ut.detach().numpy(), requires_grad=True)
    psi = criterion(float(system.t_end), xe, qe, system.prepare(system.values(params_of(ue))))
    psi = torch.as_tensor(psi).expand(k)
    leaves = [xe, qe, ue]
    gx, gq, gu = torch.autograd.grad(psi.sum(), leaves, create_graph=True, allow_unused=True, materialize_grads=True)
    grad = torch.einsum("kn,khn->kh", gx, S) + torch.einsum("kn,khn->kh", gq, Sq) + gu
    # d/du_j psi along v: the second derivative of psi(x, q, u) between (S v, S_q v, v) and
    # (S_j, S_q,j, e_j), plus the first derivative times the second-order sensitivities
    V = d.V
    along = (gx * torch.einsum("kh,khn->kn", V, S)).sum() + (gq * torch.einsum("kh,khn->kn", V, Sq)).sum() + (gu * V).sum()
    if along.requires_grad:
        hx, hq, hu = torch.autograd.grad(along, leaves, allow_unused=True, materialize_grads=True)
    else:
        hx, hq, hu = torch.zeros_like(xe), torch.zeros_like(qe), torch.zeros_like(ue)
    hv = (torch.einsum("kn,khn->kh", hx, S) + torch.einsum("kn,khn->kh", hq, Sq) + hu
          + torch.einsum("kn,khn->kh", gx.detach(), W) + torch.einsum("kn,khn->kh", gq.detach(), Wq))
    psi_np, grad_np, hv_np = psi.detach().numpy().copy(), grad.detach().numpy(), hv.detach().numpy()
    failed = ~(np.isfinite(end.numpy()).all(-1) & np.isfinite(psi_np))
    valid = system.valid(x, d.prepared)
    if valid is not None:
        for b in np.nonzero(~valid.numpy() & ~failed)[0]:
            reasons[b] = system.invalid_reason
        failed |= ~valid.numpy()
    reasons = [(r or "non-finite state or criterion") if fl else "" for r, fl in zip(reasons, failed)]
    psi_np[failed] = np.nan
    hv_np[failed] = np.nan
    return SecondOrder(psi_np, grad_np, hv_np, failed, reasons, path)
