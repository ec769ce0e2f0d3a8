"""Simulations that end at a final condition, eq. (3): where ``H_end(t, x, p) = 0``.

The final conditions themselves are data (:mod:`tsopt.criteria.final`): ``H(t, x, p)`` and a
count; the simulation of each batch member ends at the ``count``-th root of ``H`` (in a chosen
direction), and psi of eq. (6) is evaluated there, at that member's own ``t_end``. The gradient
includes how ``t_end`` moves with the design (implicit function theorem):

    d t_e / d p = -(H_x . dx/dp + H_p) / (H_t + H_x . f)                  at t_e,
    d psi / d p = d psi / d p |_(t fixed) + (G_t + G_x . f + sum F) d t_e / d p.

How a simulation with a final condition runs (:func:`solve_until`):

1. *Event search*: scipy's stepper (``solver.method``, DOP853 for torchdiffeq methods; the scipy
   backend's :meth:`~tsopt.integrate.backends.ScipyBackend.stepper`) on the whole batch, state and
   criterion integrals, ``H`` watched on every step at 4 points of the step's dense output (so two
   roots in one long step are not missed), the ``count``-th root per member refined on the dense
   output (Illinois), until every member has its event or ``system.t_end`` (the horizon) is
   reached. This pass also gives the outputs at ``t_eval``.
2. *Final solve*: time rescaled to ``s = t / T`` per member, ``dx/ds = T f(T s, x, p)``, so
   that one batched solve over ``s in [0, 1]`` takes every member to its own ``T``, on any
   backend with any gradient method (``T`` is a per-member constant of the rescaled model).
3. *Newton step and implicit function theorem*: ``dt = -H / (dH/dt)`` at the final solve's end
   makes ``t_end`` and psi consistent with the final solve's own trajectory (so the event
   search's interpolation error enters psi only at second order), and the terms above give
   the gradient: from the forward sensitivities ``dx/dp`` (complex step of ``H``), or through
   autograd of ``H(T, x_end, p)`` for backprop and the adjoint.

No event before the horizon is a clear outcome chosen by ``if_missing``: ``"fail"`` (default)
makes the member a failed design with a reason (psi NaN; optimizers see their failure
penalty), ``"horizon"`` evaluates psi at ``system.t_end`` instead (continuous where the event
time reaches the horizon, with a kink in the gradient there).

Under a final condition the right-hand side receives ``t`` as a ``(B,)`` array (each member's own
time): a model whose right-hand side, or a criterion whose integrand, uses the time must
broadcast it per member (the tether does, for its reference orbit; ``tests/test_events.py`` runs
it until the payload reaches a depth). A fixed step (``options={"step_size": h}``) stays a step of
at most ``h`` seconds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from tsopt.criteria import AbstractCriterion, AbstractFinalCondition, NonSmoothCriterion
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate.backends import ScipyBackend
from tsopt.integrate.backends.scipy_ivp import drive
from tsopt.integrate.ode import COMPLEX_STEP, Budget, BudgetSpent, batch_size, single_blas_thread, to_numpy
from tsopt.integrate.sensitivities import (
    AbstractGradientMethod,
    Adjoint,
    Backprop,
    ForwardSensitivity,
    NoGradient,
    complex_directions,
)
from tsopt.integrate.solver import SCIPY_METHODS, Solver
from tsopt.integrate.trajectory import Trajectory, solve

#: The rescaled model's per-member horizon ``T`` (s), a prepared parameter no model can name.
_T = "__t_event"
#: Points per step at which ``H`` is watched (sign changes between them are roots).
_WATCH = 4


# -- the rescaled model: s = t / T, one horizon per member ------------------------------------
def _column(T):
    """``T`` ``(B,)`` as a column ``(B, 1)`` against states ``(B, n)``."""
    return T[..., None]


class _Rescaled(AbstractSystem):
    """``dx/ds = T f(T s, x, p)`` over ``s in [0, 1]``: the inner model up to ``t = T`` (per member)."""

    t_end = 1.0

    def __init__(self, inner: AbstractSystem) -> None:
        super().__init__()
        self.inner = inner
        self.state_names = tuple(inner.state_names)
        self.invalid_reason = inner.invalid_reason

    def constant_names(self):
        return (*self.inner.constant_names(), _T)

    def values(self, overrides=None):
        overrides = dict(overrides or {})
        T = overrides.pop(_T)
        out = self.inner.values(overrides)
        out[_T] = T
        return out

    def prepare(self, p):
        out = self.inner.prepare({k: v for k, v in p.items() if k != _T})
        out[_T] = p[_T]
        return out

    def initial_state(self, p):
        return self.inner.initial_state(p)

    def rhs(self, t, x, p):
        T = p[_T]
        return _column(T) * self.inner.rhs(T * t, x, p)

    def valid(self, x, p):
        return self.inner.valid(x, p)


def _rescaled_solver(solver: Solver, T: torch.Tensor) -> Solver:
    """The solver of the rescaled solve: a fixed step (torchdiffeq's ``step_size``, in s) becomes
    ``step_size / max T`` in ``s = t / T``, so that no member's physical step exceeds it."""
    opts = dict(solver.options or {})
    if "step_size" not in opts:
        return solver
    opts["step_size"] = float(opts["step_size"]) / float(T.max())
    return dataclasses.replace(solver, options=opts)


class _RescaledCriterion(AbstractCriterion):
    """The inner criterion in rescaled time: ``dq/ds = T F(T s, x, f, p)``, psi at ``t = T``."""

    def __init__(self, inner: AbstractCriterion) -> None:
        super().__init__()
        self.inner = inner
        self.n_integrands = inner.n_integrands

    def bind(self, system):  # the inner criterion is bound to the physical model already
        pass

    def integrand(self, t, x, xdot, p):
        T = p[_T]
        Tc = _column(T)
        F = self.inner.integrand(T * t, x, xdot / Tc, p)
        if tuple(F.shape) != tuple(x.shape[:-1]) + (self.n_integrands,):
            raise ValueError(
                f"{type(self.inner).__name__}.integrand returned shape {tuple(F.shape)} for states {tuple(x.shape)}: "
                "under a final condition t is one time per member, shape (B,) as for right-hand sides; "
                "an integrand that uses t must broadcast it per member (e.g. t[..., None] * x[..., 0:1])")
        return Tc * F

    def forward(self, t_end, x_end, integrals, p):
        return self.inner(t_end * p[_T], x_end, integrals, p)

    def describe(self) -> str:
        return self.inner.describe()


# -- step 1: the event search -----------------------------------------------------------------
@dataclass
class _Located:
    t_event: np.ndarray  # (B,) s, NaN where no event
    found: np.ndarray  # (B,) bool
    reasons: list[str]  # per member, "" where the search ran to its end
    out: np.ndarray | None  # (T_out, B, n + n_F) at t_eval, NaN where not reached
    nfev: int


def _illinois(g, a: float, b: float, fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    """Roots of ``g`` (vectorized over members, ``g(c) -> (K,)`` at times ``c`` ``(K,)``) with a
    sign change on ``[a, b]``: the Illinois variant of regula falsi."""
    a, b = np.full(len(fa), a), np.full(len(fa), b)
    fa, fb = fa.astype(float).copy(), fb.astype(float).copy()
    for _ in range(100):
        active = (fb != 0) & (np.abs(b - a) > 4e-16 * np.maximum(np.abs(b), 1.0))
        if not active.any():
            break
        with np.errstate(all="ignore"):
            c = b - fb * (b - a) / (fb - fa)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        c = np.where(np.isfinite(c) & (c > lo) & (c < hi), c, 0.5 * (a + b))
        c = np.where(active, c, b)
        fc = g(c)
        fc = np.where(active, fc, fb)
        swap = fc * fb < 0
        a, fa = np.where(swap, b, a), np.where(swap, fb, 0.5 * fa)
        b, fb = c, fc
    return np.where(np.abs(fa) < np.abs(fb), a, b)


def _locate(system, criterion, condition, p, B, t_out, solver: Solver) -> _Located:
    n, nf = system.n_state, criterion.n_integrands
    m = n + nf
    pc = {k: v.detach().cpu() for k, v in p.items()}
    p_np = to_numpy(pc)
    counter = [0]
    x0 = system.initial_state(pc).expand(B, n)
    y0 = torch.cat([x0, x0.new_zeros(B, nf)], dim=-1).detach().numpy().astype(np.float64).copy()
    horizon = float(system.t_end)
    method = solver.method if solver.method in SCIPY_METHODS else "DOP853"
    budget = Budget(solver)
    ode, fun, reasons = ScipyBackend(solver).stepper(system, criterion, pc, y0, horizon, 20 * int(solver.max_steps),
                                                     budget, counter)
    dead = fun.dead

    def H(t, Y):
        t = torch.from_numpy(np.asarray(t, dtype=np.float64)) if np.ndim(t) else float(t)
        x = torch.from_numpy(np.ascontiguousarray(Y[:, :n]))
        return torch.as_tensor(condition(t, x, pc)).real.expand(B).numpy()

    out = None
    if t_out is not None:
        out = np.full((len(t_out), B, m), np.nan)
        out[t_out == 0.0] = y0
    found = np.zeros(B, dtype=bool)
    t_event = np.full(B, np.nan)
    done = dead.copy()
    if ode is None:  # every member dead, or no horizon
        return _Located(t_event, found, reasons, out, counter[0])
    h_prev = H(0.0, y0)
    last = np.where(dead, 0.0, np.sign(h_prev))
    count = np.zeros(B, dtype=int)
    k, direction = condition.count, condition.direction
    fail = ""

    def watch(ode, _dense):  # after each step: outputs, roots of H, members that left the domain
        nonlocal h_prev, last
        t0, t1 = float(ode.t_old), float(ode.t)
        dense = ode.dense_output()
        if out is not None:
            sel = (t_out > t0) & (t_out <= t1)
            if sel.any():
                out[sel] = dense(t_out[sel]).T.reshape(-1, B, m)
        ts = t0 + (t1 - t0) * np.arange(1, _WATCH + 1) / _WATCH
        ts[-1] = t1
        Ys = dense(ts[:-1]).T.reshape(-1, B, m) if _WATCH > 1 else np.zeros((0, B, m))
        Ys = np.concatenate([Ys, ode.y.reshape(1, B, m)])
        ta, ha = t0, h_prev
        for j, tb in enumerate(ts):
            hb = H(tb, Ys[j])
            sb = np.sign(hb)
            cross = ~done & (last != 0) & (sb != 0) & (sb != last)
            counted = cross & ((sb == direction) if direction else True)
            hit = counted & (count + 1 == k)
            count[:] += counted
            if hit.any():
                idx = np.flatnonzero(hit)
                t_event[idx] = _illinois(_member_h(dense, H, B, m, idx, Ys[j]), ta, float(tb), ha[idx], hb[idx])
                found[idx] = True
                done[idx] = True
            last = np.where(sb != 0, sb, last)
            ta, ha = float(tb), hb
        h_prev = ha
        alive = system.valid(Ys[-1][:, :n], p_np)
        if alive is not None:
            done[:] |= ~np.asarray(alive, dtype=bool)
        return bool(done.all())

    try:
        with single_blas_thread():
            _, status, message, _ = drive(ode, None, watch, max_steps=int(solver.max_steps))
        if status < 0:
            fail = f"event search (scipy {method}) failed: {message}"
    except BudgetSpent:
        fail = budget.spent(f"event search (scipy {method})")
    if fail:
        reasons = [r or ("" if d else fail) for r, d in zip(reasons, done)]
    return _Located(t_event, found, reasons, out, counter[0])


def _member_h(dense, H, B, m, idx, Y_default):
    """``g(c)``: ``H`` of the members ``idx`` at their own times ``c`` on one step's dense output."""

    def g(c):
        K = len(idx)
        X = Y_default.copy()
        tt = np.zeros(B)
        chunk = max(1, int(4e6 // max(B * m, 1)))
        for s in range(0, K, chunk):
            sl = slice(s, min(K, s + chunk))
            Y = dense(c[sl]).reshape(B, m, -1)
            X[idx[sl]] = Y[idx[sl], :, np.arange(sl.stop - sl.start)]
        tt[idx] = c
        return H(tt, X)[idx]

    return g


# -- steps 2 and 3 ----------------------------------------------------------------------------
def _complex_h(system, condition, values, names, T, x_end, S):
    """``H_x . dx/dp_j + H_p_j`` ``(B, h)`` by the complex step along each direction ``j``."""
    B, h, n = S.shape
    pc = system.prepare(complex_directions(values, names, B, x_end.device))
    z = torch.complex(x_end.unsqueeze(1).expand(B, h, n), COMPLEX_STEP * S).reshape(B * h, n)
    Hc = torch.as_tensor(condition(T.repeat_interleave(h), z, pc)).to(torch.complex128).expand(B * h)
    return (Hc.imag / COMPLEX_STEP).reshape(B, h)


def _along_flow(fn, T, x, f, *rest):
    """``d fn / dt`` along the flow ``(1, f, ...)`` at ``(T, x, ...)`` by the complex step."""
    i = 1j * COMPLEX_STEP
    args = [r[0] + i * r[1] for r in rest]
    val = torch.as_tensor(fn(T + i, x + i * f, *args)).to(torch.complex128)
    return val.imag / COMPLEX_STEP


def solve_until(system: AbstractSystem, criterion: AbstractCriterion, condition: AbstractFinalCondition,
                params, t_eval, solver: Solver, method: AbstractGradientMethod) -> Trajectory:
    """:func:`tsopt.integrate.simulation` with a final condition (see the module docstring).

    Returns:
        A :class:`~tsopt.integrate.Trajectory` whose ``t_end`` ``(B,)`` (s) is each member's end
        time (the event, or ``system.t_end`` where ``if_missing="horizon"`` found none),
        ``x_end`` ``(B, n)`` its state there, ``event`` ``(B,)`` whether the event occurred, and
        for ``sensitivity="forward"`` ``dt_end`` ``{name: (B,)}``. Without ``t_eval`` ``x`` is
        ``(2, B, n)``: the start and each member's end state (``t`` is ``[0, system.t_end]``);
        with it, ``x`` and ``integrals`` are the event search's values at ``t_eval``, NaN after
        each member's ``t_end``, and ``dx`` is not given.
    """
    if isinstance(criterion, NonSmoothCriterion):
        raise ValueError(f"{type(criterion).__name__} is read off a fixed output grid; a final condition takes a "
                         "criterion of the standard form, eq. (6)")
    if not isinstance(method, (NoGradient, Backprop, Adjoint, ForwardSensitivity)):
        raise ValueError(f"sensitivity={type(method).__name__}: a final condition supports None, 'forward', 'backprop' "
                         "and 'adjoint' (and finite differences of values, sensitivity method 'fd')")
    criterion.bind(system)
    condition.bind(system)
    values = system.values(params)
    B = batch_size(values)
    horizon = float(system.t_end)
    ref = next(iter(values.values())) if values else torch.zeros((), dtype=torch.float64)
    t_out = None
    if t_eval is not None:
        t_out = torch.as_tensor(t_eval, dtype=torch.float64).detach().cpu()
        if t_out.ndim != 1 or len(t_out) < 2 or not bool((t_out[1:] > t_out[:-1]).all()):
            raise ValueError("t_eval must be an increasing 1-d sequence of at least 2 times")
        if float(t_out[0]) != 0.0 or float(t_out[-1]) > horizon * (1 + 1e-12):
            raise ValueError(f"under a final condition t_eval runs from 0 to at most the horizon system.t_end={horizon}; "
                             f"got [{float(t_out[0])}, {float(t_out[-1])}]")
        t_out = t_out.numpy()
    p0 = system.prepare({k: v.detach() for k, v in values.items()})
    loc = _locate(system, criterion, condition, p0, B, t_out, solver)
    found = torch.from_numpy(loc.found).to(ref.device)
    T = torch.where(found, torch.from_numpy(np.nan_to_num(loc.t_event, nan=horizon)).to(ref.device),
                    torch.full((B,), horizon, dtype=torch.float64, device=ref.device))
    overrides = dict(params or {})
    overrides[_T] = T
    tr = solve(_Rescaled(system), _RescaledCriterion(criterion), overrides, None, _rescaled_solver(solver, T), method)

    # the flow at each member's end, for the Newton step and the time derivatives
    p_real = p0
    xe = tr.x[-1].detach()
    qe = tr.integrals[-1].detach()
    with torch.no_grad():
        f = torch.as_tensor(system.rhs(T, xe, p_real))
        F = torch.as_tensor(criterion.integrand(T, xe, f, p_real))
        dH = _along_flow(lambda t, x: condition(t, x, p_real), T, xe, f)
        psi_dot = _along_flow(lambda t, x, q: criterion(t, x, q, p_real), T, xe, f, (qe, F))
        H_end = torch.as_tensor(condition(T, xe, p_real)).real.expand(B)
        f = torch.where(torch.isfinite(f), f, 0.0)

    reasons = list(tr.reasons)
    failed = tr.failed.clone()
    for b in range(B):
        why = loc.reasons[b]
        if not why and not loc.found[b] and condition.if_missing == "fail" and not bool(failed[b]):
            why = (f"final condition not reached: no {condition.describe()} before the horizon system.t_end={horizon:g} s; "
                   "raise system.t_end, or set if_missing=horizon to take psi there")
        if why and not bool(failed[b]):
            reasons[b], failed[b] = why, True
    event = found & ~failed
    # Only members with an event get the Newton step and the d t_e / d p terms; the others'
    # (possibly NaN) flow values must not reach the gradient through torch.where's backward.
    # Where dH/dt vanishes the event is tangential and t_end is not differentiable.
    dH = torch.where(event, dH, torch.ones_like(dH))
    psi_dot = torch.where(event, psi_dot, torch.zeros_like(psi_dot))
    delta = torch.where(event, -H_end / dH, 0.0)
    psi, t_end, dpsi, dt_end, dx = tr.psi.detach() + psi_dot * delta, T + delta, None, None, None
    x_end = xe + f * delta[:, None]
    if tr.dpsi is not None:  # forward sensitivities: the implicit function theorem by hand
        names = list(tr.dpsi)
        S = torch.stack([tr.dx[k][-1] for k in names], dim=1)
        hp = _complex_h(system, condition, values, names, T, xe, S)
        dte = torch.where(event[:, None], -hp / dH[:, None], 0.0)
        dpsi = {k: tr.dpsi[k] + psi_dot * dte[:, j] for j, k in enumerate(names)}
        dt_end = {k: dte[:, j] for j, k in enumerate(names)}
        if t_eval is None:
            dx = {k: torch.stack([tr.dx[k][0], S[:, j] + f * dte[:, j, None]]) for j, k in enumerate(names)}
        grad = [k for k in names if values[k].requires_grad]
        if grad:  # psi.backward() and t_end.backward() fill the parameters' .grad, as in simulate
            psi = psi + sum((values[k] - values[k].detach()) * torch.where(failed, 0.0, dpsi[k]) for k in grad)
            t_end = t_end + sum((values[k] - values[k].detach()) * dt_end[k] for k in grad)
    elif isinstance(method, (Backprop, Adjoint)):  # through autograd of H(T, x_end(p), p)
        p_graph = system.prepare(values)
        h_graph = torch.as_tensor(condition(T, tr.x[-1], p_graph)).expand(B)
        delta = torch.where(event, -h_graph / dH, 0.0)
        psi, t_end = tr.psi + psi_dot * delta, T + delta
        x_end = tr.x[-1] + f * delta[:, None]
    nan = torch.full_like(psi.detach(), float("nan"))
    psi = torch.where(failed, nan, psi)
    if dpsi is not None:
        dpsi = {k: torch.where(failed, nan, v) for k, v in dpsi.items()}
    if t_out is None:
        t = torch.tensor([0.0, horizon], dtype=torch.float64, device=ref.device)
        x = torch.stack([tr.x[0], x_end])
        integrals = torch.stack([tr.integrals[0], qe + F * delta.detach()[:, None]])
    else:
        t = torch.from_numpy(t_out).to(ref.device)
        out = torch.from_numpy(loc.out).to(ref.device)
        after = t[:, None] > t_end.detach()[None, :] * (1 + 1e-12)
        out = torch.where(after[..., None] | failed[None, :, None], float("nan"), out)
        n = system.n_state
        x, integrals = out[..., :n], out[..., n:]
    reasons = [r if bool(fl) else "" for r, fl in zip(reasons, failed.tolist())]
    return Trajectory(
        t=t, x=x, integrals=integrals, psi=psi, failed=failed, reasons=reasons, params=p_real,
        nfev=tr.nfev + loc.nfev, path=tr.path, dpsi=dpsi, dx=dx, t_end=t_end, x_end=x_end, dt_end=dt_end, event=event,
        budget=tr.budget, stats=tr.stats,
    )
