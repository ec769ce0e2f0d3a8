"""The compiled backend: scipy's DOP853, per batch member, compiled with numba.

Why our own integrator loop: scipy's ``solve_ivp`` runs its step loop in Python (~40 us per
step at any problem size) and treats a batch as one big system, so the stiffest member sets
every member's step and the error norm averaged over the batch lets single members' accuracy
slip. No maintained library gives a compiled explicit Runge-Kutta solver with a solo step
sequence per member that numba code can call (numbalsoda does not build here, numbakit-ode
fails on current numba; torchode runs in eager torch, whose per-op dispatch is the cost we are
removing). So the template ports scipy's DOP853 step, error norm, initial step selection and
dense output line by line (scipy/integrate/_ivp/rk.py, common.py), with scipy's coefficient
tables, and runs it once per member with that member's own step sequence: each member is
exactly as accurate as a solo scipy solve (tested to agree with scipy's DOP853 to rounding)
and the batch is a loop over members (``prange`` over the cores).

The right-hand side is the model's own, traced into scalar code by :mod:`tsopt.integrate.trace`.
Forward sensitivities integrate ``[x, q, S, S_q]``; their right-hand side is the traced model's
forward-mode derivative code (``jvp``: the values once, then every direction's tangent in real
arithmetic, sharing the values' subexpressions), or the complex step of ``ext`` (one complex
evaluation per direction) where ``Solver.tangents`` says so or a model uses an op without a
derivative rule. Both are exact derivatives of the same discrete scheme; on the 20-bead tether
one evaluation with two directions costs 2.5 us by ``jvp``, 8.9 us by the complex step, 0.55 us
for the values alone.

The error norm controls the first ``ne`` components: all of them (``Solver.control_tangents``,
the default, as scipy and CVODES' ``errconS = True`` do), or the values ``[x, q]`` only, so that
forward sensitivities take the values solve's steps (``errconS = False``). The latter saves the
20-bead tether 31 % of its evaluations over 800 s and makes the directions separable: a member
whose directions are solved in groups (:func:`direction_groups`, one thread each where a batch
leaves threads idle) gives the same values and tangents bit for bit. Members of one direction
each run ``dual``, the same forward-mode statements emitted in one pass (each tangent right after
its value), which keeps fewer values live than ``jvp``'s values-then-tangent-loop layout; its
output is ``jvp``'s bit for bit.

Budgets: every member has a step budget (``max_steps``) and the solver's minimum step (10 ulp
of t); a non-finite start or right-hand side, a step too small, or a spent budget ends that
member with a status, never a hang or an exception.
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from tsopt.integrate.backends.base import AbstractBackend
from tsopt.integrate.backends.numba import kernels
from tsopt.integrate.ode import Outcome, SolvePath, Task, tangent_rows
from tsopt.integrate.trace import TracedModel


def direction_groups(B: int, h: int, threads: int, split: bool = True) -> int:
    """How many groups the ``h`` tangent directions of ``B`` members are solved in.

    Where the error norm controls the values only (``Solver.control_tangents`` False), a
    member's steps do not depend on which directions ride along: a member solved once per group
    of directions gives bit for bit the values and the tangents of one solve with all of them.
    Where a batch leaves threads idle (one L-BFGS-B design on 2 cores), each group runs on its
    own thread: the values are computed once per group (more CPU), the wall time falls to about
    the cost of the largest group. 1 where the batch already fills the threads, or ``split`` is
    False (``Solver.split_directions``)."""
    if not split or h < 2 or B >= threads:
        return 1
    return min(h, max(1, threads // B))


def split_directions(Y0: np.ndarray, P: np.ndarray, n: int, nf: int, groups: int):
    """``(Y0, P)`` of ``B`` members with ``h`` directions (``[x, q, S, S_q]`` rows, ``(B, h,
    n_p)`` parameter rows) as ``B * groups`` members of ``c = ceil(h / groups)`` directions
    each, member ``b`` first; a last group short of ``c`` is padded with zero directions."""
    B, h = P.shape[0], P.shape[1]
    c = -(-h // groups)
    m1 = n + nf
    S = np.zeros((B, groups * c, n))
    Sq = np.zeros((B, groups * c, nf))
    S[:, :h] = Y0[:, m1 : m1 + h * n].reshape(B, h, n)
    Sq[:, :h] = Y0[:, m1 + h * n :].reshape(B, h, nf)
    Pp = np.empty((B, groups * c, P.shape[2]), dtype=P.dtype)
    Pp[:, :h] = P
    Pp[:, h:] = P[:, :1].real  # zero tangent
    Ys = np.concatenate([
        np.repeat(Y0[:, None, :m1], groups, axis=1),
        S.reshape(B, groups, c * n),
        Sq.reshape(B, groups, c * nf),
    ], axis=2)
    return np.ascontiguousarray(Ys.reshape(B * groups, -1)), np.ascontiguousarray(Pp.reshape(B * groups, c, -1))


def join_directions(out: np.ndarray, status: np.ndarray, B: int, h: int, n: int, nf: int, groups: int):
    """The outputs ``(B * groups, T, m)`` of :func:`split_directions`' members as ``(B, T,
    m1 + h (n + nf))`` rows of ``B`` members, and one status per member (its first failure)."""
    c = -(-h // groups)
    m1 = n + nf
    T = out.shape[1]
    o = out.reshape(B, groups, T, -1)
    S = o[..., m1 : m1 + c * n].reshape(B, groups, T, c, n).transpose(0, 2, 1, 3, 4).reshape(B, T, groups * c, n)
    Sq = o[..., m1 + c * n :].reshape(B, groups, T, c, nf).transpose(0, 2, 1, 3, 4).reshape(B, T, groups * c, nf)
    joined = np.concatenate([o[:, 0, :, :m1], S[:, :, :h].reshape(B, T, h * n), Sq[:, :, :h].reshape(B, T, h * nf)],
                            axis=2)
    st = status.reshape(B, groups)
    first = np.where((st != kernels.OK).any(axis=1), st[np.arange(B), np.argmax(st != kernels.OK, axis=1)], kernels.OK)
    return joined, first


@functools.cache
def _pool(threads: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=threads, thread_name_prefix="tsopt-dop853")


def solve_batch(module, Y0, P, PV, t_eval, rtol, atol, max_steps, deadline, ne, threads: int):
    """Every member of ``Y0`` ``(B, m)`` its own solo solve by the kernel ``module``'s
    ``solve_range``, the members in chunks over ``threads`` threads (the kernel runs without the
    GIL); returns the outputs ``(B, T, m)`` and per member the status, evaluations and steps.

    The kernels run under numpy's error model, so a real division by zero gives inf; numba's
    complex division raises ``ZeroDivisionError`` under any error model (the complex-step
    tangents, the second-order kernels). Where that happens the members are solved again one
    by one, and the one that raised fails with :data:`~tsopt.integrate.backends.numba.kernels.ZERO_DIVISION`
    (its outputs NaN after the start), never the whole batch."""
    B, m = Y0.shape
    out = np.empty((B, t_eval.shape[0], m))
    status, nfev, steps = (np.empty(B, dtype=np.int64) for _ in range(3))
    args = (Y0, P, PV, t_eval, rtol, atol, max_steps, deadline, ne)
    try:
        if threads <= 1 or B == 1:
            module.solve_range(*args, 0, B, out, status, nfev, steps)
            return out, status, nfev, steps
        # a few chunks per thread: members differ in cost (a failing one stops early), so a thread
        # that finishes takes the next chunk
        size = max(1, -(-B // (4 * threads)))
        jobs = [_pool(threads).submit(module.solve_range, *args, lo, min(B, lo + size), out, status, nfev, steps)
                for lo in range(0, B, size)]
        for job in jobs:
            job.result()
    except ZeroDivisionError:
        for b in range(B):
            try:
                module.solve_range(*args, b, b + 1, out, status, nfev, steps)
            except ZeroDivisionError:
                out[b, 0], out[b, 1:] = Y0[b], np.nan
                status[b], nfev[b], steps[b] = kernels.ZERO_DIVISION, 0, 0
    return out, status, nfev, steps


class NumbaDOP853(AbstractBackend):
    """The compiled DOP853 of one traced model (values, forward and second-order tangents).

    Args:
        solver: the settings (``method="DOP853"``).
        traced: the model's traced code (:func:`tsopt.integrate.backends.traced`).
        note: why this backend, for the path.
    """

    name = "numba"
    kinds = ("values", "forward", "second_order")

    def __init__(self, solver, traced: TracedModel, note: str = "") -> None:
        super().__init__(solver, note)
        self.traced = traced

    @property
    def threads(self) -> int:
        return self.solver.threads or kernels.numba_threads()

    def _tangent_mode(self, task: Task, one_direction: bool) -> tuple[str, str]:
        """The kernel mode of a forward task and the path's name for its tangents."""
        if self.solver.tangents == "symbolic" and self.traced.jvp_source is not None:
            if one_direction and self.traced.dual_source is not None:
                return "dual", "dual"  # members of one direction each: the one-pass tangents, bit for bit jvp's
            return "symbolic", "jvp"
        return "complex", "complex"

    def solve(self, task: Task) -> Outcome:
        solver, traced = self.solver, self.traced
        B = task.batch
        Y0 = np.ascontiguousarray(task.s0.detach().cpu().numpy(), dtype=np.float64)
        t_np = np.ascontiguousarray(task.t.detach().cpu().numpy(), dtype=np.float64)
        note = self.note
        if task.kind == "values":
            P = np.ascontiguousarray(traced.pack(task.p, B).detach().cpu().numpy(), dtype=np.float64)
            PV, mode, tangents, groups = P, "values", "", 1
        elif task.kind == "forward":
            h = task.h
            P = np.ascontiguousarray(traced.pack(task.p, B * h).to(torch.complex128).reshape(B, h, -1).cpu().numpy())
            PV = np.ascontiguousarray(traced.pack(task.p_real, B * h).reshape(B, h, -1)[:, 0].cpu().numpy(),
                                      dtype=np.float64)
            groups = 1
            if not solver.control_tangents:
                groups = direction_groups(B, h, self.threads, solver.split_directions)
            if groups > 1:  # idle threads: the directions in groups, one thread each (bit for bit the same)
                Y0, P = split_directions(Y0, P, traced.n, traced.nf, groups)
                PV = np.ascontiguousarray(np.repeat(PV, groups, axis=0))
                note = (note + "; " if note else "") + f"{h} directions in {groups} groups over idle threads"
            mode, tangents = self._tangent_mode(task, groups > 1 and P.shape[1] == 1)
            if solver.tangents == "symbolic" and tangents == "complex":
                note = (note + "; " if note else "") + "no derivative rule for an op of the model: the complex step"
            if mode in ("symbolic", "dual"):  # the generated code reads real parameter rows and their tangents
                P = tangent_rows(P)
        elif task.kind == "second_order":
            P = task.rows
            PV = np.ascontiguousarray(traced.pack(task.p_real, B).detach().cpu().numpy(), dtype=np.float64)
            mode, tangents, groups = "second_order", "jvp+complex", 1
        else:
            raise ValueError(f"the compiled DOP853 does not solve tasks of kind {task.kind!r}")
        module = kernels.load(traced, mode)
        # the components the error norm controls: all, or the values [x, q] only
        ne = Y0.shape[1] if solver.control_tangents else traced.n + traced.nf
        out, status, nfev, steps = solve_batch(
            module, Y0, P, PV, t_np, float(solver.rtol), float(solver.atol), int(solver.max_steps), task.budget.deadline,
            ne, self.threads,
        )
        if groups > 1:
            out, status = join_directions(out, status, B, task.h, traced.n, traced.nf, groups)
        task.counter[0] += int(nfev.sum())
        reasons = [kernels.REASONS.get(int(st), "").format(max_steps=solver.max_steps, max_wall_s=solver.max_wall_s)
                   for st in status]
        sol = torch.from_numpy(np.ascontiguousarray(out.transpose(1, 0, 2))).to(task.s0.device)
        path = SolvePath("numba", "dop853", "DOP853", "", tangents, solver.rtol, solver.atol, note, self.threads)
        return Outcome(sol, reasons, path, {"steps": int(steps.sum()), "nfev": int(nfev.sum())})
