"""The integration backends behind :func:`tsopt.integrate.simulate`: the compiled DOP853
(``numba``: the model's right-hand side traced and compiled, each batch member with its own
steps, :mod:`tsopt.integrate.compiled`), scipy's ``solve_ivp`` (numpy right-hand sides) and
torchdiffeq (torch: autograd, adjoint, GPU). :func:`choose_backend` resolves ``"auto"``.

A failed solve is a NaN trajectory plus its reason, never an exception or a hang: every
backend has the step budget ``Solver.max_steps`` and refuses a non-finite start.
"""

from __future__ import annotations

import contextlib
import functools
import time
import weakref
from collections.abc import Mapping

import numpy as np
import torch
import torchdiffeq
from scipy.integrate import solve_ivp
from threadpoolctl import ThreadpoolController
from torch import nn

from tsopt.dynamics.base import namespace
from tsopt.integrate import compiled, stiff
from tsopt.integrate.solver import NUMBA_METHODS, Solver
from tsopt.integrate.torch_compiled import StepFailed, WallTimeSpent
from tsopt.integrate.torch_compiled import odeint as odeint_compiled
from tsopt.integrate.trace import TracedModel, TraceError, trace

#: torchdiffeq's adaptive methods, which take the ``max_num_steps`` option
_TORCHDIFFEQ_ADAPTIVE = ("dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun")


def choose_backend(solver: Solver, system, criterion, p) -> tuple[str, TracedModel | None]:
    """The backend a solve runs on, and the traced model for ``"numba"``.

    ``"auto"`` is ``"numba"`` when the method is DOP853 and the model traces, else
    ``"scipy"``; ``"numba"`` asked for explicitly raises a ValueError naming what did not trace.
    """
    if solver.backend not in ("auto", "numba") or (solver.backend == "auto" and solver.method not in NUMBA_METHODS):
        return ("scipy" if solver.backend == "auto" else solver.backend), None
    try:
        return "numba", _trace_cached(system, criterion, p)
    except TraceError as err:
        if solver.backend == "numba":
            raise ValueError(
                f"solver.backend='numba': the right-hand side of {type(system).__name__} cannot be "
                f"compiled ({err}); use solver.backend=scipy or auto"
            ) from None
        return "scipy", None


def _constant(v):
    """A hashable, exact image of a constant (None: not a constant a trace could bake in)."""
    if isinstance(v, (bool, int, float, str, type(None))):
        return v
    if isinstance(v, np.ndarray):
        return (v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, torch.Tensor):
        return None if isinstance(v, nn.Parameter) else (str(v.dtype), tuple(v.shape), v.detach().cpu().numpy().tobytes())
    if isinstance(v, dict):  # item by item: repr() of tensors costs ~3 ms each and truncates arrays
        return tuple((k, _constant(x)) for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return tuple(_constant(x) for x in v)
    return None


def _fingerprint(module) -> tuple:
    """What a trace may bake into the code as constants: the plain attributes (numbers,
    strings, containers of them and arrays) and buffers of the module and its submodules. A
    changed constant is a new trace."""
    items: list = [type(module).__qualname__]
    for name, sub in module.named_modules():
        for k, v in vars(sub).items():
            c = _constant(v)
            if c is not None:
                items.append((name, k, c))
    for k, v in module.named_buffers():
        items.append(("buffer", k, _constant(v)))
    return tuple(items)


_TRACES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _trace_cached(system, criterion, p) -> TracedModel:
    """:func:`trace`, memoized per system, criterion, parameter names and constants (a trace
    costs ~0.7 ms, as much as a 10 s pendulum solve); a failed trace is memoized too."""
    key = (_fingerprint(criterion), tuple(p), _fingerprint(system))
    per_system = _TRACES.setdefault(system, {})
    if key not in per_system:
        try:
            per_system[key] = trace(system, criterion, p)
        except TraceError as err:
            per_system[key] = err
    hit = per_system[key]
    if isinstance(hit, TraceError):
        raise hit
    return hit


class _BudgetSpent(Exception):
    pass


class _Wall:
    #: the deadline of the adjoint backward pass running now (0: none). Not thread-local on
    #: purpose: autograd runs a CUDA graph's backward nodes on its own per-device threads,
    #: where a thread-local set by the caller would read 0 (two threads running budgeted
    #: backward passes at once would share the later deadline)
    backward = 0.0


_WALL = _Wall()


@contextlib.contextmanager
def backward_budget(solver: Solver):
    """Run an adjoint backward pass (``torch.autograd.grad`` through ``odeint_adjoint``) under
    ``solver.max_wall_s`` of its own, counted from now: its re-integration calls the right-hand
    side, whose pre-hook raises past the deadline (the exception leaves ``torch.autograd.grad``
    as it is; :func:`tsopt.sensitivity.value_and_grad` turns it into a failed evaluation)."""
    before = _WALL.backward
    _WALL.backward = _deadline(solver)
    try:
        yield
    finally:
        _WALL.backward = before


def _deadline(solver: Solver) -> float:
    """``time.perf_counter()`` value at which a solve gives up (0: no wall-time budget)."""
    return time.perf_counter() + float(solver.max_wall_s) if solver.max_wall_s else 0.0


@functools.cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()  # inspecting the loaded libraries once costs ~10 ms


NONFINITE_START = "non-finite initial state or right-hand side at the start"


def solve_compiled(traced: TracedModel, forward: bool, s0: torch.Tensor, P: torch.Tensor, PV: torch.Tensor,
                   t: torch.Tensor, solver: Solver, counter: list) -> tuple[torch.Tensor, list[str]]:
    """Every member of ``s0`` ``(B, m)`` solved alone by the compiled DOP853.

    ``P`` are the packed parameters the right-hand side reads (``(B, h, n_p)`` complex for
    forward sensitivities), ``PV`` the real ones of the domain test. Returns the outputs
    ``(T, B, m)`` and a reason per member (``""`` where it succeeded or left the model's
    domain, which :func:`simulate` reports with the model's own reason).
    """
    t_np = np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64)
    Y0 = np.ascontiguousarray(s0.detach().cpu().numpy(), dtype=np.float64)
    Pn = np.ascontiguousarray(P.detach().cpu().numpy())
    PVn = np.ascontiguousarray(PV.detach().cpu().numpy(), dtype=np.float64)
    if solver.method in stiff.METHODS:  # scipy's implicit methods on the compiled rhs and Jacobian
        with _blas().limit(limits=1, user_api="blas"):
            return stiff.solve(traced, forward, Y0, Pn, PVn, t, solver, counter)
    B = Y0.shape[0]
    groups = compiled.direction_groups(B, Pn.shape[1]) if forward and not solver.control_tangents else 1
    if groups > 1:  # idle threads: the directions in groups, one thread each (bit for bit the same)
        Y0, Pn = compiled.split_directions(Y0, Pn, traced.n, traced.nf, groups)
        PVn = np.ascontiguousarray(np.repeat(PVn, groups, axis=0))
    solve_batch = compiled.kernels(traced, forward, one_direction=groups > 1 and Pn.shape[1] == 1)
    ne = Y0.shape[1] if solver.control_tangents else traced.n + traced.nf  # the components the error norm controls
    out, status, nfev, _ = solve_batch(
        Y0, Pn, PVn, t_np, float(solver.rtol), float(solver.atol), int(solver.max_steps), _deadline(solver), ne,
    )
    if groups > 1:
        out, status = compiled.join_directions(out, status, B, P.shape[1], traced.n, traced.nf, groups)
    counter[0] += int(nfev.sum())
    reasons = [compiled.REASONS.get(int(st), "").format(max_steps=solver.max_steps, max_wall_s=solver.max_wall_s)
               for st in status]
    sol = torch.from_numpy(np.ascontiguousarray(out.transpose(1, 0, 2))).to(s0.device)
    return sol, reasons


def freeze(xp, out, alive):
    """Zero the derivative of batch members outside the model's domain (``alive`` False)."""
    return out if alive is None or bool(alive.all()) else xp.where(alive[..., None], out, 0.0)


class Extended(nn.Module):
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
        return freeze(xp, out, self.system.valid(x, self.p))


def to_numpy(p: Mapping[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in p.items()}


def _solve_scipy(func, s0: torch.Tensor, t: torch.Tensor, solver: Solver, jac=None, deadline: float | None = None):
    """``solve_ivp`` on ``func``, which evaluates in numpy (its parameters are numpy arrays).

    Members whose start or first derivative is not finite are taken out of the solve (their
    state held at zero, their derivative zeroed) and returned as NaN with their own reason:
    scipy's initial step selection would loop on a NaN step forever (issue 10).
    """
    shape = tuple(s0.shape)
    # The step budget as a budget of evaluations (DOP853 takes 12 per step, others fewer).
    budget = [16 * int(solver.max_steps)]
    deadline = _deadline(solver) if deadline is None else deadline  # a batch's one deadline (stiff.solve)
    dead = np.zeros(shape[0], dtype=bool)

    def fun(ti, y):
        budget[0] -= 1
        if budget[0] < 0 or (deadline and budget[0] % 256 == 0 and time.perf_counter() > deadline):
            raise _BudgetSpent
        with np.errstate(all="ignore"):
            out = func.forward(ti, y.reshape(shape))
        if dead.any():
            out = np.where(dead[:, None], 0.0, out)
        return out.reshape(-1)

    t_np = t.detach().cpu().numpy()
    y0 = s0.detach().cpu().numpy().reshape(shape).copy()
    f0 = fun(float(t_np[0]), y0.reshape(-1)).reshape(shape)
    dead[:] = ~(np.isfinite(y0).all(-1) & np.isfinite(f0).all(-1))
    y0[dead] = 0.0
    reasons = [NONFINITE_START if d else "" for d in dead]
    if dead.all():
        return None, reasons
    try:
        # One BLAS thread: scipy's steps are np.dot on (stages, B*n) arrays, where OpenBLAS's
        # threads fight (issue 9: a 1024-design solve 5x slower with its default threads)
        with _blas().limit(limits=1, user_api="blas"):
            sol = solve_ivp(
                fun, (float(t_np[0]), float(t_np[-1])), y0.reshape(-1),
                method=solver.method, t_eval=t_np, rtol=solver.rtol, atol=solver.atol,
                **({} if jac is None else {"jac": jac}),
            )
    except _BudgetSpent:
        if deadline and time.perf_counter() > deadline:
            return None, f"scipy {solver.method}: wall-time budget spent (solver.max_wall_s={solver.max_wall_s})"
        return None, f"scipy {solver.method}: step budget spent (solver.max_steps={solver.max_steps})"
    if sol.status < 0 or sol.y.shape[1] != len(t_np):
        return None, f"scipy {solver.method} failed: {sol.message}"
    out = torch.from_numpy(np.ascontiguousarray(sol.y.T)).to(s0.device).view(len(t_np), *shape)
    if dead.any():
        out[:, torch.from_numpy(dead)] = float("nan")
        return out, reasons
    return out, ""


def _solve_torch_compiled(func: Extended, s0, t, solver: Solver):
    """:func:`tsopt.integrate.torch_compiled.odeint`: torchdiffeq's method, each step compiled."""
    try:
        out = odeint_compiled(
            func.system, func.criterion, func.n, func.p, s0, t, method=solver.method, rtol=solver.rtol,
            atol=solver.atol, max_steps=int(solver.max_steps), deadline=_deadline(solver), counter=func.counter,
        )
    except WallTimeSpent:
        return None, f"torchdiffeq {solver.method}: wall-time budget spent (solver.max_wall_s={solver.max_wall_s})"
    except StepFailed as err:
        return None, f"torchdiffeq {solver.method} (compiled) failed: {err}"
    return out, ""


def _solve_torchdiffeq(func, s0, t, solver: Solver, adjoint: bool, adjoint_params=()):
    # solver.compile: the state solve's steps compiled; the adjoint and other right-hand sides
    # (the forward-sensitivity system) stay on torchdiffeq
    if solver.compile and not adjoint and isinstance(func, Extended):
        return _solve_torch_compiled(func, s0, t, solver)
    options = dict(solver.options)
    adjoint_options = {"norm": "seminorm"}
    if solver.method in _TORCHDIFFEQ_ADAPTIVE:
        options.setdefault("max_num_steps", int(solver.max_steps))
        # Land a step on every output time: torchdiffeq otherwise reads them off its dense
        # output, which for dopri8 is a 4th-order interpolant of 8th-order steps (state errors
        # ~1e-5 at rtol 1e-8). The backward pass of odeint_adjoint takes options only from
        # adjoint_options once those are given, so it gets the grid too (issue 9: adjoint
        # gradient error 5e-5 -> ~1e-8 at t_end = 100 s).
        options.setdefault("step_t", t)
        adjoint_options.update(max_num_steps=options["max_num_steps"], step_t=options["step_t"])
    kwargs = dict(rtol=solver.rtol, atol=solver.atol, method=solver.method, options=options)
    deadline = _deadline(solver)
    forward = [True]  # the adjoint's backward pass calls func too, later, under backward_budget

    def check_wall(module, args):
        end = deadline if forward[0] else _WALL.backward
        if end and time.perf_counter() > end:
            raise _BudgetSpent

    hook = func.register_forward_pre_hook(check_wall) if deadline else None
    try:
        if adjoint:
            out = torchdiffeq.odeint_adjoint(
                func, s0, t, adjoint_params=tuple(adjoint_params), adjoint_options=adjoint_options, **kwargs
            )
        else:
            out = torchdiffeq.odeint(func, s0, t, **kwargs)
    except AssertionError as err:  # torchdiffeq signals step-size underflow this way
        return None, f"torchdiffeq {solver.method} failed: {err}"
    except _BudgetSpent:
        return None, f"torchdiffeq {solver.method}: wall-time budget spent (solver.max_wall_s={solver.max_wall_s})"
    finally:
        forward[0] = False
        if hook is not None and not adjoint:  # the adjoint's hook stays for its backward pass
            hook.remove()
    return out, ""


def integrate(func, s0, t, solver: Solver, mode: str | None, leaves=(), backend: str | None = None):
    """Solve ``func`` on ``backend`` (default the solver's; ``"scipy"`` or ``"torchdiffeq"``);
    a failed solve is a NaN trajectory plus its reason (a string for the whole solve, or a
    list with one per member)."""
    if (backend or solver.backend) in ("scipy", "auto"):
        sol, reason = _solve_scipy(func, s0.detach(), t, solver)
    elif mode in ("backprop", "adjoint"):
        sol, reason = _solve_torchdiffeq(func, s0, t, solver, adjoint=mode == "adjoint", adjoint_params=leaves)
    else:
        with torch.no_grad():
            sol, reason = _solve_torchdiffeq(func, s0, t, solver, adjoint=False)
    if sol is None:
        sol = torch.full((len(t),) + tuple(s0.shape), float("nan"), dtype=s0.dtype, device=s0.device)
    return sol, reason
