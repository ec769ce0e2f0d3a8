"""Hessian-vector products ``H(u) v`` of a criterion psi in the scaled design coordinates.

:func:`hessian_vector_product` with ``method``:

- ``"second_order"`` (default): directional second-order forward sensitivities, the
  sensitivities of the sensitivities, integrated with the state in one solve
  (:mod:`tsopt.integrate.sensitivities.second_order`): exact to the solver's accuracy. Needs a
  model that traces (:mod:`tsopt.integrate.trace`); the compiled or the scipy backend.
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

from dataclasses import dataclass

import numpy as np
import torch

from tsopt.criteria import AbstractCriterion, NonSmoothCriterion, UntilEvent
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate import SolvePath, Solver, simulate
from tsopt.integrate.backends import TraceError, traced
from tsopt.integrate.sensitivities import solve_second_order
from tsopt.optim.gradients import full_params, value_and_grad
from tsopt.params import DesignSpace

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
        path: what the solve ran.
    """

    psi: np.ndarray
    grad: np.ndarray
    hv: np.ndarray
    failed: np.ndarray
    reasons: list[str]
    n_simulations: int
    path: SolvePath | None = None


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
    values = system.values(full_params(space, space.start()[None]))
    pp = system.prepare(values)
    try:
        tm = traced(system, criterion, values, {k: v.detach() if isinstance(v, torch.Tensor) else v for k, v in pp.items()})
    except TraceError:
        return "fd"
    return "second_order" if tm.jvp_source is not None else "fd"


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
    return HessianVectorProducts(ev.psi[:k], g[:k], hv, failed, reasons, 3 * k, ev.path)


# -- reverse over reverse ----------------------------------------------------------------------


def _reverse(system, criterion, space, U, V, solver) -> HessianVectorProducts:
    ut = torch.tensor(U, requires_grad=True)
    tr = simulate(system, criterion, full_params(space, ut), solver=solver, sensitivity="backprop")
    ok = ~tr.failed
    k, h = U.shape
    if not bool(ok.any()):
        nan = np.full((k, h), np.nan)
        return HessianVectorProducts(tr.psi.detach().numpy(), nan, nan, tr.failed.numpy(), tr.reasons, k, tr.path)
    (g,) = torch.autograd.grad(tr.psi[ok].sum(), ut, create_graph=True)
    # members are independent, so one backward of sum_b g_b . v_b gives every H_b v_b
    (hv,) = torch.autograd.grad((g * torch.as_tensor(V)).sum(), ut, allow_unused=True, materialize_grads=True)
    failed = tr.failed.numpy()
    hv = np.where(failed[:, None], np.nan, hv.detach().numpy())
    return HessianVectorProducts(tr.psi.detach().numpy(), g.detach().numpy(), hv, failed, tr.reasons, k, tr.path)


# -- directional second-order forward sensitivities ---------------------------------------------


def _second_order(system, criterion, space, U, V, solver) -> HessianVectorProducts:
    if isinstance(criterion, (UntilEvent, NonSmoothCriterion)):
        raise ValueError(f"hessian method 'second_order' integrates to system.t_end and differentiates a smooth "
                         f"criterion; {type(criterion).__name__} is not one (a final condition, or no derivative): "
                         "use method='fd' (central differences of its gradients)")
    out = solve_second_order(system, criterion, lambda u: full_params(space, u), U, V, solver)
    return HessianVectorProducts(out.psi, out.grad, out.hv, out.failed, out.reasons, len(U), out.path)


# -- the yardstick: Richardson-extrapolated central differences ------------------------------------


def central_hessian(system, criterion, space, u, solver: Solver | None = None, step: float = 2.5e-4) -> np.ndarray:
    """The ``(h, h)`` Hessian of psi at one design ``u`` by central differences of forward-sensitivity
    gradients, Richardson extrapolated: the yardstick the exact methods are checked against.

    Column ``j`` is ``(4 D(step / 2) - D(step)) / 3`` with ``D(d) = (g(u + d e_j) - g(u - d e_j)) / 2d``,
    which cancels the ``O(d^2)`` truncation term and leaves ``O(d^4)`` (on the pendulum's
    structural concept at 100 s the error falls 16x per halving, down to 2e-11 at the default
    step); all ``4 h`` gradients are one batched solve. The result is symmetrized. Give it a
    tight ``solver`` (e.g. rtol 1e-12): integration noise is amplified by ``1 / step``.

    Args:
        system, criterion, space: the problem (psi of eq. (6) over the free parameters).
        u: ``(h,)`` the scaled design. solver: integrator settings (default ``Solver()``).
        step: the coarse step in scaled units (``step / 2`` the fine one).

    Returns:
        ``(h, h)`` d^2 psi / du^2 in scaled coordinates (numpy).

    Raises:
        ValueError: for a design of the wrong shape, or when a simulation of the stencil failed.
    """
    u = np.asarray(u, dtype=np.float64)
    h = space.dim
    if u.shape != (h,):
        raise ValueError(f"central_hessian: one design of shape ({h},) for {space.names}; got shape {u.shape}")
    E = np.eye(h)
    U = np.concatenate([u + step * E, u - step * E, u + step / 2 * E, u - step / 2 * E])
    ev = value_and_grad(system, criterion, space, U, solver or Solver(), "forward")
    if np.any(ev.failed):
        raise ValueError(f"central_hessian: a simulation of the stencil failed: {next(r for r in ev.reasons if r)}")
    g = ev.grad
    coarse, fine = (g[:h] - g[h : 2 * h]).T / (2 * step), (g[2 * h : 3 * h] - g[3 * h :]).T / step
    H = (4 * fine - coarse) / 3
    return 0.5 * (H + H.T)
