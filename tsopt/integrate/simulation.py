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
from tsopt.integrate.ode import check_memory, solve_bytes
from tsopt.integrate.sensitivities import AbstractGradientMethod, ForwardSensitivity, get_gradient_method
from tsopt.integrate.solver import Solver
from tsopt.integrate.trajectory import Trajectory, solve
from tsopt.params import design_parameters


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
        params: ``{name: value}`` overrides of design parameters or constants, each one value
            (0-d) or ``B`` values (``(B,)``: a batch of designs, or of scenarios; one value of
            shape ``(1,)`` serves every member). A tensor of another dtype, a Python number, list
            or tuple, or a numpy array is taken as float64 (a tensor keeps its autograd graph).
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
        ValueError: for settings that cannot run as asked (the message names the setting), for
            ``params`` whose batch sizes differ (naming them and their sizes) or that are not
            numbers, and for a batch that would need more memory than is available (the estimate
            of :func:`solve_memory`, before anything is allocated).
    """
    solver = solver or Solver()
    criterion = criterion if criterion is not None else _NullCriterion()
    params, batch = batch_params(system, params)
    if isinstance(criterion, UntilEvent):
        if final_condition is not None:
            raise ValueError("simulate: the criterion is an UntilEvent with its own final condition; do not give "
                             "final_condition= as well")
        criterion, final_condition = criterion.criterion, criterion.condition
    if isinstance(criterion, NonSmoothCriterion) and final_condition is None:
        return _simulate_nonsmooth(system, criterion, params, t_eval, solver, sensitivity)  # checked in its solve
    method = get_gradient_method(sensitivity, solver, wrt)
    _check_batch_memory(system, criterion, params, batch, t_eval, method)
    if final_condition is not None:
        return solve_until(system, criterion, final_condition, params, t_eval, solver, method)
    return solve(system, criterion, params, t_eval, solver, method)


def batch_params(system: AbstractSystem, params: Mapping | None) -> tuple[dict[str, torch.Tensor] | None, int]:
    """``params`` as float64 tensors on the system's device, each 0-d or ``(B,)``, and ``B``.

    Raises:
        ValueError: naming the parameters whose batch sizes differ and their sizes, a parameter of
            more than one dimension, or a value that is not a number.
    """
    if not params:
        return params, 1
    ref = next(system.parameters(), None)
    device = ref.device if ref is not None else None
    out, sizes = {}, {}
    for name, v in params.items():
        if not isinstance(v, torch.Tensor):
            try:
                v = torch.as_tensor(v, dtype=torch.float64, device=device)
            except (TypeError, ValueError, RuntimeError):
                raise ValueError(f"simulate: params['{name}']={v!r} is not a number or a sequence of numbers") from None
        elif not v.is_complex() and v.dtype != torch.float64:
            v = v.to(torch.float64)
        if v.ndim > 1:
            raise ValueError(f"simulate: params['{name}'] has batch shape {tuple(v.shape)}; give one value (0-d) or one "
                             f"per design (B,)")
        if v.ndim == 1 and v.shape[0] != 1:
            sizes[name] = v.shape[0]
        out[name] = v
    if len(set(sizes.values())) > 1:
        given = ", ".join(f"{name} has {n} values" for name, n in sizes.items())
        raise ValueError(f"simulate: params have different batch sizes: {given}; give each parameter one "
                         f"value (0-d) or the same number B of values (one per design)")
    return out, next(iter(sizes.values()), 1)


def solve_memory(system: AbstractSystem, criterion: AbstractCriterion | None = None, batch: int = 1, *,
                 t_eval: Sequence[float] | torch.Tensor | None = None, directions: int = 0) -> int:
    """Bytes a :func:`simulate` of ``batch`` designs holds at its peak, estimated before it runs
    (:func:`tsopt.integrate.ode.solve_bytes`): its saved points (``t_eval``; default two, or a
    non-differentiable criterion's grid), state and integral columns, ``directions`` forward
    tangent directions, and parameter values."""
    nf = 0 if criterion is None or isinstance(criterion, NonSmoothCriterion) else int(criterion.n_integrands)
    if t_eval is not None:
        points = len(t_eval)
    else:
        points = int(criterion.grid) if isinstance(criterion, NonSmoothCriterion) else 2
    columns = (1 + directions) * (system.n_state + nf)
    n_values = len(design_parameters(system)) + len(system.constant_names())
    return solve_bytes(batch, columns, points, n_values, directions)


def _check_batch_memory(system, criterion, params, batch: int, t_eval, method: AbstractGradientMethod) -> None:
    directions = 0
    if isinstance(method, ForwardSensitivity):
        directions = len(method.wrt) or sum(bool(v.requires_grad) for v in system.values(params).values())
    nbytes = solve_memory(system, criterion, batch, t_eval=t_eval, directions=directions)
    points = len(t_eval) if t_eval is not None else 2
    check_memory(f"simulate: a batch of {batch} designs (params)", nbytes,
                 f"{(1 + directions) * (system.n_state + criterion.n_integrands)} state columns incl. tangents x "
                 f"{points} saved points x 8 bytes, twice, per design", "simulate fewer designs at a time, or fewer "
                 "t_eval points")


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
