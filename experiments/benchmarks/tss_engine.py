"""The tether on the simulation engine (issue 11, section 1): where the time goes and what each lever buys.

The model of the Table 2 study (``conf/system/tss_longitudinal.yaml``: deorbit back-swing, winch
law (29) on, criterion (30)) is simulated

1. once (n = 20, 800 s) on the scipy backend (the numpy right-hand side: the path every tether run
   took before the right-hand side traced) and on the compiled backend (the same ``rhs``, traced
   and compiled by numba, :mod:`tsopt.integrate.backends.numba.kernels`); both are compared with a tight run
   (rtol 1e-12) on the payload depth over the whole horizon;
2. with psi's gradient with respect to (k1, k2) by forward sensitivities on the compiled backend:
   the default (tangents in the error norm) and ``solver.control_tangents=false`` with both
   directions in one solve and with one thread per direction (wall and CPU time);
3. as a batch of designs (a CMA-ES population);
4. for n = 10, 20, 50, 100: cost per simulated second, evaluations per simulated second, cost
   per right-hand-side evaluation, and the same for ``--stiff`` (default Radau) on the compiled
   right-hand side (``tsopt.integrate.backends.numba.implicit``);
5. with scipy's implicit methods (Radau, BDF, LSODA) on the numpy right-hand side with the
   Jacobian's sparsity pattern, over a shorter horizon, against scipy DOP853 on the same horizon,
   then DOP853, BDF and Radau on the compiled right-hand side with their payload-depth error.

Every row is a ratio of times measured in this run (median of ``--repeats``; rounds interleaved).
The compiled kernels are built before timing (the first build of a tether kernel takes ~30 s at
n = 20, ~1 min at n = 50, a few minutes at n = 100; cached on disk afterwards).

Usage:
    PYTHONPATH=. python experiments/benchmarks/tss_engine.py [--repeats 3] [--n 20] [--ns 10 20 50 100]
        [--t-end 800] [--batch 16] [--implicit-t-end 100] [--skip-implicit] [--stiff Radau|BDF|none]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch
from scipy.integrate import solve_ivp

from tsopt.integrate import Solver, simulate
from tsopt.integrate.ode import Extended, to_numpy
from tsopt.systems.tss import TetheredSatelliteSystem
from tsopt.systems.tss.criteria import TSSEnergyCriterion

MODEL = dict(L_T=20e3, rho_T=0.3e-3, M_P=170.0, EA=31548.6, D=2500.0, control="longitudinal", normalized_gains=True,
             winch_reference="equilibrium", k1={"value": 0.0, "lower": -0.5, "upper": 10.0},
             k2={"value": 10.0, "lower": 0.0, "upper": 1000.0}, in_plane_deg=40.0, longitudinal_m=5.0)
RTOL, ATOL = 1e-8, 1e-6  # the tether experiments' tolerances (conf/experiment/tss_deorbit.yaml)


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def depth(system, x: np.ndarray) -> np.ndarray:
    """Payload depth under the station (m), ``x`` ``(T, n_state)``: radial offset difference, to
    first order in L/R0 (enough to compare two solutions of the same start)."""
    N = system.N
    r = x[:, : 3 * N].reshape(len(x), N, 3)
    return np.linalg.norm(r[:, -1] - r[:, 0], axis=-1)


def single(a) -> dict:
    s = TetheredSatelliteSystem(n=a.n, t_end=a.t_end, **MODEL)
    c = TSSEnergyCriterion()
    grid = np.linspace(0.0, a.t_end, 401)
    runs = {"scipy": Solver("scipy", "DOP853", RTOL, ATOL), "compiled": Solver("auto", "DOP853", RTOL, ATOL)}
    simulate(s, c, t_eval=[0.0, 1.0], solver=runs["compiled"])  # build the value kernel
    simulate(s, c, t_eval=[0.0, 1.0], solver=runs["compiled"], sensitivity="forward", wrt=["k1", "k2"])  # and the forward one
    times = {k: [] for k in (*runs, "value+gradient", "value+gradient split=False", "value+gradient split=True")}
    cpu = {False: [], True: [], "values": []}
    sols = {}
    for _ in range(a.repeats):
        for name, sol in runs.items():
            w, tr = timed(lambda sol=sol: simulate(s, c, t_eval=grid, solver=sol))
            times[name].append(w)
            sols[name] = tr
        w, g = timed(lambda: simulate(s, c, t_eval=[0.0, a.t_end], solver=runs["compiled"], sensitivity="forward",
                                      wrt=["k1", "k2"]))
        times["value+gradient"].append(w)
        for split in (False, True):  # the two directions in one solve, or one thread each
            free = Solver("auto", "DOP853", RTOL, ATOL, control_tangents=False, split_directions=split)  # values-only error norm
            c0 = time.process_time()
            w, g = timed(lambda free=free: simulate(s, c, t_eval=[0.0, a.t_end], solver=free,
                                                    sensitivity="forward", wrt=["k1", "k2"]))
            cpu[split].append(time.process_time() - c0)
            times[f"value+gradient split={split}"].append(w)
        c0 = time.process_time()
        w, _ = timed(lambda: simulate(s, c, t_eval=[0.0, a.t_end], solver=runs["compiled"]))
        cpu["values"].append(time.process_time() - c0)
    ref = simulate(s, c, t_eval=grid, solver=Solver("auto", "DOP853", 1e-12, 1e-10))
    d_ref = depth(s, ref.x[:, 0].numpy())
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {"times": med, "psi": {k: float(v.psi[0]) for k, v in sols.items()},
           "depth_err_vs_tight_m": {k: float(np.abs(depth(s, v.x[:, 0].numpy()) - d_ref).max()) for k, v in sols.items()},
           "dpsi": {k: float(v[0]) for k, v in g.dpsi.items()}}
    print(f"\n1-2. one deorbit simulation, n = {a.n}, {a.t_end:g} s (median of {a.repeats}; {load()})")
    print(f"  scipy backend, numpy rhs      {med['scipy']:8.3f} s")
    print(f"  compiled backend              {med['compiled']:8.3f} s   ratio {med['compiled'] / med['scipy']:.4f}"
          f" ({med['scipy'] / med['compiled']:.0f}x faster)")
    print(f"  value + gradient (k1, k2)     {med['value+gradient']:8.3f} s   {med['value+gradient'] / med['compiled']:.2f}x"
          f" the compiled forward, {med['value+gradient'] / med['scipy']:.4f}x the scipy forward")
    cpu_v = statistics.median(cpu["values"])
    print("  the same, solver.control_tangents=false (the error norm on the values only; same steps as the forward):")
    for split, label in ((False, "directions in one solve"), (True, "one thread per direction")):
        w = med[f"value+gradient split={split}"]
        print(f"    {label:26s} {w:8.3f} s   {w / med['compiled']:.2f}x the compiled forward (wall); "
              f"CPU {statistics.median(cpu[split]) / cpu_v:.2f}x the forward's CPU")
    out["value+gradient"] = {str(split): med[f"value+gradient split={split}"] / med["compiled"] for split in (False, True)}
    for k, v in out["depth_err_vs_tight_m"].items():
        print(f"  max |depth - tight (rtol 1e-12)| over the horizon, {k:8s}: {v:.2e} m")
    print(f"  psi scipy {out['psi']['scipy']:.12g}, compiled {out['psi']['compiled']:.12g}")
    return out


def batch(a) -> dict:
    s = TetheredSatelliteSystem(n=a.n, t_end=a.t_end, **MODEL)
    c = TSSEnergyCriterion()
    sol = Solver("auto", "DOP853", RTOL, ATOL)
    rng = np.random.default_rng(0)
    k1 = torch.tensor(rng.uniform(-0.5, 2.0, a.batch))
    k2 = torch.tensor(rng.uniform(0.0, 300.0, a.batch))
    one = {"k1": k1[:1], "k2": k2[:1]}
    t1, tB = [], []
    for _ in range(a.repeats):
        t1.append(timed(lambda: simulate(s, c, one, solver=sol))[0])
        tB.append(timed(lambda: simulate(s, c, {"k1": k1, "k2": k2}, solver=sol))[0])
    m1, mB = statistics.median(t1), statistics.median(tB)
    print(f"\n3. a batch of {a.batch} designs, compiled ({load()}): {mB:.3f} s, {mB / a.batch:.4f} s per design = "
          f"{mB / a.batch / m1:.2f}x one design alone ({m1:.3f} s; members are solved alone, spread over the cores)")
    return {"one": m1, "batch": mB, "per_design": mB / a.batch}


def scaling(a) -> list[dict]:
    rows = []
    print(f"\n4. cost per simulated second vs n, compiled, {a.t_end:g} s ({load()})")
    print("   n | kernel build (s) | wall (s) | ms per simulated s | nfev | nfev per s | us per evaluation")
    for n in a.ns:
        s = TetheredSatelliteSystem(n=n, t_end=a.t_end, **MODEL)
        c = TSSEnergyCriterion()
        sol = Solver("auto", "DOP853", RTOL, ATOL)
        build, _ = timed(lambda: simulate(s, c, t_eval=[0.0, 1.0], solver=sol))
        walls, nfev = [], 0
        for _ in range(a.repeats):
            w, tr = timed(lambda: simulate(s, c, solver=sol))
            walls.append(w)
            nfev = int(tr.nfev)
        w = statistics.median(walls)
        row = {"n": n, "build_s": build, "wall_s": w, "ms_per_sim_s": 1e3 * w / a.t_end, "nfev": nfev,
               "us_per_eval": 1e6 * w / max(nfev, 1)}
        rows.append(row)
        print(f" {n:3d} | {build:16.1f} | {w:8.3f} | {row['ms_per_sim_s']:18.3f} | {nfev:6d} | {nfev / a.t_end:10.1f} | "
              f"{row['us_per_eval']:8.2f}")
        if a.stiff != "none":  # scipy's implicit method on the compiled rhs and Jacobian (one round: it is slow)
            st = Solver("numba", a.stiff, RTOL, ATOL)
            build, _ = timed(lambda st=st: simulate(s, c, t_eval=[0.0, 1.0], solver=st))
            w, tr = timed(lambda st=st: simulate(s, c, solver=st))
            row["stiff"] = {"method": a.stiff, "build_s": build, "wall_s": w, "ms_per_sim_s": 1e3 * w / a.t_end,
                            "nfev": int(tr.nfev)}
            print(f"     {a.stiff}: {w:8.3f} s, {row['stiff']['ms_per_sim_s']:.3f} ms per simulated s, nfev "
                  f"{int(tr.nfev)}, x{w / row['wall_s']:.2f} DOP853's time")
    if len(rows) > 1:
        r0, r1 = rows[0], rows[-1]
        print(f"   n {r0['n']} -> {r1['n']}: cost per simulated second x{r1['ms_per_sim_s'] / r0['ms_per_sim_s']:.2f} for "
              f"x{r1['n'] / r0['n']:.0f} particles (evaluations x{r1['nfev'] / r0['nfev']:.2f}, cost per evaluation "
              f"x{r1['us_per_eval'] / r0['us_per_eval']:.2f})")
        if "stiff" in r0:
            print(f"   {a.stiff}: n {r0['n']} -> {r1['n']}: cost per simulated second "
                  f"x{r1['stiff']['ms_per_sim_s'] / r0['stiff']['ms_per_sim_s']:.2f}")
    return rows


def sparsity(f, y0: np.ndarray) -> np.ndarray:
    """Nonzero pattern of the Jacobian by finite differences at the start and two perturbed states."""
    n = len(y0)
    pattern = np.zeros((n, n), dtype=bool)
    rng = np.random.default_rng(1)
    for y in (y0, y0 * (1 + 1e-3 * rng.standard_normal(n)), y0 + 1e-2 * rng.standard_normal(n)):
        f0 = f(0.0, y)
        for j in range(n):
            e = y.copy()
            e[j] += 1e-6 * max(1.0, abs(y[j]))
            pattern[:, j] |= f(0.0, e) != f0
    return pattern


def implicit(a) -> list[dict]:
    s = TetheredSatelliteSystem(n=a.n, t_end=a.implicit_t_end, **MODEL)
    with torch.no_grad():
        p = s.prepare(s.values())
    c = TSSEnergyCriterion()
    c.bind(s)
    x0 = np.concatenate([s.initial_state(p)[0].detach().numpy(), [0.0]])  # the state and psi's integral
    ext = Extended(s, c, to_numpy(p), s.n_state, [0])

    def f(t, y):
        return ext(t, y[None, :])[0]

    pattern = sparsity(f, x0)
    rows = []
    print(f"\n5. scipy's implicit methods on the numpy rhs, n = {a.n}, {a.implicit_t_end:g} s ({load()}); "
          f"Jacobian sparsity {pattern.sum()} of {pattern.size} entries")
    base = None
    for method, kw in (("DOP853", {}), ("LSODA", {}), ("BDF", {"jac_sparsity": pattern}), ("Radau", {"jac_sparsity": pattern})):
        w, sol = timed(lambda method=method, kw=kw: solve_ivp(f, (0.0, a.implicit_t_end), x0, method=method, rtol=RTOL,
                                                              atol=ATOL, **kw))
        base = base or w
        row = {"method": method, "wall_s": w, "nfev": int(sol.nfev), "njev": int(getattr(sol, "njev", 0) or 0),
               "ratio": w / base, "success": bool(sol.success)}
        rows.append(row)
        print(f"  {method:7s} {w:8.2f} s  x{w / base:5.2f}  nfev {sol.nfev:6d}  njev {row['njev']:4d}  {sol.message}")
    # the same methods on the compiled rhs (tsopt.integrate.backends.numba.implicit: exact colored Jacobian) and the
    # compiled DOP853, with the payload depth against a tight run over the same horizon
    grid = np.linspace(0.0, a.implicit_t_end, 401)
    ref = simulate(s, c, t_eval=grid, solver=Solver("auto", "DOP853", 1e-12, 1e-10))
    d_ref = depth(s, ref.x[:, 0].numpy())
    print("  on the compiled rhs (simulate, solver.backend=numba), times x DOP853 on the numpy rhs above:")
    for method in ("DOP853", "BDF", "Radau"):
        sol = Solver("numba", method, RTOL, ATOL)
        simulate(s, c, t_eval=[0.0, 1.0], solver=sol)  # build
        w, tr = timed(lambda sol=sol: simulate(s, c, t_eval=grid, solver=sol))
        err = float(np.abs(depth(s, tr.x[:, 0].numpy()) - d_ref).max())
        rows.append({"method": f"{method} (compiled rhs)", "wall_s": w, "nfev": int(tr.nfev), "ratio": w / base,
                     "depth_err_m": err, "success": not bool(tr.failed.any())})
        print(f"  {method:7s} {w:8.3f} s  x{w / base:6.3f}  nfev {int(tr.nfev):6d}  max |depth - tight| {err:.1e} m")
    return rows


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n", type=int, default=20, help="particles of sections 1-3 and 5")
    ap.add_argument("--ns", type=int, nargs="+", default=[10, 20, 50, 100])
    ap.add_argument("--t-end", type=float, default=800.0)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--implicit-t-end", type=float, default=100.0)
    ap.add_argument("--skip-implicit", action="store_true")
    ap.add_argument("--stiff", default="Radau", choices=["Radau", "BDF", "none"],
                    help="implicit method of section 4's second row per n (compiled rhs; 'none': skip)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"tether engine benchmark: rtol {RTOL:g}, atol {ATOL:g}; {load()}")
    record = {"single": single(a), "batch": batch(a), "scaling": scaling(a)}
    if not a.skip_implicit:
        record["implicit"] = implicit(a)
    print(f"\n{load()}")
    return record


if __name__ == "__main__":
    main()
