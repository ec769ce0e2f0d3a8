"""scipy's implicit methods (Radau, BDF) on the compiled right-hand side and its exact sparse Jacobian.

Why: on the tether, DOP853's step is held at the stability limit of the chain's
damped top mode from n ~ 50 on, whose rate grows as n^2, so its cost per simulated second grows
~n^3 there (x207 from n = 10 to 100, ``experiments/benchmarks/tss_scaling.py``). An implicit
method's step is set by accuracy instead. scipy's ``Radau`` and ``BDF`` are well-kept
implementations that step in Python (~0.6-2 ms per step on the tether); what they need
from us is a cheap right-hand side and a Jacobian, and both come from the traced model
(:mod:`tsopt.integrate.trace`) without a second copy of the physics:

* the right-hand side is the compiled ``ext`` (one call per evaluation, no numpy chain);
* the Jacobian is exact: the model's forward-mode code ``jvp`` along Curtis-Powell-Reid colored
  directions (columns that share no row add up into one direction, as scipy's own sparse finite
  differences group them). The pattern is taken from two dense Jacobians (at the start and at a
  perturbed start, so that an entry that vanishes by coincidence at the start is kept); an
  entry outside it at a later state would only slow Newton, not change the solution, which
  scipy's error control sets. The criterion's rows ``F_x`` are left out (zero): they are dense
  and would defeat the coloring, and the criterion's integral feeds nothing back (the solution
  moves within the tolerance, through Newton's stopping and the error estimate). The matrix
  goes to scipy as CSC, so its LU is sparse (SuperLU) and costs ~linearly in n for the chain's
  banded structure.

Each batch member is solved alone with its own steps, as on the compiled DOP853. Forward
sensitivities integrate ``[x, q, S, S_q]`` with the ``jvp`` right-hand side and the
block-diagonal Jacobian ``diag(J, J, ...)`` (the terms d(J S)/dx are left out: scipy's Newton
iteration is a simplified one anyway, the converged stages and so the solution do not depend on
the Jacobian used). scipy controls every component, tangents included.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from tsopt.integrate.backends.base import AbstractBackend
from tsopt.integrate.backends.numba import kernels
from tsopt.integrate.backends.scipy_ivp import solve_members
from tsopt.integrate.ode import Outcome, SolvePath, Task, single_blas_thread, tangent_rows
from tsopt.integrate.trace import TracedModel

#: the implicit methods this path runs (scipy.integrate.solve_ivp's names)
METHODS = ("Radau", "BDF")


class _Model:
    """The compiled ``ext``/``valid``/``jvp`` of one traced model, the pattern of its Jacobian
    and its coloring (found once per model, at the first member's start)."""

    def __init__(self, traced: TracedModel) -> None:
        if traced.jvp_source is None:
            raise ValueError("the implicit methods need the generated forward-mode code (an op of this model has no "
                             "derivative rule)")
        self.module = kernels.load(traced, "symbolic")
        self.n, self.nf = traced.n, traced.nf
        self.m1 = self.n + self.nf
        self.rows = self.cols = self.color = None

    def dense_jacobian(self, t: float, y: np.ndarray, prow: np.ndarray) -> np.ndarray:
        """d[f, F]/d[x, q] ``(m1, m1)`` at ``y``, one direction per state component (the q
        columns are zero: neither f nor F reads q)."""
        J = np.zeros((self.m1, self.m1))
        J[:, : self.n] = self._tangents(t, y, prow, np.eye(self.n)).T
        return J

    def _tangents(self, t, y, prow, D) -> np.ndarray:
        """``[J D_k, F_x D_k]`` for the ``h`` state directions ``D`` ``(h, n)``: ``(h, m1)``."""
        n, m1 = self.n, self.m1
        h = D.shape[0]
        s = np.zeros(m1 + h * m1)
        s[:m1] = y[:m1]
        s[m1 : m1 + h * n] = D.reshape(-1)
        rows = np.zeros((1 + h, prow.shape[-1]))
        rows[0] = prow
        out = np.empty_like(s)
        self.module.jvp(t, s, rows, out)
        G = np.empty((h, m1))
        G[:, :n] = out[m1 : m1 + h * n].reshape(h, n)
        G[:, n:] = out[m1 + h * n :].reshape(h, self.nf)
        return G

    def prepare(self, t: float, y0: np.ndarray, prow: np.ndarray) -> None:
        if self.color is not None:
            return
        rng = np.random.default_rng(0)
        y1 = y0 * (1.0 + 1e-3 * rng.standard_normal(y0.shape)) + 1e-6 * rng.standard_normal(y0.shape)
        with np.errstate(all="ignore"):
            nz = (self.dense_jacobian(t, y0, prow) != 0) | (self.dense_jacobian(t, y1, prow) != 0)
        nz[:, self.n :] = False  # the q columns
        # and the q rows: the criterion's F_x is dense (the tether's energies read every
        # particle), so with it every pair of columns it reads would conflict (n_state / 2
        # colors on the tether instead of at most the band's 33). q feeds nothing back, so the
        # collocation solution does not depend on it; Newton's stopping and the error estimate
        # do (they go through the same matrix), so solutions move within the method's
        # tolerance (Radau, tether n = 100, 800 s: 13,576 -> 13,578 steps). Its q rows are zero.
        nz[self.n :, :] = False
        self.rows, self.cols = np.nonzero(nz)
        self.color = _color(nz[: self.n, : self.n])
        ncolor = int(self.color.max()) + 1 if self.n else 0
        self.directions = np.zeros((ncolor, self.n))
        self.directions[self.color, np.arange(self.n)] = 1.0

    def jacobian(self, t: float, y: np.ndarray, prow: np.ndarray) -> sp.csc_matrix:
        """The sparse Jacobian at ``y``, exact in its state rows (zero in the criterion's rows):
        one ``jvp`` call along the colored directions."""
        G = self._tangents(t, y, prow, self.directions)
        return sp.csc_matrix((G[self.color[self.cols], self.rows], (self.rows, self.cols)), shape=(self.m1, self.m1))


def _color(nz: np.ndarray) -> np.ndarray:
    """A greedy column coloring of the pattern ``nz`` ``(rows, cols)``: columns of one color
    share no row (what scipy's ``_numdiff.group_columns`` computes; that one is private)."""
    color = np.full(nz.shape[1], -1)
    used: list[np.ndarray] = []  # per color: the rows it covers
    for j in np.argsort(-nz.sum(axis=0), kind="stable"):  # densest columns first
        rows = nz[:, j]
        for c, covered in enumerate(used):
            if not (covered & rows).any():
                color[j] = c
                covered |= rows
                break
        else:
            color[j] = len(used)
            used.append(rows.copy())
    return color


_MODELS: dict[str, _Model] = {}


def model(traced: TracedModel) -> _Model:
    if traced.digest not in _MODELS:
        _MODELS[traced.digest] = _Model(traced)
    return _MODELS[traced.digest]


class _Member:
    """One member's right-hand side for :func:`tsopt.integrate.backends.scipy_ivp.solve_members` (values,
    or ``[x, q, S, S_q]`` with ``h`` tangent directions), frozen outside the model's domain."""

    def __init__(self, m: _Model, prows: np.ndarray, pv: np.ndarray, h: int, counter: list) -> None:
        self.m, self.prows, self.pv, self.h, self.counter = m, prows, pv, h, counter

    def forward(self, t, y):
        self.counter[0] += 1
        y = y[0]
        out = np.empty_like(y)
        if self.h:
            self.m.module.jvp(t, y, self.prows, out)
        else:
            self.m.module.ext(t, y, self.prows[0], out)
        if not self.m.module.valid(y, self.pv):
            out[:] = 0.0
        return out[None]

    def jac(self, t, y):
        J = self.m.jacobian(t, y, self.prows[0])
        if not self.h:
            return J
        n, nf, h = self.m.n, self.m.nf, self.h
        # [x, q, S_1..S_h, Sq_1..Sq_h]: S_k' = J S_k + ..., Sq_k' = F_x S_k + ..., with F_x left
        # out as in the values' Jacobian (the Sq rows are zero)
        return sp.block_diag([J, sp.kron(sp.identity(h), J[:n, :n]), sp.csc_matrix((h * nf, h * nf))], format="csc")


class NumbaImplicit(AbstractBackend):
    """scipy's Radau or BDF on the compiled right-hand side and its exact sparse Jacobian, every
    member alone with its own steps; values and forward tangents (generated forward-mode code).

    Args:
        solver: the settings (``method`` one of :data:`METHODS`). traced: the model's traced
            code. note: for the path.
    """

    name = "numba"
    kinds = ("values", "forward")

    def __init__(self, solver, traced: TracedModel, note: str = "") -> None:
        super().__init__(solver, note)
        self.traced = traced

    def solve(self, task: Task) -> Outcome:
        solver, traced = self.solver, self.traced
        B = task.batch
        if task.kind == "values":
            P = traced.pack(task.p, B).detach().cpu().numpy()
            PV = P
        elif task.kind == "forward":
            P = traced.pack(task.p, B * task.h).to(torch.complex128).reshape(B, task.h, -1).cpu().numpy()
            PV = traced.pack(task.p_real, B * task.h).reshape(B, task.h, -1)[:, 0].cpu().numpy()
        else:
            raise ValueError(f"the implicit methods do not solve tasks of kind {task.kind!r}")
        Y0 = np.ascontiguousarray(task.s0.detach().cpu().numpy(), dtype=np.float64)
        P, PV = np.ascontiguousarray(P), np.ascontiguousarray(PV, dtype=np.float64)
        m = model(traced)
        t = task.t
        outs, reasons, stats = [], [], {}
        with single_blas_thread():
            for b in range(B):  # one deadline (task.budget) for the whole batch, as on the compiled DOP853
                if task.kind == "forward":
                    prows = tangent_rows(P[b : b + 1])[0]
                    h = prows.shape[0] - 1
                else:
                    prows, h = P[b : b + 1].astype(np.float64), 0
                with np.errstate(all="ignore"):
                    if np.isfinite(Y0[b, : m.m1]).all():
                        m.prepare(float(t[0]), Y0[b, : m.m1], prows[0])
                member = _Member(m, np.ascontiguousarray(prows), PV[b], h, task.counter)
                sol, reason = solve_members(member, torch.from_numpy(Y0[b : b + 1]), t, solver, task.budget,
                                            jac=member.jac if m.color is not None else None, stats=stats)
                if sol is None:
                    sol = torch.full((len(t), 1, Y0.shape[1]), float("nan"), dtype=torch.float64)
                outs.append(sol[:, 0])
                reasons.append(reason[0])
        out = torch.stack(outs, dim=1).to(task.s0.device)
        path = SolvePath("numba", "implicit", solver.method, "", "jvp" if task.kind == "forward" else "", solver.rtol,
                         solver.atol, self.note)
        return Outcome(out, reasons, path, stats)
