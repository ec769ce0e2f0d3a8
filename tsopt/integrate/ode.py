"""What every backend integrates, stated once: the extended state, the budgets, failures, the path.

The extended state of a solve is ``[x, q]`` (the model's state and the criterion's integrals,
eq. (6)'s quadrature), for forward sensitivities ``[x, q, S, S_q]`` (``h`` tangent directions of
``n`` state and ``n_F`` integral components, direction after direction), and for second-order
sensitivities ``[x, q, S, S_q, W, W_q]`` (:mod:`tsopt.integrate.sensitivities.second_order`).
:class:`Extended` and :class:`ExtendedForward` are the array-generic right-hand sides of the first
two (numpy for scipy, torch for torchdiffeq); the compiled kernels generate the same layouts.

A solve's limits are one :class:`Budget` (steps, wall time), and a failed member is a NaN
trajectory plus its reason, never an exception or a hang. :class:`SolvePath` records what ran.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from tsopt.dynamics.base import batch_shape, namespace
from tsopt.integrate.solver import Solver

#: Complex-step size of the forward sensitivities. Any value far below sqrt(machine eps) gives
#: derivatives exact to rounding; 1e-20 keeps eps * S far from underflow for sensitivities up
#: to 1e280.
COMPLEX_STEP = 1e-20
NONFINITE_START = "non-finite initial state or right-hand side at the start"


class BudgetSpent(Exception):
    """Raised inside a right-hand side whose solve has spent its budget (caught by the backend)."""


class Budget:
    """The limits of one solve, from :class:`Solver`: ``max_steps`` and ``max_wall_s``, the
    wall time counted from this object's creation (:attr:`deadline`, a ``time.perf_counter()``
    value; 0: none).

    The adjoint's backward pass is a second integration, run later by autograd: it gets a budget
    of the same length of its own through :meth:`backward` (:attr:`backward_deadline`, 0 outside
    it), which the right-hand side's pre-hook reads once the forward pass has ended.
    """

    def __init__(self, solver: Solver) -> None:
        self.max_steps = int(solver.max_steps)
        self.max_wall_s = solver.max_wall_s
        self.deadline = self._from_now()
        self.backward_deadline = 0.0

    def _from_now(self) -> float:
        return time.perf_counter() + float(self.max_wall_s) if self.max_wall_s else 0.0

    def expired(self) -> bool:
        return bool(self.deadline) and time.perf_counter() > self.deadline

    @contextlib.contextmanager
    def backward(self):
        """Run an adjoint backward pass (``torch.autograd.grad`` through ``odeint_adjoint``)
        under ``max_wall_s`` of its own, counted from now; past it the pre-hook raises
        :class:`BudgetSpent` out of ``torch.autograd.grad``."""
        before = self.backward_deadline
        self.backward_deadline = self._from_now()
        try:
            yield
        finally:
            self.backward_deadline = before

    def spent(self, what: str) -> str:
        """The reason of a solve ``what`` (e.g. ``"scipy RK45"``) whose budget ran out."""
        if self.expired():
            return f"{what}: wall-time budget spent (solver.max_wall_s={self.max_wall_s})"
        return f"{what}: step budget spent (solver.max_steps={self.max_steps})"


@dataclass(frozen=True)
class SolvePath:
    """What one solve ran, as :func:`tsopt.integrate.simulation` chose it.

    Attributes:
        backend: ``"numba"``, ``"scipy"`` or ``"torchdiffeq"``.
        kernel: the integrator loop: ``"dop853"`` (compiled DOP853), ``"implicit"`` (scipy's
            Radau/BDF on the compiled right-hand side), ``"solve_ivp"``, ``"odeint"``,
            ``"odeint_adjoint"`` or ``"compiled_step"`` (torch.compile'd steps).
        method: the integration method (``"DOP853"``, ``"dopri8"``, ...).
        gradient: the gradient method (``"none"``, ``"forward"``, ``"backprop"``, ``"adjoint"``,
            ``"second_order"``).
        tangents: how tangents were evaluated: ``"jvp"``, ``"dual"`` (generated forward-mode
            code), ``"complex"`` (complex step), ``""`` without tangents.
        rtol, atol: the tolerances.
        note: why this path where a choice was made (e.g. what stopped a trace).
        threads: the threads the compiled DOP853 spreads a batch over (``Solver.threads``, else
            numba's thread count, which a parallel sweep caps per job: ``tsopt.cli``); 0 for the
            other backends.
    """

    backend: str
    kernel: str
    method: str
    gradient: str
    tangents: str = ""
    rtol: float = 0.0
    atol: float = 0.0
    note: str = ""
    threads: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def describe(self) -> str:
        parts = [f"backend={self.backend}", f"kernel={self.kernel}", f"method={self.method}", f"gradient={self.gradient}"]
        if self.tangents:
            parts.append(f"tangents={self.tangents}")
        parts.append(f"rtol={self.rtol:g} atol={self.atol:g}")
        if self.threads:
            parts.append(f"threads={self.threads}")
        return " ".join(parts) + (f" ({self.note})" if self.note else "")


#: the share of the available memory (``MemAvailable``) a batch may plan to use: the estimate is
#: rough (:func:`solve_bytes`), and the rest of the process and the machine need some too
MEMORY_SHARE = 0.8
#: estimates below this many bytes are not checked: reading ``/proc/meminfo`` costs ~0.05 ms, a
#: sixth of a pendulum solve's Python setup, and a process that cannot find 64 MiB fails anyway
MEMORY_FLOOR = 64 * 2**20


def solve_bytes(batch: int, columns: int, points: int, n_values: int, directions: int = 0) -> int:
    """Bytes a batched solve holds at its peak (an estimate, to refuse a batch before allocating it).

    ``batch`` members of ``columns`` extended-state components (``[x, q]``, with forward
    sensitivities ``[x, q, S, S_q]``: ``(1 + h) (n + n_F)``) at ``points`` saved times, in float64,
    twice (the backend's ``(B, T, m)`` output and the trajectory's ``(T, B, m)`` copy), plus per
    member 24 bytes per state column and parameter value (``n_values``) per direction (the start, the
    packed and prepared parameters, the complex-step rows, psi and the failure flags).

    Calibrated on the tuned mass damper (compiled DOP853, peak RSS growth of one ``simulate``, torch
    2.13, numba 0.68; 5 columns, 6 parameter values): values at 2 points 328 B per member (estimate
    424), at 20 points 1.77 kB (1.86), at 200 points 16.2 B per member, column and point (estimate 16
    plus the per-member term); forward sensitivities of 2 directions at 2 points 1.16 kB per member
    (estimate 1.27), at 200 points 16.3 B per member, column and point. Autograd (backprop,
    adjoint) keeps more than this; the estimate is a lower bound there.
    """
    per_member = 16 * columns * points + 24 * (1 + directions) * (columns // (1 + directions) + n_values)
    return int(batch) * per_member


def available_memory() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (bytes), or None where there is none (not Linux)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(subject: str, nbytes: float, detail: str, fix: str) -> None:
    """Refuse, before allocating any of it, work that needs more than :data:`MEMORY_SHARE` of the
    available memory: one line naming ``subject`` (the setting and its value), the estimate and what
    it is made of (``detail``), what is allowed, and ``fix``. No check where the available memory is
    unknown, or where ``nbytes`` is below :data:`MEMORY_FLOOR`."""
    if nbytes < MEMORY_FLOOR:
        return
    available = available_memory()
    if available is None or nbytes <= MEMORY_SHARE * available:
        return
    gib = 2.0**30
    raise ValueError(
        f"{subject} needs about {nbytes / gib:.3g} GiB ({detail}), more than the {MEMORY_SHARE * available / gib:.3g} GiB "
        f"allowed ({MEMORY_SHARE:.0%} of the {available / gib:.3g} GiB MemAvailable); {fix}"
    )


def batch_size(values: Mapping[str, torch.Tensor]) -> int:
    """``B`` of parameter values that are each 0-d or ``(B,)``
    (:func:`tsopt.dynamics.base.batch_shape`, ~5x cheaper than ``torch.broadcast_shapes``)."""
    shape = batch_shape(values)
    if len(shape) > 1:
        raise ValueError(f"design parameters must be 0-d or (B,); got batch shape {tuple(shape)}")
    return shape[0] if shape else 1


def to_numpy(p: Mapping[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in p.items()}


def freeze(xp, out, alive):
    """Zero the derivative of batch members outside the model's domain (``alive`` False)."""
    return out if alive is None or bool(alive.all()) else xp.where(alive[..., None], out, 0.0)


@functools.cache
def _blas():
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()  # inspecting the loaded libraries once costs ~10 ms


def single_blas_thread():
    """One BLAS thread for the block: scipy's steps are ``np.dot`` on ``(stages, B n)`` arrays,
    where OpenBLAS's threads fight (a 1024-design solve 5x slower with its default threads)."""
    return _blas().limit(limits=1, user_api="blas")


def tangent_rows(P: np.ndarray) -> np.ndarray:
    """The complex-step parameter rows ``(B, h, n_p)`` of the forward path as the generated
    forward-mode code reads them: ``(B, 1 + h, n_p)`` real, the values, then the tangent of
    each direction."""
    out = np.empty((P.shape[0], 1 + P.shape[1], P.shape[2]))
    out[:, 0] = P[:, 0].real
    out[:, 1:] = P.imag / COMPLEX_STEP
    return out


class Extended(nn.Module):
    """``[x, q]' = [f, F]`` with members outside the model's domain frozen (an ``nn.Module`` for
    ``odeint_adjoint``). Array-generic: evaluates in numpy (scipy) or torch, whichever ``s`` is."""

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


class ExtendedForward(nn.Module):
    """``[x, q, S, S_q]'`` with the tangents by one batched complex-step evaluation:
    ``f_x S + f_p = Im f(x + i eps S, p + i eps e_j) / eps`` for every direction ``j`` of every
    member (``pc``: the complex-step parameters, ``B h`` rows)."""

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
        return freeze(xp, out, self.system.valid(x, self.p_real))


@dataclass
class Task:
    """One integration a gradient method hands to a backend.

    Attributes:
        system, criterion: the model and its bound criterion.
        s0: the extended start ``(B, m)``. t: output times ``(T,)`` (s).
        p: prepared parameters the right-hand side reads (real; for ``kind="forward"`` the
            complex-step parameters of ``B h`` rows).
        p_real: real prepared parameters (the domain test).
        kind: ``"values"`` (``[x, q]``), ``"forward"`` (``[x, q, S, S_q]``, ``h`` directions) or
            ``"second_order"`` (``rows``: the second-order parameter rows).
        h: tangent directions per member.
        autograd: torch backends: ``None``, ``"backprop"`` or ``"adjoint"``.
        leaves: the tensors the adjoint differentiates with respect to.
        rows: second-order parameter rows ``(B, 1 + h, n_p + h)`` complex.
        budget: the solve's :class:`Budget`. counter: ``[evaluations]``, increased by the backend.
    """

    system: object
    criterion: object
    s0: torch.Tensor
    t: torch.Tensor
    p: Mapping[str, torch.Tensor]
    p_real: Mapping[str, torch.Tensor]
    budget: Budget
    counter: list
    kind: str = "values"
    h: int = 0
    autograd: str | None = None
    leaves: tuple = ()
    rows: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.system.n_state

    @property
    def nf(self) -> int:
        return self.criterion.n_integrands

    @property
    def batch(self) -> int:
        return self.s0.shape[0]


@dataclass
class Outcome:
    """A backend's answer: the extended states ``(T, B, m)`` (NaN where a member failed), a
    reason per member (``""`` where it succeeded or left the model's domain, which the caller
    reports with the model's own reason), the path that ran and what it cost (``stats``: steps
    summed over the members, and for scipy's implicit methods ``njev``/``nlu``, where known)."""

    out: torch.Tensor
    reasons: list[str]
    path: SolvePath
    stats: dict = dataclasses.field(default_factory=dict)


def nan_states(task: Task) -> torch.Tensor:
    return torch.full((len(task.t),) + tuple(task.s0.shape), float("nan"), dtype=task.s0.dtype, device=task.s0.device)
