"""Speed of the tethered satellite system (issue 3's benchmark).

Prints, for n = 10, 20, 50, 100 particles (stationkeeping case, eq. 26):

- the time of one right-hand-side evaluation: tsopt's array-generic ``rhs`` on numpy (what the
  scipy backend runs) and on torch, and a plain numpy right-hand side of the same bead model
  written directly for one design (``reference_rhs`` below: same state, same physics);
- the time of one orbit with ``scipy.integrate.solve_ivp`` (DOP853, same tolerances) for tsopt's
  ``simulate`` and for the plain reference, as ratios measured in one run; the two trajectories
  agree (printed: the maximum difference of the payload offset);
- the growth of cost with n, the stiffest eigenvalue of the linearization (what limits an
  explicit method's step) and the mean step actually taken;
- the deorbit case, n = 20 for 800 s (what one optimization evaluation costs), with several
  methods and the state scaling on/off.

Usage:
    PYTHONPATH=. python experiments/benchmarks/tss_speed.py [--ns 10 20 50 100] [--horizon 5554]
        [--methods] [--rtol 1e-8 --atol 1e-6] [--repeats 300] [--deorbit-n 20] [--deorbit-t-end 800]
``--horizon`` below one orbit (5554 s) shortens the runs on slow machines; times scale linearly.
``--repeats`` is the number of right-hand-side calls per timing (the torch one makes a third of them);
``--deorbit-n`` and ``--deorbit-t-end`` shrink the deorbit case of ``--methods`` (smoke runs).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
from scipy.integrate import solve_ivp

from tsopt.dynamics.gravity import MU_EARTH
from tsopt.integrate import Solver, simulate
from tsopt.systems.tss import TetheredSatelliteSystem, linearize

SK = dict(L_T=100e3, rho_T=5.76e-3, M_P=500.0, I_P=(47.0, 38.0, 38.0), EA=2.8e5, D=2500.0, longitudinal_m=50.0)
DEORBIT = dict(L_T=20e3, rho_T=0.3e-3, M_P=170.0, I_P=(17.0, 14.0, 14.0), EA=31548.6, D=2500.0, in_plane_deg=40.0,
               longitudinal_m=5.0, t_end=800.0)


def reference_rhs(s: TetheredSatelliteSystem, EA: float, D: float, aP: float):
    """Plain numpy right-hand side of the same model (no controller), one design, 1-d state."""
    n, N, mu, W, R0 = s.n, s.N, s.mu, s.W, s.R0
    l0, m = s.l0, s.m
    c, d = EA / l0, D / l0
    I = np.array([s.I_S, s.I_P])  # noqa: E741  (the inertia, as in the equations)
    Ms = np.array([s.M_S, s.M_P])
    inv_m = np.concatenate([[1 / s.M_S], np.full(n, 1 / m), [1 / s.M_P]])[:, None]
    off = np.array([-s.h_S, aP])
    iq, iw = s.i_q, s.i_w

    def f(t, y):
        r = y[: 3 * N].reshape(N, 3)
        v = y[3 * N : 6 * N].reshape(N, 3)
        q = y[iq : iq + 8].reshape(2, 4)
        w = y[iw : iw + 6].reshape(2, 3)
        q0, q1, q2, q3 = q.T
        sq = 2.0 / (q * q).sum(1)
        R = np.empty((2, 3, 3))
        R[:, 0, 0] = 1 - sq * (q2 * q2 + q3 * q3)
        R[:, 1, 1] = 1 - sq * (q1 * q1 + q3 * q3)
        R[:, 2, 2] = 1 - sq * (q1 * q1 + q2 * q2)
        R[:, 0, 1] = sq * (q1 * q2 - q0 * q3)
        R[:, 1, 0] = sq * (q1 * q2 + q0 * q3)
        R[:, 0, 2] = sq * (q1 * q3 + q0 * q2)
        R[:, 2, 0] = sq * (q1 * q3 - q0 * q2)
        R[:, 1, 2] = sq * (q2 * q3 - q0 * q1)
        R[:, 2, 1] = sq * (q2 * q3 + q0 * q1)
        ends = [0, N - 1]
        nodes = r.copy()
        nodes_v = v.copy()
        nodes[ends] += off[:, None] * R[:, :, 0]
        nodes_v[ends] += off[:, None] * (w[:, 2:3] * R[:, :, 1] - w[:, 1:2] * R[:, :, 2])
        dd = nodes[1:] - nodes[:-1]
        dv = nodes_v[1:] - nodes_v[:-1]
        L = np.sqrt((dd * dd).sum(1))
        Ld = (dd * dv).sum(1) / L
        T = c * (L - l0) + d * Ld
        fl = (T / L)[:, None] * dd
        F = np.zeros((N, 3))
        F[:-1] += fl
        F[1:] -= fl
        co, si = math.cos(W * t), math.sin(W * t)
        Xref = np.array([R0 * co, R0 * si, 0.0])
        X = r + Xref
        r2 = (X * X).sum(1)
        acc = -mu * X / (r2 * np.sqrt(r2))[:, None] + F * inv_m + W * W * Xref
        Xb = np.einsum("kji,kj->ki", R, X[ends])
        x_, y_, z_ = Xb.T
        rr2 = (Xb * Xb).sum(1)
        k5 = 3 * mu / (rr2 * rr2 * np.sqrt(rr2))
        tau = np.stack([k5 * (I[:, 2] - I[:, 1]) * y_ * z_, k5 * (I[:, 0] - I[:, 2]) * z_ * x_,
                        k5 * (I[:, 1] - I[:, 0]) * x_ * y_], 1)
        xjx = (I * Xb * Xb).sum(1)
        sc = I.sum(1) - 5 * xjx / rr2
        F2 = -0.5 * k5[:, None] * (sc[:, None] + 2 * I) * Xb
        acc[ends] += np.einsum("kij,kj->ki", R, F2) / Ms[:, None]
        Fb = np.einsum("kji,kj->ki", R, F[ends])
        tau[:, 1] -= off * Fb[:, 2]
        tau[:, 2] += off * Fb[:, 1]
        w1, w2, w3 = w.T
        dw = np.stack([(tau[:, 0] - (I[:, 2] - I[:, 1]) * w2 * w3) / I[:, 0],
                       (tau[:, 1] - (I[:, 0] - I[:, 2]) * w3 * w1) / I[:, 1],
                       (tau[:, 2] - (I[:, 1] - I[:, 0]) * w1 * w2) / I[:, 2]], 1)
        dq = 0.5 * np.stack([-q1 * w1 - q2 * w2 - q3 * w3, q0 * w1 + q2 * w3 - q3 * w2,
                             q0 * w2 - q1 * w3 + q3 * w1, q0 * w3 + q1 * w2 - q2 * w1], 1)
        return np.concatenate([v.ravel(), acc.ravel(), dq.ravel(), dw.ravel(), np.zeros(4)])  # no controller: filter idle

    return f


def _time(fn, reps: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def rhs_costs(ns, reps=300):
    rows = []
    for n in ns:
        s = TetheredSatelliteSystem(n=n, **SK)
        p = s.prepare(s.values())
        x0 = s.initial_state(p).detach()
        pn = {k: v.detach().numpy() for k, v in p.items()}
        pt = {k: v.detach() for k, v in p.items()}
        xn = x0.numpy()
        ref = reference_rhs(s, 2.8e5, 2500.0, 0.4)
        y = xn[0].copy()
        assert np.allclose(ref(3.0, y), s.rhs(3.0, xn, pn)[0], rtol=1e-10, atol=1e-12), "reference differs"
        t_np = _time(lambda: s.rhs(3.0, xn, pn), reps)
        with torch.no_grad():
            tt = torch.tensor(3.0, dtype=torch.float64)
            t_torch = _time(lambda: s.rhs(tt, x0, pt), max(1, reps // 3))
        t_ref = _time(lambda: ref(3.0, y), reps)
        rows.append((n, t_np, t_torch, t_ref))
        print(f"n={n:4d}  rhs: tsopt/numpy {t_np * 1e6:7.0f} us  tsopt/torch {t_torch * 1e6:7.0f} us  "
              f"plain numpy {t_ref * 1e6:7.0f} us  ratio tsopt/plain {t_np / t_ref:4.2f}", flush=True)
    return rows


def orbit_costs(ns, horizon, rtol, atol):
    rows = []
    for n in ns:
        s = TetheredSatelliteSystem(n=n, t_end=horizon, **SK)
        J, *_ = linearize(s)
        lam_max = float(np.abs(np.linalg.eigvals(J)).max())
        t_eval = np.linspace(0, horizon, 11)
        t0 = time.perf_counter()
        tr = simulate(s, None, t_eval=t_eval, solver=Solver("scipy", "DOP853", rtol, atol))  # the state only
        t_ts = time.perf_counter() - t0
        y0 = tr.x[0, 0].numpy()
        ref = reference_rhs(s, 2.8e5, 2500.0, 0.4)
        t0 = time.perf_counter()
        sol = solve_ivp(ref, (0, horizon), y0, method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol)
        t_ref = time.perf_counter() - t0
        i = slice(3 * (n + 1), 3 * (n + 2))
        diff = float(np.abs(sol.y[i, -1] - tr.x[-1, 0, i].numpy()).max())
        h = horizon / (tr.nfev / 12)
        rows.append((n, t_ts, t_ref, tr.nfev, lam_max, h))
        print(f"n={n:4d}  {horizon:.0f} s: tsopt {t_ts:7.2f} s  plain {t_ref:7.2f} s  ratio {t_ts / t_ref:4.2f}  "
              f"nfev {tr.nfev:7d} (plain {sol.nfev})  mean step {h:5.2f} s  |lambda|max {lam_max:6.2f} 1/s "
              f"(h |lambda| = {h * lam_max:4.1f})  payload diff {diff:.2e} m", flush=True)
    return rows


def deorbit_methods(rtol, atol, n=20, t_end=800.0):
    print(f"\ndeorbit case, n = {n}, {t_end:g} s (one evaluation of an optimization):")
    cases = [
        ("scipy DOP853, state offset from the reference orbit", dict(), Solver("scipy", "DOP853", rtol, atol)),
        ("scipy DOP853, absolute state", dict(reference_offset=False), Solver("scipy", "DOP853", rtol, atol)),
        ("scipy RK45", dict(), Solver("scipy", "RK45", rtol, atol)),
        ("scipy LSODA", dict(), Solver("scipy", "LSODA", rtol, atol)),
        ("torchdiffeq dopri5", dict(), Solver("torchdiffeq", "dopri5", rtol, atol)),
        ("torchdiffeq dopri8", dict(), Solver("torchdiffeq", "dopri8", rtol, atol)),
    ]
    base = None
    for name, kw, solver in cases:
        s = TetheredSatelliteSystem(n=n, **{**DEORBIT, "t_end": t_end, **kw})
        t0 = time.perf_counter()
        tr = simulate(s, None, t_eval=[0.0, t_end], solver=solver)
        wall = time.perf_counter() - t0
        xP = tr.x[-1, 0, 3 * (n + 1) : 3 * (n + 2)].numpy()  # the payload
        if not s.reference_offset:
            xP = xP - np.array([s.R0 * math.cos(s.W * t_end), s.R0 * math.sin(s.W * t_end), 0.0])
        base = xP if base is None else base
        print(f"  {name:55s} {wall:7.2f} s  nfev {tr.nfev:6d}  payload offset vs first {np.abs(xP - base).max():.2e} m",
              flush=True)
    # a batch of designs is one solve: the per-operation overhead, not arithmetic, dominates
    s = TetheredSatelliteSystem(n=n, **{**DEORBIT, "t_end": t_end})
    for B in (1, 16):
        EA = torch.linspace(25e3, 40e3, B) if B > 1 else torch.tensor(31548.6)
        t0 = time.perf_counter()
        tr = simulate(s, None, {"EA": EA}, t_eval=[0.0, t_end], solver=Solver("scipy", "DOP853", rtol, atol))
        wall = time.perf_counter() - t0
        print(f"  scipy DOP853, batch of {B:2d} designs in one solve            {wall:7.2f} s  nfev {tr.nfev:6d}  "
              f"({wall / B:.2f} s per design)", flush=True)


def main(argv: list[str] | None = None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ns", type=int, nargs="+", default=[10, 20, 50, 100])
    ap.add_argument("--horizon", type=float, default=2 * math.pi / math.sqrt(MU_EARTH / (6378137.0 + 400e3) ** 3))
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--atol", type=float, default=1e-6)
    ap.add_argument("--methods", action="store_true", help="also compare methods on the deorbit case")
    ap.add_argument("--repeats", type=int, default=300, help="right-hand-side calls per timing (torch: a third)")
    ap.add_argument("--deorbit-n", type=int, default=20, help="particles of the deorbit case (--methods)")
    ap.add_argument("--deorbit-t-end", type=float, default=800.0, help="horizon of the deorbit case in s (--methods)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"tolerances rtol={a.rtol:g} atol={a.atol:g}; stationkeeping eq. (26)\n")
    rows = rhs_costs(a.ns, a.repeats)
    if len(rows) > 1:
        n0, t0 = rows[0][0], rows[0][1]
        n1, t1 = rows[-1][0], rows[-1][1]
        print(f"rhs growth n={n0}->{n1}: x{t1 / t0:.2f} for x{n1 / n0:.0f} particles "
              f"(slope d t / d n = {(t1 - t0) / (n1 - n0) * 1e6:.2f} us per particle)\n")
    orbit_costs(a.ns, a.horizon, a.rtol, a.atol)
    if a.methods:
        deorbit_methods(a.rtol, a.atol, a.deorbit_n, a.deorbit_t_end)


if __name__ == "__main__":
    main()
