"""``simulate``: a system with its criterion integrated once, the one entry of the engine.

The criterion's integrand is appended to the state as extra components (quadrature), so ``psi``
and the trajectory come out of one solve; a leading batch dimension of designs is one solve for
all of them. :func:`simulate` turns its arguments into objects once: the gradient method
(:mod:`tsopt.integrate.sensitivities`), the backend (:func:`tsopt.integrate.backends.resolve`:
the compiled kernels, scipy or torchdiffeq), a final condition's event search
(:mod:`tsopt.integrate.events`) or a non-smooth criterion's output grid, and records in the
:class:`~tsopt.integrate.trajectory.Trajectory` what ran.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from tsopt.criteria import AbstractCriterion, AbstractFinalCondition, NonSmoothCriterion, UntilEvent
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate.events import solve_until
from tsopt.integrate.sensitivities import AbstractGradientMethod, get_gradient_method
from tsopt.integrate.solver import Solver
from tsopt.integrate.trajectory import Trajectory, solve


class _NullCriterion(AbstractCriterion):
    pass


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
        system: the model; its design parameters' values and constants are used where
            ``params`` has none.
        criterion: psi of eq. (6); ``None`` integrates the state only (psi = 0).
        params: ``{name: tensor}`` overrides of design parameters or constants, each 0-d or
            ``(B,)`` (a batch of designs, or of scenarios).
        t_eval: output times (s), increasing, from 0 to ``t_end``; default ``[0, t_end]``.
        solver: integrator settings (default :class:`Solver()`).
        sensitivity: the gradient method: ``None`` (values only), ``"backprop"``, ``"adjoint"``,
            ``"forward"``, or an object of :mod:`tsopt.integrate.sensitivities`.
        wrt: parameter names for ``sensitivity="forward"``; default: those whose values
            require grad (the free parameters of a :class:`~tsopt.params.DesignSpace`).
        final_condition: end each member's simulation at the root of ``H_end(t, x, p)``, eq. (3),
            instead of at ``system.t_end`` (which becomes the horizon of the search), with psi
            evaluated there and its gradient including ``d t_end / d p``; a criterion wrapped in
            :class:`~tsopt.criteria.UntilEvent` brings its own. See :mod:`tsopt.integrate.events`
            for the outputs (``t_end``, ``x_end``, ``event``).

    With ``sensitivity`` set, ``psi`` is connected to the design parameters that require grad
    (the module's own :class:`~tsopt.params.BoundedParameter` s, or overrides), whatever the
    method: ``simulate(model, criterion, sensitivity="forward").psi.sum().backward()`` leaves
    d psi / d c in ``model.c.grad``.

    Returns:
        A :class:`Trajectory` (``path`` says which backend, kernel, tangents and method ran). A
        failed design (non-finite state, state outside the model's domain, solver failure) has
        ``failed=True``, ``psi=NaN`` and a reason; it never raises.

    Raises:
        ValueError: for settings that cannot run as asked (the message names the setting).
    """
    solver = solver or Solver()
    criterion = criterion if criterion is not None else _NullCriterion()
    if isinstance(criterion, UntilEvent):
        if final_condition is not None:
            raise ValueError("simulate: the criterion is an UntilEvent with its own final condition; do not give "
                             "final_condition= as well")
        criterion, final_condition = criterion.criterion, criterion.condition
    if final_condition is not None:
        method = get_gradient_method(sensitivity, solver, wrt)
        return solve_until(system, criterion, final_condition, params, t_eval, solver, method)
    if isinstance(criterion, NonSmoothCriterion):
        return _simulate_nonsmooth(system, criterion, params, t_eval, solver, sensitivity)
    return solve(system, criterion, params, t_eval, solver, get_gradient_method(sensitivity, solver, wrt))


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
