"""Integration of a system with its criterion: the only caller of torchdiffeq.

The criterion's integrand is appended to the state as extra components (quadrature), so
``psi`` and the trajectory come out of one solve. A leading batch dimension of designs is one
solve for all of them. Four modes:

- ``sensitivity=None``: values only.
- ``"backprop"``: ``torchdiffeq.odeint``; ``psi`` carries the autograd graph of the solver.
- ``"adjoint"``: ``torchdiffeq.odeint_adjoint`` (continuous adjoint, with the quadrature
  states); the output grid is dense (``Solver.adjoint_grid`` points) because backward
  re-integration of a damped system from ``t_end`` alone is unstable.
- ``"forward"``: the sensitivity equations ``S' = f_x S + f_p`` of every parameter in ``wrt``
  are integrated together with the state in the same solve (the paper's automatic
  differentiation, section 2.4). ``f_x S + f_p`` is evaluated by the complex step
  ``Im f(x + i eps S, p + i eps e_j) / eps`` (Squire & Trapp 1998; Martins et al. 2003): exact
  to rounding for complex-analytic right-hand sides, with no subtractive cancellation, and all
  ``h`` directions of all ``B`` designs are one batched complex evaluation of the unchanged
  model. We use it rather than ``torch.func.jvp`` because it costs the same eager op count as
  the primal right-hand side, where jvp+vmap costs ~15x (issue 2's measurement).
  Sensitivities are part of the solver's error control, so the gradient is as accurate as the
  state.

Two backends: ``torchdiffeq`` (any of its methods, all modes, any device) and ``scipy``
(``scipy.integrate.solve_ivp``; values and forward sensitivities; the torch right-hand side is
evaluated in numpy: right-hand sides are array-generic, see :mod:`tsopt.dynamics.base`). On
the CPU the scipy backend is the fast one (see ``experiments/benchmarks``); on a GPU, or to
differentiate through the solver, use torchdiffeq.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torchdiffeq
from scipy.integrate import solve_ivp
from torch import nn

from tsopt.criteria import AbstractCriterion
from tsopt.dynamics.base import AbstractSystem, namespace

BACKENDS = ("scipy", "torchdiffeq")
SCIPY_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
TORCHDIFFEQ_METHODS = (
    "dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun",
    "euler", "midpoint", "heun3", "rk4", "explicit_adams", "implicit_adams",
)
MODES = (None, "backprop", "adjoint", "forward")
#: Complex-step size. Any value far below sqrt(machine eps) gives derivatives exact to rounding;
#: 1e-20 keeps eps * S far from underflow for sensitivities up to 1e280.
COMPLEX_STEP = 1e-20


@dataclass(frozen=True)
class Solver:
    """Integrator settings.

    Args:
        backend: ``"scipy"`` or ``"torchdiffeq"``.
        method: a method of that backend (``SCIPY_METHODS`` / ``TORCHDIFFEQ_METHODS``).
        rtol, atol: relative and absolute tolerances (> 0).
        adjoint_grid: output points of the forward pass for ``sensitivity="adjoint"`` (>= 2).
        options: extra torchdiffeq options (e.g. ``{"step_size": 0.01}`` for fixed-step methods).
    """

    backend: str = "scipy"
    method: str = "DOP853"
    rtol: float = 3e-8
    atol: float = 3e-10
    adjoint_grid: int = 201
    options: Mapping = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"solver.backend='{self.backend}' is unknown; allowed: {list(BACKENDS)}")
        allowed = SCIPY_METHODS if self.backend == "scipy" else TORCHDIFFEQ_METHODS
        if self.method not in allowed:
            raise ValueError(
                f"solver.method='{self.method}' is not a {self.backend} method; allowed: {list(allowed)}"
            )
        for key in ("rtol", "atol"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"solver.{key}={v} must be a finite number > 0")
        if int(self.adjoint_grid) < 2:
            raise ValueError(f"solver.adjoint_grid={self.adjoint_grid} must be >= 2")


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


def _freeze(xp, out, alive):
    """Zero the derivative of batch members outside the model's domain (``alive`` False)."""
    return out if alive is None or bool(alive.all()) else xp.where(alive[..., None], out, 0.0)


class _Extended(nn.Module):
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
        return _freeze(xp, out, self.system.valid(x, self.p))


class _ExtendedForward(nn.Module):
    """``[x, q, S, S_q]'`` with the tangents by one batched complex-step evaluation."""

    def __init__(self, system, criterion, pc, p_real, n, nf, h, counter):
        super().__init__()
        self.system, self.criterion = system, criterion
        self.pc, self.p_real = pc, p_real
        self.n, self.nf, self.h, self.counter = n, nf, h, counter

    def forward(self, t, s):
        self.counter[0] += 1
        xp = namespace(s)
        n, nf, h = self.n, self.nf, self.h
        B = s.shape[0]
        x = s[:, :n]
        S = s[:, n + nf : n + nf + h * n].reshape(B, h, n)
        z = (x[:, None, :] + (1j * COMPLEX_STEP) * S).reshape(B * h, n)
        f = self.system.rhs(t, z, self.pc)
        g = xp.concatenate([f, self.criterion.integrand(t, z, f, self.pc)], axis=-1)
        g = g.reshape(B, h, n + nf)
        tangent = g.imag / COMPLEX_STEP
        out = xp.concatenate(
            [g[:, 0].real, tangent[..., :n].reshape(B, h * n), tangent[..., n:].reshape(B, h * nf)],
            axis=-1,
        )
        return _freeze(xp, out, self.system.valid(x, self.p_real))


def _to_numpy(p: Mapping[str, torch.Tensor]) -> dict[str, np.ndarray]:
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


def _integrate(func, s0, t, solver: Solver, mode: str | None, leaves=()):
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


def simulate(
    system: AbstractSystem,
    criterion: AbstractCriterion | None = None,
    params: Mapping[str, torch.Tensor] | None = None,
    *,
    t_eval: torch.Tensor | Sequence[float] | None = None,
    solver: Solver | None = None,
    sensitivity: str | None = None,
    wrt: Sequence[str] = (),
) -> Trajectory:
    """Integrate ``system`` from its initial state to ``system.t_end`` with ``criterion``.

    Args:
        system: the model; its design parameters' values are used where ``params`` has none.
        criterion: psi of eq. (6); ``None`` integrates the state only (psi = 0).
        params: ``{name: tensor}`` overrides, each 0-d or ``(B,)`` (a batch of designs).
        t_eval: output times (s), increasing, from 0 to ``t_end``; default ``[0, t_end]``.
        solver: integrator settings (default :class:`Solver()`).
        sensitivity: ``None``, ``"backprop"``, ``"adjoint"`` or ``"forward"`` (module docstring).
        wrt: parameter names for ``sensitivity="forward"``; default: those whose values
            require grad (the free parameters of a :class:`~tsopt.params.DesignSpace`).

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
    if sensitivity not in MODES:
        raise ValueError(f"sensitivity='{sensitivity}' is unknown; allowed: {list(MODES)}")
    if sensitivity in ("backprop", "adjoint") and solver.backend != "torchdiffeq":
        raise ValueError(
            f"sensitivity='{sensitivity}' differentiates through the integrator and needs "
            f"solver.backend='torchdiffeq' (got '{solver.backend}'); use sensitivity='forward' "
            "with the scipy backend"
        )
    criterion.bind(system)
    values = system.values(params)
    B = _batch_size(values)
    n, nf = system.n_state, criterion.n_integrands
    t_end = float(system.t_end)
    ref = next(iter(values.values())) if values else torch.zeros((), dtype=torch.float64)
    if t_eval is None:
        t = torch.tensor([0.0, t_end], dtype=torch.float64, device=ref.device)
    else:
        t = torch.as_tensor(t_eval, dtype=torch.float64, device=ref.device)
        if t.ndim != 1 or len(t) < 2 or not bool((t[1:] > t[:-1]).all()):
            raise ValueError("t_eval must be an increasing 1-d sequence of at least 2 times")
    counter = [0]
    dpsi = dx = None

    if sensitivity == "forward":
        # default: every parameter that asks for a gradient (the module's free ones, or overrides)
        wrt = list(wrt) or [k for k, v in values.items() if v.requires_grad]
        unknown = set(wrt) - set(values)
        if not wrt or unknown:
            raise ValueError(f"wrt={wrt}: give design parameter names from {sorted(values)}")
        h = len(wrt)
        eye = torch.eye(h, dtype=torch.float64, device=ref.device)
        vc = {}
        for name, v in values.items():
            v = v.detach()
            if name in wrt:
                base = v.expand(B).unsqueeze(1).expand(B, h)
                vc[name] = torch.complex(base, COMPLEX_STEP * eye[wrt.index(name)].expand(B, h)).reshape(B * h)
            elif v.ndim == 1:
                vc[name] = v.repeat_interleave(h)
            else:
                vc[name] = v
        pc = system.prepare(vc)
        x0c = system.initial_state(pc).expand(B * h, n).reshape(B, h, n)
        if not x0c.is_complex():  # the start does not depend on any parameter in wrt
            x0c = x0c.to(torch.complex128)
        x0 = x0c[:, 0].real
        S0 = (x0c.imag / COMPLEX_STEP).reshape(B, h * n)
        s0 = torch.cat([x0, x0.new_zeros(B, nf), S0, x0.new_zeros(B, h * nf)], dim=-1)
        p_real = {k: (v.real if v.is_complex() else v) for k, v in pc.items()}
        conv = _to_numpy if solver.backend == "scipy" else dict  # the scipy hot loop runs in numpy
        func = _ExtendedForward(system, criterion, conv(pc), conv(p_real), n, nf, h, counter)
        sol, reason = _integrate(func, s0, t, solver, None)
        x = sol[..., :n]
        q = sol[..., n : n + nf]
        S = sol[..., n + nf : n + nf + h * n].reshape(len(t), B, h, n)
        Sq = sol[..., n + nf + h * n :].reshape(len(t), B, h, nf)
        zc = torch.complex(x[-1].unsqueeze(1).expand(B, h, n), COMPLEX_STEP * S[-1]).reshape(B * h, n)
        qc = torch.complex(q[-1].unsqueeze(1).expand(B, h, nf), COMPLEX_STEP * Sq[-1]).reshape(B * h, nf)
        psic = torch.as_tensor(criterion(t_end, zc, qc, pc)).to(torch.complex128).expand(B * h).reshape(B, h)
        psi = psic[:, 0].real.clone()
        dpsi = {name: psic[:, j].imag / COMPLEX_STEP for j, name in enumerate(wrt)}
        dx = {name: S[:, :, j] for j, name in enumerate(wrt)}
        p_out = p_real
    else:
        p = system.prepare(values)
        x0 = system.initial_state(p).expand(B, n)
        s0 = torch.cat([x0, x0.new_zeros(B, nf)], dim=-1)
        func = _Extended(system, criterion, _to_numpy(p) if solver.backend == "scipy" else p, n, counter)
        if sensitivity == "adjoint" and t_eval is None:
            t = torch.linspace(0.0, t_end, int(solver.adjoint_grid), dtype=torch.float64, device=ref.device)
        leaves = [v for v in values.values() if v.requires_grad]
        sol, reason = _integrate(func, s0, t, solver, sensitivity, leaves)
        x, q = sol[..., :n], sol[..., n:]
        psi = torch.as_tensor(criterion(t_end, x[-1], q[-1], p)).expand(B)
        p_out = p

    failed = ~torch.isfinite(x[-1]).all(-1) | ~torch.isfinite(psi.detach())
    reasons = [reason or "non-finite state or criterion"] * B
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
