"""torchdiffeq's adaptive Runge-Kutta methods with each whole step one ``torch.compile``'d
function: ``Solver(backend="torchdiffeq", method="dopri8", compile=True)``.

Why not torchdiffeq itself: its dopri8 step is ~40 eager torch operations around 13
evaluations of the eager right-hand side (~20 operations each), ~4 ms per step for the
4-state pendulum, nearly all of it per-operation dispatch on tensors of five numbers (issue 9:
torchdiffeq dopri8 21x the time of scipy's DOP853 on python floats). Compiling only the
right-hand side that torchdiffeq calls leaves its step logic in eager torch and saves ~15 %
(a compiled call still costs ~80 us here); torchode is slower still in eager mode. Here one
step (all stages, the solution, the error estimate and its norm) is one compiled graph, fused
by inductor into one kernel of ~6 us, and the adaptive loop runs in Python floats with one
``.item()`` per step (what remains, ~150 us per step, is the compiled function's Python
wrapper).

It is torchdiffeq's method, not a new one: its Butcher tableau, its initial step
(``_select_initial_step``), its error ratio and norm (RMS over every component of the batch,
so a batch shares its steps as in torchdiffeq), its step-size controller (safety 0.9, factors
0.2 / 10 of ``_optimal_step_size``) and a step landing on every output time, as ``step_t``
does in :func:`tsopt.integrate.backends._solve_torchdiffeq`. It differs from torchdiffeq by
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
correct, not stale. Dynamo keeps at most ``torch._dynamo.config.recompile_limit`` (8) versions
of the one step function per process (model classes x batch shapes x grad modes) and runs
the step uncompiled past that, with a warning in the log.
"""

from __future__ import annotations

import functools
import math
import time

import torch
from torchdiffeq._impl.misc import _rms_norm, _select_initial_step
from torchdiffeq._impl.odeint import SOLVERS

from tsopt.integrate.solver import COMPILED_METHODS

#: torchdiffeq's explicit adaptive Runge-Kutta methods this module takes with their tableaus
METHODS = COMPILED_METHODS
# torchdiffeq's step-size controller defaults (rk_common.RKAdaptiveStepsizeODESolver)
_SAFETY, _IFACTOR, _DFACTOR = 0.9, 10.0, 0.2


def _as_floats(method: str):
    tab = SOLVERS[method].tableau
    return (tuple(tab.alpha.tolist()), tuple(tuple(b.tolist()) for b in tab.beta), tuple(tab.c_sol.tolist()),
            tuple(tab.c_error.tolist()))


#: ``{method: (alpha, beta, c_sol, c_error)}`` as Python floats, baked into the compiled step
#: (torchdiffeq keeps them as tensors, which the compiler cannot read as constants)
_TABLEAUS = {m: _as_floats(m) for m in METHODS}
_ORDERS = {m: int(SOLVERS[m].order) for m in METHODS}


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
    :class:`tsopt.integrate.backends.Extended` evaluates it, less the data-dependent ``if``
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
    return y1, k[-1], _rms_norm(err / tol)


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
        dt = float(_select_initial_step(lambda ti, yi: extended_rhs(system, criterion, n, ti, yi, p), t[0],
                                        s0.detach(), order - 1, rtol_t, atol_t, _rms_norm, f0=fy.detach()))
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
                y1, f1, ratio_t = step(
                    system, criterion, n, method, torch.tensor(t0, dtype=dtype, device=device),
                    torch.tensor(h, dtype=dtype, device=device), y, fy, p, rtol_t, atol_t,
                )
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
    except torch._dynamo.exc.Unsupported as err:
        raise ValueError(
            f"solver.compile=true: the step of {type(system).__name__} with {type(criterion).__name__} does not "
            f"compile into one graph ({str(err).splitlines()[0]}); use solver.compile=false"
        ) from err
    finally:
        if counter is not None:
            counter[0] += evaluations
    return torch.stack(out)
