"""The torch backends: torchdiffeq (``odeint``, ``odeint_adjoint``: autograd, the adjoint, any
device) and its adaptive Runge-Kutta methods with each whole step one ``torch.compile``'d function
(``Solver(backend="torchdiffeq", method="dopri8", compile=True)``).

Why compiled steps and not torchdiffeq itself: its dopri8 step is ~40 eager torch operations around 13
evaluations of the eager right-hand side (~20 operations each), ~4 ms per step for the
4-state pendulum, nearly all of it per-operation dispatch on tensors of five numbers
(torchdiffeq dopri8 21x the time of scipy's DOP853 on python floats). Compiling only the
right-hand side that torchdiffeq calls leaves its step logic in eager torch and saves ~15 %
(a compiled call still costs ~80 us here); torchode is slower still in eager mode. Here one
step (all stages, the solution, the error estimate and its norm) is one compiled graph, fused
by inductor into one kernel of ~6 us, and the adaptive loop runs in Python floats with one
``.item()`` per step (what remains, ~150 us per step, is the compiled function's Python
wrapper).

It is torchdiffeq's method, not a new one: its Butcher tableau (copied, with a test that it
equals torchdiffeq's), its initial step (its ``_select_initial_step``, copied likewise), its error
ratio and norm (RMS over every component of the batch,
so a batch shares its steps as in torchdiffeq), its step-size controller (safety 0.9, factors
0.2 / 10 of ``_optimal_step_size``) and a step landing on every output time, as ``step_t``
does for :class:`TorchdiffeqBackend`. It differs from torchdiffeq by
rounding, which moves the step sequence a little: psi agrees to the solver's accuracy, not to
the last digit (measured below 1e-9 relative on the pendulum, against errors of ~1e-8 of
both against a tight solve).

Autograd runs through the compiled step (AOTAutograd compiles its backward), so
``sensitivity="backprop"`` is the discrete derivative of the same steps, as with torchdiffeq
(step sizes are not differentiated, in neither). The continuous adjoint stays on
``torchdiffeq.odeint_adjoint``. Nothing here is CPU-specific: inductor emits C++ on the CPU
and Triton on a GPU.

Compiling costs seconds (on 2 cores: ~30 s the first time, ~5 s from inductor's on-disk cache,
see ``experiments/benchmarks/README.md``) per model class and constants, batch shape (a second
batch size compiles once more, then any size reuses it) and grad mode, so ``compile=True``
pays over the many solves of an optimization, not for one solve. Model constants (``m``,
``g``, ...) are compiled in as guarded constants: a model whose constants change compiles
again (once; a further change reuses a version with the constant as an input), which is
correct, not stale. Dynamo keeps at most its recompile limit (8) of versions
of the one step function per process (model classes x batch shapes x grad modes) and runs
the step uncompiled past that, with a warning in the log.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time

import torch
import torchdiffeq

from tsopt.integrate.backends.base import AbstractBackend
from tsopt.integrate.backends.torch_tableaus import TABLEAUS
from tsopt.integrate.ode import BudgetSpent, Extended, ExtendedForward, Outcome, SolvePath, Task, nan_states
from tsopt.integrate.solver import COMPILED_METHODS

#: torchdiffeq's explicit adaptive Runge-Kutta methods this module takes with their tableaus
METHODS = COMPILED_METHODS
#: torchdiffeq's adaptive methods, which take the ``max_num_steps`` option
ADAPTIVE = ("dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun")
# torchdiffeq's step-size controller defaults (rk_common.RKAdaptiveStepsizeODESolver)
_SAFETY, _IFACTOR, _DFACTOR = 0.9, 10.0, 0.2
#: ``{method: (alpha, beta, c_sol, c_error)}`` as Python floats, baked into the compiled step
#: (torchdiffeq keeps them as tensors, which the compiler cannot read as constants)
_TABLEAUS = {m: TABLEAUS[m][1:] for m in METHODS}
_ORDERS = {m: TABLEAUS[m][0] for m in METHODS}


def rms_norm(tensor):
    """torchdiffeq's ``_rms_norm`` (``torchdiffeq/_impl/misc.py``, private), copied."""
    return tensor.abs().pow(2).mean().sqrt()


def select_initial_step(func, t0, y0, order, rtol, atol, norm, f0=None):
    """torchdiffeq's ``_select_initial_step`` (``torchdiffeq/_impl/misc.py``, private), copied:
    Hairer, Norsett & Wanner, Solving ODEs I, sec. II.4. Tested to equal torchdiffeq's."""
    dtype = y0.dtype
    device = y0.device
    t_dtype = t0.dtype
    t0 = t0.to(t_dtype)
    if f0 is None:
        f0 = func(t0, y0)
    scale = atol + torch.abs(y0) * rtol
    d0 = norm(y0 / scale).abs()
    d1 = norm(f0 / scale).abs()
    if d0 < 1e-5 or d1 < 1e-5:
        h0 = torch.tensor(1e-6, dtype=dtype, device=device)
    else:
        h0 = 0.01 * d0 / d1
    h0 = h0.abs()
    y1 = y0 + h0 * f0
    f1 = func(t0 + h0, y1)
    d2 = torch.abs(norm((f1 - f0) / scale) / h0)
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = torch.max(torch.tensor(1e-6, dtype=dtype, device=device), h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1.0 / float(order + 1))
    h1 = h1.abs()
    return torch.min(100 * h0, h1).to(t_dtype)


class StepFailed(Exception):
    """The solve cannot go on; the message is the reason."""


class WallTimeSpent(StepFailed):
    """The wall-time budget (``deadline``) is spent."""


def _weighted(coeffs, k):
    """``sum_j coeffs_j k_j`` over the non-zero coefficients (``None`` if there are none)."""
    acc = None
    for c, kj in zip(coeffs, k):
        if c != 0.0:
            acc = c * kj if acc is None else acc + c * kj
    return acc


def _combine(y0, dt, coeffs, k):
    """``y0 + dt * sum_j coeffs_j k_j``."""
    acc = _weighted(coeffs, k)
    return y0 if acc is None else y0 + dt * acc


def extended_rhs(system, criterion, n: int, t, s, p):
    """``[x, q]' = [f, F]`` with members outside the model's domain frozen, as
    :class:`tsopt.integrate.ode.Extended` evaluates it, less the data-dependent ``if``
    that skips the freezing when every member is valid (a graph break for the compiler)."""
    x = s[..., :n]
    f = system.rhs(t, x, p)
    out = torch.cat([f, criterion.integrand(t, x, f, p)], dim=-1)
    alive = system.valid(x, p)
    return out if alive is None else torch.where(alive[..., None], out, 0.0)


def _step(system, criterion, n: int, method: str, t0, dt, y0, f0, p, rtol, atol):
    """One step of ``method`` from ``(t0, y0)`` with ``f0 = f(t0, y0)``: ``(y1, f1, error
    ratio)``, torchdiffeq's ``_runge_kutta_step`` and ``_compute_error_ratio``."""
    alpha, beta, c_sol, c_err = _TABLEAUS[method]
    k = [f0]
    for a_i, b_i in zip(alpha, beta):
        k.append(extended_rhs(system, criterion, n, t0 + a_i * dt, _combine(y0, dt, b_i, k), p))
    fsal = c_sol[-1] == 0.0 and c_sol[:-1] == beta[-1]  # the last stage is y1 (Dormand-Prince)
    y1 = _combine(y0, dt, beta[-1], k) if fsal else _combine(y0, dt, c_sol, k)
    err = dt * _weighted(c_err, k)
    tol = atol + rtol * torch.maximum(y0.abs(), y1.abs())
    return y1, k[-1], rms_norm(err / tol)


# One compiled function for every model: the model and criterion are arguments, so dynamo
# guards their constants (a second pendulum with the same constants reuses the code). On the
# CPU inductor lowers torch.cat to views into buffers, ~80 Python-level view and allocation
# calls per step for the stages' [f, F]; as masked pointwise loads (force_pointwise_cat) the
# step takes half the time (measured 0.20 s -> 0.09 s per pendulum solve). Without SIMD code
# (cpp.vec_isa_ok) g++ compiles the step in ~10 s instead of ~25 s, and the step is as fast:
# a batch of a few designs fills no vector lanes.
# Made on first use: importing torch.compile's machinery costs ~1.5 s.
@functools.cache
def _compiled_step():
    return torch.compile(_step, fullgraph=True, options={"force_pointwise_cat": True, "cpp.vec_isa_ok": False})


def odeint(system, criterion, n: int, p, s0: torch.Tensor, t: torch.Tensor, *, method: str, rtol: float,
           atol: float, max_steps: int, deadline: float = 0.0, counter: list | None = None) -> torch.Tensor:
    """Solve ``[x, q]' = [f, F]`` from ``s0`` ``(B, m)`` over the output times ``t`` ``(T,)`` (s).

    Args:
        system, criterion: the model and its bound criterion (their ``rhs``, ``valid`` and
            ``integrand``).
        n: number of model states (the other components of ``s0`` are quadratures).
        p: prepared parameters ``{name: tensor}``; autograd flows to them and to ``s0``.
        method: one of :data:`METHODS`.
        rtol, atol: tolerances of torchdiffeq's error ratio.
        max_steps: step budget (accepted and rejected steps, as torchdiffeq's ``max_num_steps``).
        deadline: ``time.perf_counter()`` value at which to give up (0: none).
        counter: ``[k]``, increased by the right-hand-side evaluations.

    Returns:
        The states ``(T, B, m)`` at ``t``.

    Raises:
        StepFailed: step budget spent, step-size underflow or a non-finite state (the message
            is the reason); :class:`WallTimeSpent` when the deadline passed.
    """
    if method not in METHODS:
        raise ValueError(f"solver.method='{method}' has no compiled step; allowed with compile=True: {list(METHODS)}")
    order, n_stages = _ORDERS[method], len(_TABLEAUS[method][0])
    step = _compiled_step()
    dtype, device = s0.dtype, s0.device
    rtol_t = torch.tensor(rtol, dtype=dtype, device=device)
    atol_t = torch.tensor(atol, dtype=dtype, device=device)
    times = t.tolist()
    t0 = times[0]
    y, fy = s0, extended_rhs(system, criterion, n, t[0], s0, p)
    with torch.no_grad():  # step sizes are not differentiated, as in torchdiffeq past its first step
        dt = float(select_initial_step(lambda ti, yi: extended_rhs(system, criterion, n, ti, yi, p), t[0],
                                       s0.detach(), order - 1, rtol_t, atol_t, rms_norm, f0=fy.detach()))
    evaluations, n_steps = 2, 0
    out = [s0]
    try:
        for t_next in times[1:]:
            while t0 < t_next:
                if n_steps >= max_steps:
                    raise StepFailed(f"max_num_steps exceeded ({n_steps}>={max_steps})")
                if deadline and time.perf_counter() > deadline:
                    raise WallTimeSpent(f"wall time spent at t = {t0:g} s")
                n_steps += 1
                t1 = t_next if t0 + dt > t_next else t0 + dt  # land on the output time (step_t)
                h = t1 - t0
                if not h > 0.0:
                    raise StepFailed(f"underflow in dt {h}")
                try:
                    y1, f1, ratio_t = step(
                        system, criterion, n, method, torch.tensor(t0, dtype=dtype, device=device),
                        torch.tensor(h, dtype=dtype, device=device), y, fy, p, rtol_t, atol_t,
                    )
                except Exception as err:
                    if n_steps > 1:
                        raise
                    # the first step compiles (a new model, batch shape or grad mode): a model the
                    # compiler cannot take into one graph fails here (torch.compile's exception
                    # types are not public)
                    raise ValueError(
                        f"solver.compile=true: the step of {type(system).__name__} with {type(criterion).__name__} "
                        f"does not compile into one graph ({str(err).splitlines()[0] if str(err) else type(err).__name__}); "
                        "use solver.compile=false"
                    ) from err
                ratio = ratio_t.item()
                evaluations += n_stages
                if not math.isfinite(ratio):
                    raise StepFailed(f"non-finite state or error estimate at t = {t0:g} s")
                if ratio <= 1.0:
                    t0, y, fy = t1, y1, f1
                # torchdiffeq's _optimal_step_size, in floats, from the step just tried
                if ratio == 0.0:
                    dt = h * _IFACTOR
                else:
                    dt = h * min(_IFACTOR, max(_SAFETY / ratio ** (1.0 / order), 1.0 if ratio < 1.0 else _DFACTOR))
            out.append(y)
    finally:
        if counter is not None:
            counter[0] += evaluations
    return torch.stack(out)


class TorchCompiledBackend(AbstractBackend):
    """torchdiffeq's adaptive Runge-Kutta method with each step one ``torch.compile``'d graph
    (:func:`odeint`): values and ``autograd="backprop"`` (AOTAutograd compiles the backward)."""

    name = "torchdiffeq"
    kinds = ("values",)

    def solve(self, task: Task) -> Outcome:
        solver = self.solver
        path = SolvePath("torchdiffeq", "compiled_step", solver.method, "", "", solver.rtol, solver.atol, self.note)
        if task.autograd not in (None, "backprop"):
            raise ValueError(f"solver.compile=true runs values and sensitivity=backprop; got {task.autograd!r}")
        reasons = [""] * task.batch
        try:
            with contextlib.nullcontext() if task.autograd == "backprop" else torch.no_grad():
                out = odeint(
                    task.system, task.criterion, task.n, task.p, task.s0, task.t, method=solver.method, rtol=solver.rtol,
                    atol=solver.atol, max_steps=int(solver.max_steps), deadline=task.budget.deadline,
                    counter=task.counter,
                )
        except WallTimeSpent:
            out, reasons = nan_states(task), [task.budget.spent(f"torchdiffeq {solver.method}")] * task.batch
        except StepFailed as err:
            out, reasons = nan_states(task), [f"torchdiffeq {solver.method} (compiled) failed: {err}"] * task.batch
        return Outcome(out, reasons, path)


class TorchdiffeqBackend(AbstractBackend):
    """``torchdiffeq.odeint`` (values without autograd, forward tangents by the complex step,
    ``autograd="backprop"``) and ``torchdiffeq.odeint_adjoint`` (``autograd="adjoint"``: the
    continuous adjoint, on the task's dense grid, ``adjoint_params`` the task's leaves)."""

    name = "torchdiffeq"
    kinds = ("values", "forward")

    def solve(self, task: Task) -> Outcome:
        solver = self.solver
        if task.kind == "forward":
            func = ExtendedForward(task.system, task.criterion, task.p, task.p_real, task.n, task.nf, task.h, task.counter)
        elif task.kind == "values":
            func = Extended(task.system, task.criterion, task.p, task.n, task.counter)
        else:
            raise ValueError(f"the torchdiffeq backend does not solve tasks of kind {task.kind!r}")
        adjoint = task.autograd == "adjoint"
        kernel = "odeint_adjoint" if adjoint else "odeint"
        path = SolvePath("torchdiffeq", kernel, solver.method, "", "complex" if task.kind == "forward" else "",
                         solver.rtol, solver.atol, self.note)
        options = dict(solver.options)
        adjoint_options = {"norm": "seminorm"}
        if solver.method in ADAPTIVE:
            options.setdefault("max_num_steps", int(solver.max_steps))
            # Land a step on every output time: torchdiffeq otherwise reads them off its dense
            # output, which for dopri8 is a 4th-order interpolant of 8th-order steps (state errors
            # ~1e-5 at rtol 1e-8). The backward pass of odeint_adjoint takes options only from
            # adjoint_options once those are given, so it gets the grid too (adjoint gradient
            # error 5e-5 -> ~1e-8 at t_end = 100 s).
            options.setdefault("step_t", task.t)
            adjoint_options.update(max_num_steps=options["max_num_steps"], step_t=options["step_t"])
        kwargs = dict(rtol=solver.rtol, atol=solver.atol, method=solver.method, options=options)
        budget = task.budget
        forward = [True]  # the adjoint's backward pass calls func too, later, under budget.backward()

        def check_wall(module, args):
            end = budget.deadline if forward[0] else budget.backward_deadline
            if end and time.perf_counter() > end:
                raise BudgetSpent

        hook = func.register_forward_pre_hook(check_wall) if budget.deadline else None
        reasons = [""] * task.batch
        try:
            with contextlib.nullcontext() if task.autograd else torch.no_grad():
                if adjoint:
                    out = torchdiffeq.odeint_adjoint(
                        func, task.s0, task.t, adjoint_params=tuple(task.leaves), adjoint_options=adjoint_options, **kwargs
                    )
                else:
                    out = torchdiffeq.odeint(func, task.s0, task.t, **kwargs)
        except AssertionError as err:  # torchdiffeq signals step-size underflow this way
            out, reasons = nan_states(task), [f"torchdiffeq {solver.method} failed: {err}"] * task.batch
        except BudgetSpent:
            out = nan_states(task)
            reasons = [f"torchdiffeq {solver.method}: wall-time budget spent (solver.max_wall_s={solver.max_wall_s})"] * task.batch
        finally:
            forward[0] = False
            if hook is not None and not adjoint:  # the adjoint's hook stays for its backward pass
                hook.remove()
        return Outcome(out, reasons, path)
