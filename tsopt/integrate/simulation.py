"""Integration of a system with its criterion: the only caller of the integrators.

The criterion's integrand is appended to the state as extra components (quadrature), so
``psi`` and the trajectory come out of one solve. A leading batch dimension of designs is one
solve for all of them. The gradient method is an argument object (:mod:`tsopt.integrate.methods`,
:mod:`tsopt.integrate.forward`); the backends are in :mod:`tsopt.integrate.backends`: scipy
(``solve_ivp``; values and forward sensitivities; the right-hand side runs in numpy, see
:mod:`tsopt.dynamics.base`) and torchdiffeq (any of its methods, all gradient methods, any
device). On the CPU the scipy backend is the fast one (see ``experiments/benchmarks``); on a
GPU, or to differentiate through the solver, use torchdiffeq.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from tsopt.criteria import AbstractCriterion, NonSmoothCriterion
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate.events import AbstractFinalCondition, UntilEvent, simulate_until
from tsopt.integrate.methods import AbstractGradientMethod, get_gradient_method
from tsopt.integrate.solver import Solver


@dataclass
class Trajectory:
    """Result of :func:`simulate`.

    Attributes:
        t: output times ``(T,)`` (s).
        x: states ``(T, B, n)``.
        integrals: criterion integrals ``(T, B, n_F)``.
        psi: criterion ``(B,)`` (NaN where failed); carries autograd in backprop/adjoint mode.
        dpsi: ``{name: (B,)}`` forward sensitivities of psi (``sensitivity="forward"``).
        dx: ``{name: (T, B, n)}`` forward state sensitivities (``sensitivity="forward"``).
        failed: ``(B,)`` bool; ``reasons`` gives a message per failed design.
        params: the prepared parameters the solve used (real parts).
        nfev: right-hand-side evaluations (batched evaluations count once).
        t_end: under a final condition (eq. 3, :mod:`tsopt.integrate.events`), each member's
            end time ``(B,)`` (s): its event, or ``system.t_end`` where none was required.
        x_end: under a final condition, each member's state at ``t_end`` ``(B, n)``.
        dt_end: ``{name: (B,)}`` sensitivities of ``t_end`` (final condition, ``"forward"``).
        event: ``(B,)`` bool, under a final condition: the member ended at its event.
    """

    t: torch.Tensor
    x: torch.Tensor
    integrals: torch.Tensor
    psi: torch.Tensor
    failed: torch.Tensor
    reasons: list[str]
    params: dict[str, torch.Tensor]
    nfev: int = 0
    dpsi: dict[str, torch.Tensor] | None = None
    dx: dict[str, torch.Tensor] | None = None
    t_end: torch.Tensor | None = None
    x_end: torch.Tensor | None = None
    dt_end: dict[str, torch.Tensor] | None = None
    event: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        return self.x.shape[1]


class _NullCriterion(AbstractCriterion):
    pass


def _batch_size(p: Mapping[str, torch.Tensor]) -> int:
    shape = torch.broadcast_shapes(*(v.shape for v in p.values())) if p else ()
    if len(shape) > 1:
        raise ValueError(f"design parameters must be 0-d or (B,); got batch shape {tuple(shape)}")
    return shape[0] if shape else 1


def simulate(
    system: AbstractSystem,
    criterion: AbstractCriterion | None = None,
    params: Mapping[str, torch.Tensor] | None = None,
    *,
    t_eval: torch.Tensor | Sequence[float] | None = None,
    solver: Solver | None = None,
    sensitivity: str | AbstractGradientMethod | None = None,
    wrt: Sequence[str] = (),
    final_condition: AbstractFinalCondition | None = None,
) -> Trajectory:
    """Integrate ``system`` from its initial state to ``system.t_end`` with ``criterion``.

    Args:
        system: the model; its design parameters' values are used where ``params`` has none.
        criterion: psi of eq. (6); ``None`` integrates the state only (psi = 0).
        params: ``{name: tensor}`` overrides, each 0-d or ``(B,)`` (a batch of designs).
        t_eval: output times (s), increasing, from 0 to ``t_end``; default ``[0, t_end]``.
        solver: integrator settings (default :class:`Solver()`).
        sensitivity: the gradient method: ``None`` (values only), ``"backprop"``, ``"adjoint"``,
            ``"forward"``, or an object of :mod:`tsopt.integrate.methods`.
        wrt: parameter names for ``sensitivity="forward"``; default: those whose values
            require grad (the free parameters of a :class:`~tsopt.params.DesignSpace`).
        final_condition: end each member's simulation at the root of ``H_end(t, x, p)``, eq. (3),
            instead of at ``system.t_end`` (which becomes the horizon of the search), with psi
            evaluated there and its gradient including ``d t_end / d p``; a criterion wrapped in
            :class:`~tsopt.integrate.events.UntilEvent` brings its own. See
            :mod:`tsopt.integrate.events` for the outputs (``t_end``, ``x_end``, ``event``).

    With ``sensitivity`` set, ``psi`` is connected to the design parameters that require grad
    (the module's own :class:`~tsopt.params.BoundedParameter` s, or overrides), whatever the
    method: ``simulate(model, criterion, sensitivity="forward").psi.sum().backward()`` leaves
    d psi / d c in ``model.c.grad``.

    Returns:
        A :class:`Trajectory`. A failed design (non-finite state, state outside the model's
        domain, solver failure) has ``failed=True``, ``psi=NaN`` and a reason; it never raises.
    """
    solver = solver or Solver()
    criterion = criterion if criterion is not None else _NullCriterion()
    if isinstance(criterion, UntilEvent):
        if final_condition is not None:
            raise ValueError("simulate: the criterion is an UntilEvent with its own final condition; do not give "
                             "final_condition= as well")
        criterion, final_condition = criterion.criterion, criterion.condition
    if final_condition is not None:
        return simulate_until(system, criterion, final_condition, params, t_eval, solver, sensitivity, wrt)
    if isinstance(criterion, NonSmoothCriterion):
        return _simulate_nonsmooth(system, criterion, params, t_eval, solver, sensitivity)
    method = get_gradient_method(sensitivity, solver, wrt)
    criterion.bind(system)
    values = system.values(params)
    B = _batch_size(values)
    t_end = float(system.t_end)
    ref = next(iter(values.values())) if values else torch.zeros((), dtype=torch.float64)
    if t_eval is None:
        t = torch.tensor([0.0, t_end], dtype=torch.float64, device=ref.device)
    else:
        t = torch.as_tensor(t_eval, dtype=torch.float64, device=ref.device)
        if t.ndim != 1 or len(t) < 2 or not bool((t[1:] > t[:-1]).all()):
            raise ValueError("t_eval must be an increasing 1-d sequence of at least 2 times")
    counter = [0]
    sol = method.solve(system, criterion, values, B, t, t_eval is not None, solver, counter)
    t, x, q, psi, p_out, reason, dpsi, dx = sol.t, sol.x, sol.q, sol.psi, sol.params, sol.reason, sol.dpsi, sol.dx

    failed = ~torch.isfinite(x[-1]).all(-1) | ~torch.isfinite(psi.detach())
    if sol.member_reasons is not None:
        reasons = list(sol.member_reasons)
    else:
        reasons = list(reason) if isinstance(reason, list) else [reason] * B
    reasons = [r or "non-finite state or criterion" for r in reasons]
    alive = system.valid(x[-1].detach(), p_out)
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
        # to: the value is psi, d psi_b / d v = dpsi_b. So psi.backward() fills model.c.grad
        # (or an override's .grad) as backprop and the adjoint do.
        psi = psi.detach() + sum(
            (values[k] - values[k].detach()) * torch.where(failed, 0.0, g) for k, g in dpsi.items() if values[k].requires_grad
        )
    reasons = [r if bool(fl) else "" for r, fl in zip(reasons, failed.tolist())]
    return Trajectory(
        t=t, x=x, integrals=q, psi=psi, failed=failed, reasons=reasons, params=p_out,
        nfev=counter[0], dpsi=dpsi, dx=dx,
    )


def _simulate_nonsmooth(system, criterion, params, t_eval, solver, sensitivity) -> Trajectory:
    """A non-differentiable criterion: the state on the criterion's output grid (or ``t_eval``),
    psi from :meth:`~tsopt.criteria.NonSmoothCriterion.from_trajectory`; no gradient."""
    if sensitivity is not None:
        raise ValueError(f"{type(criterion).__name__} is not differentiable: simulate it with sensitivity=None, or "
                         f"take its smooth surrogate (criterion.surrogate()) for gradients")
    criterion.bind(system)
    t = t_eval if t_eval is not None else torch.linspace(0.0, float(system.t_end), criterion.grid, dtype=torch.float64)
    tr = simulate(system, None, params, t_eval=t, solver=solver)
    psi = criterion.from_trajectory(tr.t, tr.x)
    tr.psi = torch.where(tr.failed, torch.full_like(psi, float("nan")), psi)
    return tr
