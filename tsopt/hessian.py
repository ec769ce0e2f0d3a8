"""Hessian-vector products ``H(u) v`` of a criterion psi in the scaled design coordinates.

:func:`hessian_vector_product` with ``method``:

- ``"second_order"`` (default): directional second-order forward sensitivities, the
  sensitivities of the sensitivities. The first-order system ``[x, q, S, S_q]`` (the state,
  the criterion's integrals and their derivatives with respect to every free design variable
  ``u_j``) is differentiated once more along the direction ``v``: ``W_j = d S_j / du . v``
  is integrated with it, in the same solve and under the same error control, so the product is
  as accurate as the state. Its right-hand side is the complex step *over* the traced model's
  forward-mode code (:attr:`tsopt.integrate.trace.TracedModel.jvp_source`): that code is
  straight-line real arithmetic of complex-analytic ops, so ``Im jvp(z + i eps dz) / eps`` is
  its exact directional derivative. (A complex step over the *complex-step* forward
  sensitivities, ``Im grad(u + i h v) / h``, is not: the inner step already uses the
  imaginary part (``ForwardSensitivity`` builds its complex parameters from real ones), and
  nesting two steps needs multicomplex numbers, whose evaluation through their idempotent form
  (two complex numbers) recovers the mixed term from a difference of real parts that differ
  by ``O(h^2)``: lost to rounding for the step sizes that make the complex step exact.) The
  design-only pieces (the prepared parameters, the initial state and the terminal part ``G``)
  get their second derivatives by double backward in torch. On the compiled backend each
  direction is a batch member of one compiled solve (a second-order kernel per model, built
  and cached like the forward one); on the scipy backend the same code runs in numpy over the
  batch. Needs a model that traces (:mod:`tsopt.integrate.trace`).
- ``"reverse"``: reverse over reverse, a double backward (``create_graph=True``) through
  torchdiffeq's backprop graph; any torch model, ``solver.backend="torchdiffeq"`` only.
- ``"fd"``: central differences of forward-sensitivity gradients, ``(g(u + d v) - g(u - d v)) / 2d``,
  all ``2 k`` gradients one batched solve: not exact (step and integration noise), the yardstick
  the exact methods are tested against.

Several directions are one solve: ``V`` ``(k, h)`` gives ``k`` products, each direction a
batch member (for ``h`` directions of the identity, the whole Hessian). Products are with
respect to ``u`` of :class:`tsopt.params.DesignSpace`: ``H_u = diag(s) H_p diag(s)`` with
``s = upper - lower`` (the map ``p(u)`` is affine, so it adds no second-order term).
Measured accuracy and cost: ``experiments/benchmarks/README.md``, section 6.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import torch

from tsopt.criteria import AbstractCriterion, NonSmoothCriterion
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate import COMPLEX_STEP, Solver, UntilEvent, simulate
from tsopt.integrate import compiled as _compiled
from tsopt.integrate.backends import _deadline, _solve_scipy, _trace_cached, freeze, to_numpy
from tsopt.integrate.trace import TraceError
from tsopt.params import DesignSpace
from tsopt.sensitivity import full_params, value_and_grad

METHODS = ("auto", "second_order", "reverse", "fd")


@dataclass
class HessianVectorProducts:
    """Products ``H(u_b) v_b`` of a batch of (design, direction) pairs.

    Attributes:
        psi: ``(k,)`` criterion at each design (NaN where failed).
        grad: ``(k, h)`` d psi / du at each design.
        hv: ``(k, h)`` the products, d/du (d psi / du . v_b) at ``u_b`` (NaN where failed).
        failed: ``(k,)`` bool. reasons: per member, ``""`` where it succeeded.
        n_simulations: batch members simulated (``2 k`` for ``fd``).
    """

    psi: np.ndarray
    grad: np.ndarray
    hv: np.ndarray
    failed: np.ndarray
    reasons: list[str]
    n_simulations: int


def check_hessian(method: str, solver: Solver) -> None:
    """Raise a ValueError naming ``method`` and what is allowed, or why ``solver`` cannot run it."""
    if method == "auto":
        return
    if method not in METHODS:
        raise ValueError(f"Hessian-vector product method '{method}' is unknown; allowed: {list(METHODS)}")
    if method == "reverse" and solver.backend != "torchdiffeq":
        raise ValueError(f"hessian method 'reverse' differentiates through torchdiffeq and needs "
                         f"solver.backend='torchdiffeq' (got '{solver.backend}'); use 'second_order'")
    if method == "second_order" and solver.backend == "torchdiffeq":
        raise ValueError("hessian method 'second_order' runs on the compiled or scipy backend "
                         "(solver.backend auto, numba or scipy); with torchdiffeq use 'reverse'")


def _pairs(u, V) -> tuple[np.ndarray, np.ndarray]:
    V = np.atleast_2d(np.asarray(V, dtype=np.float64))
    U = np.atleast_2d(np.asarray(u, dtype=np.float64))
    U, V = np.broadcast_arrays(U, V)
    return np.ascontiguousarray(U), np.ascontiguousarray(V)


def hessian_vector_product(
    system: AbstractSystem,
    criterion: AbstractCriterion,
    space: DesignSpace,
    u,
    V,
    solver: Solver | None = None,
    method: str = "second_order",
    fd_step: float = 1e-4,
) -> HessianVectorProducts:
    """``H(u) v`` of psi for designs ``u`` ``(h,)`` or ``(k, h)`` and directions ``V`` ``(h,)``
    or ``(k, h)`` (broadcast against each other), all in one batched solve.

    Args:
        system, criterion, space: the problem (psi of eq. (6) over the free parameters).
        u: scaled design(s). V: direction(s) in scaled coordinates.
        solver: integrator settings (``second_order``, ``fd``: compiled or scipy backend;
            ``reverse``: torchdiffeq).
        method: ``"second_order"``, ``"reverse"`` or ``"fd"`` (see the module docstring), or
            ``"auto"`` (:func:`resolve`).
        fd_step: the step along ``v`` for ``"fd"`` (scaled units).

    Returns:
        :class:`HessianVectorProducts` (value, gradient and product per member).

    Raises:
        ValueError: for an unknown method, one the backend cannot run, or (``second_order``)
            a model that does not trace into forward-mode code.
    """
    solver = solver or Solver()
    check_hessian(method, solver)
    if method == "auto":
        method = resolve(system, criterion, space, solver)
    U, V = _pairs(u, V)
    if U.shape[1] != space.dim:
        raise ValueError(f"designs of shape {U.shape} for the {space.dim} free parameters {space.names}")
    if method == "fd":
        return _fd(system, criterion, space, U, V, solver, fd_step)
    if method == "reverse":
        if isinstance(criterion, UntilEvent):
            raise ValueError("hessian method 'reverse' under a final condition (eq. 3) would drop the event time's "
                             "second-order terms (its correction is first order in t_end); use method='fd'")
        return _reverse(system, criterion, space, U, V, solver)
    return _second_order(system, criterion, space, U, V, solver)


def resolve(system, criterion, space, solver: Solver) -> str:
    """What ``method="auto"`` runs: ``"fd"`` for a criterion with a final condition (eq. 3) or a
    non-smooth one, ``"reverse"`` on torchdiffeq, else ``"second_order"`` where the model traces
    into forward-mode code, else ``"fd"``."""
    if isinstance(criterion, (UntilEvent, NonSmoothCriterion)):
        return "fd"
    if solver.backend == "torchdiffeq":
        return "reverse"
    criterion.bind(system)
    pp = system.prepare(system.values(full_params(space, space.start()[None])))
    try:
        traced = _trace_cached(system, criterion, {k: v.detach() if isinstance(v, torch.Tensor) else v
                                                    for k, v in pp.items()})
    except TraceError:
        return "fd"
    return "second_order" if traced.jvp_source is not None else "fd"


def hessian(system, criterion, space, u, solver=None, method="second_order", fd_step=1e-4) -> np.ndarray:
    """The full ``(h, h)`` Hessian at one design ``u``: the ``h`` products with the unit vectors,
    one batched solve (symmetrized: the exact methods agree with their transpose to solver
    accuracy, ``fd`` to its step error)."""
    out = hessian_vector_product(system, criterion, space, u, np.eye(space.dim), solver, method, fd_step)
    if out.failed.any():
        raise ValueError(f"hessian: the simulation failed: {next(r for r in out.reasons if r)}")
    return 0.5 * (out.hv + out.hv.T)


# -- central differences of gradients ----------------------------------------------------------


def _fd(system, criterion, space, U, V, solver, step) -> HessianVectorProducts:
    k = len(U)
    ev = value_and_grad(system, criterion, space, np.concatenate([U, U + step * V, U - step * V]), solver, "forward")
    g = ev.grad
    hv = (g[k : 2 * k] - g[2 * k :]) / (2.0 * step)
    failed = ev.failed[:k] | ev.failed[k : 2 * k] | ev.failed[2 * k :]
    reasons = [r or ("a finite-difference neighbour failed" if f else "") for r, f in zip(ev.reasons[:k], failed)]
    hv = np.where(failed[:, None], np.nan, hv)
    return HessianVectorProducts(ev.psi[:k], g[:k], hv, failed, reasons, 3 * k)


# -- reverse over reverse ----------------------------------------------------------------------


def _reverse(system, criterion, space, U, V, solver) -> HessianVectorProducts:
    ut = torch.tensor(U, requires_grad=True)
    tr = simulate(system, criterion, full_params(space, ut), solver=solver, sensitivity="backprop")
    ok = ~tr.failed
    k, h = U.shape
    if not bool(ok.any()):
        nan = np.full((k, h), np.nan)
        return HessianVectorProducts(tr.psi.detach().numpy(), nan, nan, tr.failed.numpy(), tr.reasons, k)
    (g,) = torch.autograd.grad(tr.psi[ok].sum(), ut, create_graph=True)
    # members are independent, so one backward of sum_b g_b . v_b gives every H_b v_b
    (hv,) = torch.autograd.grad((g * torch.as_tensor(V)).sum(), ut, allow_unused=True, materialize_grads=True)
    failed = tr.failed.numpy()
    hv = np.where(failed[:, None], np.nan, hv.detach().numpy())
    return HessianVectorProducts(tr.psi.detach().numpy(), g.detach().numpy(), hv, failed, tr.reasons, k)


# -- directional second-order forward sensitivities ---------------------------------------------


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

    def __init__(self, system, space, U, V):
        k, h = U.shape
        self.ut = torch.tensor(U, requires_grad=True)
        self.V = torch.as_tensor(V)
        pp = system.prepare(system.values(full_params(space, self.ut)))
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


#: the right-hand side of the second-order kernels, appended to the kernel template
_SOFWD = '''
@numba.njit(cache=True)
def sofwd(t, s, pc, out):
    """[x, q, S, S_q, W, W_q]': the complex step along v over the traced forward-mode code."""
    h = pc.shape[0] - 1
    npar = pc.shape[1] - h
    m1 = N + NF
    M1 = m1 * (1 + h)
    z = np.empty(M1, dtype=np.complex128)
    g = np.empty(M1, dtype=np.complex128)
    for i in range(N):
        sv = 0.0
        for j in range(h):
            sv += pc[0, npar + j].real * s[m1 + j * N + i]
        z[i] = complex(s[i], COMPLEX_STEP * sv)
    for i in range(NF):
        z[N + i] = s[N + i]
    for i in range(M1 - m1):
        z[m1 + i] = complex(s[m1 + i], COMPLEX_STEP * s[M1 + i])
    jvp(t, z, pc, g)
    for i in range(M1):
        out[i] = g[i].real
    for i in range(M1 - m1):
        out[M1 + i] = g[m1 + i].imag / COMPLEX_STEP


f = sofwd
'''

_KERNELS: dict[str, object] = {}
_LOCK = threading.Lock()


def _kernel(traced):
    """The compiled second-order batch solver of a traced model (the DOP853 template of
    :mod:`tsopt.integrate.compiled` bound to ``f = sofwd``), written to the same kernel cache
    and compiled once per model and machine."""
    with _LOCK:
        if traced.digest not in _KERNELS:
            source = (
                f"# generated by tsopt.hessian: {traced.digest} second_order\n"
                f"import numba\n{traced.source}\n\n{traced.jvp_source}\n\n\n"
                "jvp = numba.njit(cache=True, error_model='numpy')(jvp)\n\n"
                f"N = {traced.n}\nNF = {traced.nf}\n"
                "ext = numba.njit(cache=True)(ext)\nvalid = numba.njit(cache=True)(valid)\n\n"
                f"{_compiled._template()}\n{_SOFWD}"
            )
            _KERNELS[traced.digest] = _compiled.import_generated(source, "tsopt_hessian_").solve_batch
        return _KERNELS[traced.digest]


class _NumpySecondOrder:
    """The same right-hand side as ``sofwd`` in numpy, vectorized over the batch (the traced
    scalar code indexes ``s[i]``, ``p[0, i]``: with arrays ``(m, k)`` and ``(1 + h, n_p, k)``
    every statement is one array operation), for the scipy backend."""

    def __init__(self, traced, rows, system, p_real, counter):
        namespace: dict = {"np": np}
        exec(traced.jvp_source, namespace)  # noqa: S102 - code generated by tsopt.integrate.trace
        self.jvp = namespace["jvp"]
        k, h1, cols = rows.shape
        self.h = h1 - 1
        self.pc = np.ascontiguousarray(rows.transpose(1, 2, 0))  # (1 + h, n_p + h, k)
        self.v = rows[:, 0, cols - self.h :].real  # (k, h)
        self.n, self.nf = traced.n, traced.nf
        self.system, self.p_real, self.counter = system, p_real, counter

    def forward(self, t, s):
        self.counter[0] += 1
        n, nf, h = self.n, self.nf, self.h
        m1 = n + nf
        M1 = m1 * (1 + h)
        k = s.shape[0]
        S = s[:, m1 : m1 + h * n].reshape(k, h, n)
        z = np.empty((M1, k), dtype=np.complex128)
        z[:n] = (s[:, :n] + 1j * COMPLEX_STEP * np.einsum("kh,khn->kn", self.v, S)).T
        z[n:m1] = s[:, n:m1].T
        z[m1:] = (s[:, m1:M1] + 1j * COMPLEX_STEP * s[:, M1:]).T
        g = np.empty((M1, k), dtype=np.complex128)
        self.jvp(t, z, self.pc, g)
        out = np.concatenate([g.real, g[m1:].imag / COMPLEX_STEP]).T
        return freeze(np, out, self.system.valid(s[:, :n], self.p_real))


def _second_order(system, criterion, space, U, V, solver) -> HessianVectorProducts:
    if isinstance(criterion, (UntilEvent, NonSmoothCriterion)):
        raise ValueError(f"hessian method 'second_order' integrates to system.t_end and differentiates a smooth "
                         f"criterion; {type(criterion).__name__} is not one (a final condition, or no derivative): "
                         "use method='fd' (central differences of its gradients)")
    k, h = U.shape
    criterion.bind(system)
    n, nf = system.n_state, criterion.n_integrands
    d = _Design(system, space, U, V)
    try:
        traced = _trace_cached(system, criterion, d.prepared)
    except TraceError as err:
        raise ValueError(f"hessian method 'second_order' needs a model that traces ({err}); use method='fd', "
                         "or 'reverse' with solver.backend='torchdiffeq'") from None
    if traced.jvp_source is None:
        raise ValueError("hessian method 'second_order': the model uses an op without a derivative rule; "
                         "use method='fd', or 'reverse' with solver.backend='torchdiffeq'")
    s0 = _state0(d, n, nf)
    rows = _rows(d, traced.keys)
    t = torch.tensor([0.0, float(system.t_end)], dtype=torch.float64)
    counter = [0]
    pv = d.p[:, [d.keys.index(key) for key in traced.keys]]
    if solver.backend in ("auto", "numba") and solver.method == "DOP853":
        out, status, nfev, _ = _kernel(traced)(
            np.ascontiguousarray(s0.numpy()), rows, np.ascontiguousarray(pv.numpy()),
            np.ascontiguousarray(t.numpy()), float(solver.rtol), float(solver.atol), int(solver.max_steps),
            _deadline(solver), s0.shape[1] if solver.control_tangents else n + nf,  # the components controlled
        )
        counter[0] += int(nfev.sum())
        end = torch.from_numpy(np.ascontiguousarray(out[:, -1]))
        reasons = [_compiled.REASONS.get(int(st), "").format(max_steps=solver.max_steps, max_wall_s=solver.max_wall_s)
                   for st in status]
    else:
        func = _NumpySecondOrder(traced, rows, system, to_numpy(d.prepared), counter)
        sol, reason = _solve_scipy(func, s0, t, solver)
        end = sol[-1]
        reasons = list(reason) if isinstance(reason, list) else [reason] * k
    return _assemble(system, criterion, space, d, end, reasons, n, nf)


def _assemble(system, criterion, space, d: _Design, end: torch.Tensor, reasons, n, nf) -> HessianVectorProducts:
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
    psi = criterion(float(system.t_end), xe, qe, system.prepare(system.values(full_params(space, ue))))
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
    return HessianVectorProducts(psi_np, grad_np, hv_np, failed, reasons, k)
