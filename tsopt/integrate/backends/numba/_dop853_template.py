"""DOP853 solver kernels, compiled by numba for one traced model (a template).

Not imported as it is: :mod:`tsopt.integrate.backends.numba.kernels` writes a module made of the
traced model's ``ext``/``valid`` (:mod:`tsopt.integrate.trace`), ``N``/``NF`` (state and
integrand sizes), the binding of ``f`` (what the solver integrates: the values ``ext``, the
forward sensitivities ``jvp``/``dual``/``fwd``, or the second-order ones ``sofwd``) and this
file, into the kernel cache directory, so that numba caches the machine code on disk
(``cache=True`` needs a module file): a model's first solve compiles for ~5 s (the pendulum;
the 3-particle tether's jvp kernel ~13 s), later processes load the cache.

Explicit loops, no numpy array expressions (``y[:ne] / scale``, ``np.sum``, ``ys[1:] = np.nan``):
each of those instantiates numba's broadcasting machinery and cost ~4 s of compilation per kernel
module (0.56-0.69x the compile time of a values kernel, the same machine code's outputs bit for
bit: experiments/benchmarks/compile_time.py --against 42a5963). The loops add in index order, as
numba's ``np.sum`` does, so the sums are the same bits.

A line-by-line port of scipy's DOP853 (scipy/integrate/_ivp/rk.py: ``rk_step``,
``_estimate_error_norm``, ``_step_impl``, ``_dense_output_impl``, ``Dop853DenseOutput``;
common.py: ``select_initial_step``) with scipy's coefficient tables (copied, and tested to equal
scipy's); see :mod:`tsopt.integrate.backends.numba.dop853` for why.

numpy's error model throughout, the model's code included (:mod:`tsopt.integrate.backends.numba.kernels`):
a real division by zero is inf or NaN, and the member fails as non-finite (a reason, not an
exception out of a batch; the solver's own divisions are guarded; numba's complex division
raises under any error model, which :func:`~tsopt.integrate.backends.numba.dop853.solve_batch`
handles); no zero check is compiled into the real divisions: the kernel call 0.87-0.92x
(pendulum, tether; experiments/benchmarks/error_model.py).
"""
# ruff: noqa: F821  (ext, valid, f, N, NF are bound by the generated module this text is appended to)
import math
import time

import numba
import numpy as np

from tsopt.integrate.backends.numba import tableau as _coef
from tsopt.integrate.ode import COMPLEX_STEP

OK, INVALID, TOO_SMALL, BUDGET, NONFINITE, WALL = 0, 1, 2, 3, 4, 5
_NS = _coef.N_STAGES  # 12
_A = np.ascontiguousarray(_coef.A)  # (16, 16), rows 13..15 are the dense-output stages
_B = np.ascontiguousarray(_coef.B)
_C = np.ascontiguousarray(_coef.C)
_E3 = np.ascontiguousarray(_coef.E3)
_E5 = np.ascontiguousarray(_coef.E5)
_D = np.ascontiguousarray(_coef.D)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_ERR_EXP = -1.0 / 8.0  # DOP853's error estimator order is 7


@numba.njit(cache=True, error_model="numpy")
def _fill(ys, j, v):
    """Rows j.. of ys set to v (explicit loops: numpy's array expressions cost compile time)."""
    for jj in range(j, ys.shape[0]):
        for i in range(ys.shape[1]):
            ys[jj, i] = v


@numba.njit(cache=True, error_model="numpy")
def _hold(ys, j, y):
    """Rows j.. of ys set to the state y."""
    for jj in range(j, ys.shape[0]):
        for i in range(ys.shape[1]):
            ys[jj, i] = y[i]


@numba.njit(cache=True, error_model="numpy")
def _finite(v):
    for i in range(v.shape[0]):
        if not math.isfinite(v[i]):
            return False
    return True


@numba.njit(cache=True, error_model="numpy")
def fwd(t, s, pc, out):
    """[x, q, S, S_q]' by the complex step: one complex parameter row of pc per direction."""
    h = pc.shape[0]
    m1 = N + NF
    z = np.empty(N, dtype=np.complex128)
    g = np.empty(m1, dtype=np.complex128)
    for j in range(h):
        for i in range(N):
            z[i] = complex(s[i], COMPLEX_STEP * s[m1 + j * N + i])
        ext(t, z, pc[j], g)
        if j == 0:
            for i in range(m1):
                out[i] = g[i].real
        for i in range(N):
            out[m1 + j * N + i] = g[i].imag / COMPLEX_STEP
        for i in range(NF):
            out[m1 + h * N + j * NF + i] = g[N + i].imag / COMPLEX_STEP



@numba.njit(cache=True, error_model="numpy")
def _now():
    with numba.objmode(now="float64"):
        now = time.perf_counter()
    return now


@numba.njit(cache=True, error_model="numpy")
def _stages(first, last, t, y, p, h, K, ytmp):
    """Runge-Kutta stages first..last-1 into K (scipy's rk_step loop; 13..15: dense output)."""
    m = y.shape[0]
    for s in range(first, last):
        # components innermost (contiguous, vectorizable); each component's sum in the same order
        for i in range(m):
            ytmp[i] = 0.0
        for r in range(s):
            a = _A[s, r]
            if a == 0.0:  # 16 of DOP853's 66 stage coefficients (exact: x + 0 * k == x)
                continue
            for i in range(m):
                ytmp[i] += K[r, i] * a
        for i in range(m):
            ytmp[i] = y[i] + ytmp[i] * h
        f(t + _C[s] * h, ytmp, p, K[s])


@numba.njit(cache=True, error_model="numpy")
def solve(y0, p, pv, t_eval, rtol, atol, max_steps, deadline, ne, ys):
    """One member: writes its outputs at t_eval into ys; returns (status, nfev, steps).

    The error norm and the initial step control the first ``ne`` components: all of them, or
    the values ``[x, q]`` only (``N + NF``), so that forward sensitivities ride on the values'
    steps (CVODES' ``errconS = False``; see tsopt.integrate.backends.numba.kernels)."""
    m = y0.shape[0]
    T = t_eval.shape[0]
    K = np.empty((16, m))
    t = t_eval[0]
    tb = t_eval[T - 1]
    y = np.empty(m)
    for i in range(m):
        y[i] = y0[i]
        ys[0, i] = y0[i]
    f(t, y, p, K[0])
    nfev = 1
    if not (_finite(y) and _finite(K[0])):
        _fill(ys, 1, np.nan)
        return NONFINITE, nfev, 0
    if not valid(y, pv):
        _hold(ys, 1, y)
        return INVALID, nfev, 0
    # initial step, scipy.integrate._ivp.common.select_initial_step, on the controlled components
    interval = abs(tb - t)
    # numba's np.sum adds in index order, as these loops do: the same bits
    s0 = 0.0
    s1 = 0.0
    scale = np.empty(ne)
    for i in range(ne):
        scale[i] = atol + abs(y[i]) * rtol
        v = y[i] / scale[i]
        s0 += v * v
        v = K[0, i] / scale[i]
        s1 += v * v
    d0 = math.sqrt(s0 / ne)
    d1 = math.sqrt(s1 / ne)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, interval)
    ytmp = np.empty(m)
    for i in range(m):
        ytmp[i] = y[i] + h0 * K[0, i]
    f(t + h0, ytmp, p, K[1])
    nfev += 1
    s2 = 0.0
    for i in range(ne):
        v = (K[1, i] - K[0, i]) / scale[i]
        s2 += v * v
    d2 = math.sqrt(s2 / ne) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1.0 / 8.0)
    h_abs = min(100 * h0, h1, interval)
    if not math.isfinite(h_abs):
        _fill(ys, 1, np.nan)
        return NONFINITE, nfev, 0
    j = 1
    steps = 0
    y_new = np.empty(m)
    err5 = np.empty(ne)
    err3 = np.empty(ne)
    F = np.empty((7, m))
    while t < tb:
        if steps >= max_steps:
            _fill(ys, j, np.nan)
            return BUDGET, nfev, steps
        if deadline > 0.0 and steps % 1024 == 1023 and _now() > deadline:
            _fill(ys, j, np.nan)
            return WALL, nfev, steps
        steps += 1
        min_step = 10.0 * abs(np.nextafter(t, np.inf) - t)
        if h_abs < min_step:
            h_abs = min_step
        rejected = False
        while True:
            if not h_abs >= min_step:  # also catches a NaN step
                _fill(ys, j, np.nan)
                return TOO_SMALL, nfev, steps
            t_new = t + h_abs
            if t_new > tb:
                t_new = tb
            h = t_new - t
            h_abs = abs(h)
            _stages(1, _NS, t, y, p, h, K, ytmp)
            for i in range(m):
                y_new[i] = 0.0
            for r in range(_NS):
                b = _B[r]
                if b == 0.0:
                    continue
                for i in range(m):
                    y_new[i] += K[r, i] * b
            for i in range(m):
                y_new[i] = y[i] + h * y_new[i]
            f(t + h, y_new, p, K[_NS])
            nfev += _NS
            for i in range(ne):
                err5[i] = 0.0
                err3[i] = 0.0
            for r in range(_NS + 1):
                c5 = _E5[r]
                c3 = _E3[r]
                if c5 == 0.0 and c3 == 0.0:
                    continue
                for i in range(ne):
                    err5[i] += K[r, i] * c5
                    err3[i] += K[r, i] * c3
            for i in range(ne):
                sc = atol + max(abs(y[i]), abs(y_new[i])) * rtol
                err5[i] = err5[i] / sc
                err3[i] = err3[i] / sc
            e5 = 0.0
            e3 = 0.0
            for i in range(ne):
                e5 += err5[i] * err5[i]
                e3 += err3[i] * err3[i]
            if e5 == 0.0 and e3 == 0.0:
                err = 0.0
            else:
                err = h_abs * e5 / math.sqrt((e5 + 0.01 * e3) * ne)
            if err < 1.0:
                if err == 0.0:
                    factor = _MAX_FACTOR
                else:
                    factor = min(_MAX_FACTOR, _SAFETY * err ** _ERR_EXP)
                if rejected:
                    factor = min(1.0, factor)
                h_abs *= factor
                break
            # a NaN error norm shrinks the step as scipy's max(MIN_FACTOR, nan) does
            fac = _SAFETY * err ** _ERR_EXP
            h_abs *= fac if fac > _MIN_FACTOR else _MIN_FACTOR
            rejected = True
        # dense output at the output times in (t, t_new], scipy's Dop853DenseOutput
        if j < T and t_eval[j] <= t_new:
            _stages(_NS + 1, 16, t, y, p, h, K, ytmp)
            nfev += 3
            for i in range(m):
                dy = y_new[i] - y[i]
                F[0, i] = dy
                F[1, i] = h * K[0, i] - dy
                F[2, i] = 2.0 * dy - h * (K[_NS, i] + K[0, i])
                for q in range(4):
                    acc = 0.0
                    for r in range(16):
                        if _D[q, r] != 0.0:
                            acc += _D[q, r] * K[r, i]
                    F[3 + q, i] = h * acc
            while j < T and t_eval[j] <= t_new:
                x = (t_eval[j] - t) / h
                for i in range(m):
                    v = 0.0
                    for q in range(6, -1, -1):
                        v += F[q, i]
                        if (6 - q) % 2 == 0:
                            v *= x
                        else:
                            v *= 1.0 - x
                    ys[j, i] = v + y[i]
                j += 1
        t = t_new
        for i in range(m):
            y[i] = y_new[i]
            K[0, i] = K[_NS, i]
        if not valid(y, pv):
            _hold(ys, j, y)
            return INVALID, nfev, steps
    return OK, nfev, steps



@numba.njit(cache=True, nogil=True, error_model="numpy")
def solve_range(Y0, P, PV, t_eval, rtol, atol, max_steps, deadline, ne, lo, hi, out, status, nfev, steps):
    """Members lo..hi-1, each its own solo solve, into ``out``, ``status``, ``nfev``, ``steps``.

    Without the GIL, so that threads solve disjoint ranges of one batch at once
    (:mod:`tsopt.integrate.backends.numba.dop853`); numba's own ``prange`` would cost ~9 s more
    compilation per kernel (its parfors pass) for the same work."""
    for b in range(lo, hi):
        st, nf, ns = solve(Y0[b], P[b], PV[b], t_eval, rtol, atol, max_steps, deadline, ne, out[b])
        status[b] = st
        nfev[b] = nf
        steps[b] = ns
