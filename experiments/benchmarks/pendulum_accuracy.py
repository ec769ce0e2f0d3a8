"""Accuracy of integrator settings on the elastic pendulum: picks tsopt's default solver.

Reference: scipy DOP853 at rtol 1e-12 / atol 1e-14 for psi = int theta^2 dt (eq. 43) and its
forward sensitivities dpsi/d(c, d, k); converged if it agrees with rtol 1e-13 / atol 1e-15, and
cross-checked against central finite differences of the reference solve. Every candidate is
run twice per design: values only (``simulate(system, criterion)``, what a CMA-ES population
sees) and with forward sensitivities (``sensitivity="forward"``, what value_and_grad returns);
the two solves take different steps (the error norm of the second includes the sensitivity
states), so both psi errors are printed. Wall-time ratios are measured at the nominal design
(median of ``--repeats`` interleaved rounds) against scipy DOP853 at rtol 1e-8.

The yardstick is torchdiffeq dopri5 at rtol 1e-8 / atol 1e-10. The script ends with the
cheapest candidate (median wall time, values + forward solve, nominal design) that is at least
as accurate as the yardstick in psi (both solves) and in the gradient (max_i relative and
inf-norm relative) at every design.

    PYTHONPATH=. python experiments/benchmarks/pendulum_accuracy.py            # ~6-11 min
    PYTHONPATH=. python experiments/benchmarks/pendulum_accuracy.py --quick    # t_end=10 s
    PYTHONPATH=. python experiments/benchmarks/pendulum_accuracy.py [--quick] [--repeats N] [--t-end T]
``--t-end`` overrides the horizon (default 100 s, 10 s with ``--quick``); a short one is a smoke run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.optim.gradients import value_and_grad
from tsopt.params import DesignSpace
from tsopt.studies.tracking.records import source_digest
from tsopt.systems.pendulum import ElasticPendulum

WRT = ("c", "d", "k")
DESIGNS = {
    "nominal (c=20, d=1, k=1)": dict(c=20.0, d=1.0, k=1.0),
    # the two global optima of the benchmark (experiments/pendulum/README.md): L-BFGS-B's at the
    # edge of an instability, CMA-ES's beside a region of collapsing designs
    "global opt., L-BFGS-B (c=40, d=0.1358, k=4)": dict(c=40.0, d=0.1358, k=4.0),
    "global opt., CMA-ES (c=12.81, d=0.1, k=-4)": dict(c=12.81, d=0.1, k=-4.0),
}
YARDSTICK = "torchdiffeq dopri5 rtol=1e-8"
BASE = "scipy DOP853 rtol=1e-8"
DEFAULT = "scipy DOP853 rtol=1e-10"  # since issue 9 (3e-8 before: see conf/solver/default.yaml)


def candidates() -> dict[str, Solver]:
    c = {}
    for rtol in (1e-6, 1e-7, 3e-8, 1e-8, 1e-10):  # 3e-8: the cheapest that passes; 1e-10: the default
        c[f"scipy DOP853 rtol={rtol:.0e}".replace("e-0", "e-")] = Solver("scipy", "DOP853", rtol, rtol / 100)
    c["scipy LSODA rtol=1e-8"] = Solver("scipy", "LSODA", 1e-8, 1e-10)
    c["scipy RK45 rtol=1e-8"] = Solver("scipy", "RK45", 1e-8, 1e-10)
    c[YARDSTICK] = Solver("torchdiffeq", "dopri5", 1e-8, 1e-10)
    for rtol in (1e-7, 1e-8):
        c[f"torchdiffeq dopri8 rtol={rtol:.0e}".replace("e-0", "e-")] = Solver("torchdiffeq", "dopri8", rtol, rtol / 100)
    return c


def as_params(design: dict[str, float]) -> dict[str, torch.Tensor]:
    return {k: torch.tensor(v, dtype=torch.float64) for k, v in design.items()}


def solve(system, criterion, params, solver):
    """psi (values solve), psi and gradient (forward solve), nfev and wall time of each."""
    t0 = time.perf_counter()
    tv = simulate(system, criterion, params, solver=solver)
    t1 = time.perf_counter()
    tf = simulate(system, criterion, params, solver=solver, sensitivity="forward", wrt=WRT)
    t2 = time.perf_counter()
    assert not bool(tv.failed.any()) and not bool(tf.failed.any()), (tv.reasons, tf.reasons)
    return dict(
        psi_v=float(tv.psi[0]), nfev_v=tv.nfev, t_v=t1 - t0,
        psi_f=float(tf.psi[0]), grad=np.array([float(tf.dpsi[k][0]) for k in WRT]), nfev_f=tf.nfev, t_f=t2 - t1,
    )


def rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b))))



def provenance(start: str | None = None) -> tuple[str, str]:
    """Load average and the digest of the tsopt sources on disk (the tree may be uncommitted).

    With ``start`` (the digest printed at the start, i.e. of the sources this run imported),
    says whether the files changed on disk during the run.
    """
    h = source_digest()
    text = f"load average {os.getloadavg()[0]:.2f} (2 cores); tsopt sources {h}"
    if start is not None:
        text += "; changed on disk during the run (this run used the start versions)" if h != start else "; unchanged"
    return text, h


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="t_end=10 s and 1 timing round (smoke run)")
    ap.add_argument("--repeats", type=int, default=None, help="timing rounds at the nominal design (default 3; 1 with --quick)")
    ap.add_argument("--t-end", type=float, default=None, help="horizon in s (default 100; 10 with --quick)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # tiny tensors: intra-op threads only add overhead
    repeats = args.repeats or (1 if args.quick else 3)
    t_end = args.t_end if args.t_end is not None else (10.0 if args.quick else 100.0)
    system = ElasticPendulum(t_end=t_end)
    criterion = SquaredStateIntegral("theta")
    cands = candidates()
    print(f"elastic pendulum, t_end={t_end:g} s, psi = int theta^2 dt; torch threads = {torch.get_num_threads()}")
    prov_text, prov = provenance()
    print("start:", prov_text)

    # -- warm-up (first calls pay imports/allocations) ------------------------------------
    warm = ElasticPendulum(t_end=1.0)
    for s in (Solver(), Solver("torchdiffeq", "dopri8", 1e-6, 1e-8)):
        solve(warm, criterion, as_params(DESIGNS["nominal (c=20, d=1, k=1)"]), s)

    # -- reference and its convergence check -------------------------------------------------
    refs = {}
    print("\n== reference: scipy DOP853 rtol=1e-12 atol=1e-14 ==")
    print(f"{'design':44s} {'psi':>19s} {'dpsi/dc':>15s} {'dpsi/dd':>15s} {'dpsi/dk':>15s}")
    for name, design in DESIGNS.items():
        p = as_params(design)
        r12 = solve(system, criterion, p, Solver("scipy", "DOP853", 1e-12, 1e-14))
        r13 = solve(system, criterion, p, Solver("scipy", "DOP853", 1e-13, 1e-15))
        # independent check of the complex-step sensitivities: central differences of the
        # reference solve (tsopt's fd, steps 1e-4 = its default and 1e-6 in the scaled
        # design), in physical units; their error must fall ~h^2
        space = DesignSpace.for_concept(system, "global")
        g_fd = {}
        for step in (1e-4, 1e-6):
            fd = value_and_grad(system, criterion, space, space.to_unit(design),
                                solver=Solver("scipy", "DOP853", 1e-12, 1e-14), method="fd", fd_step=step)
            g_fd[step] = fd.grad[0] / space.scale()
        refs[name] = r12
        g = r12["grad"]
        print(f"{name:44s} {r12['psi_v']:19.12e} {g[0]:15.8e} {g[1]:15.8e} {g[2]:15.8e}")
        print(f"{'':44s} rel. diff. to rtol=1e-13: psi {rel(r12['psi_v'], r13['psi_v']):.1e} (values solve), "
              f"{rel(r12['psi_f'], r13['psi_f']):.1e} (forward solve), gradient {rel(g, r13['grad']):.1e}; "
              f"values vs forward solve {rel(r12['psi_v'], r12['psi_f']):.1e}; "
              f"gradient vs central fd: step 1e-4 {rel(g_fd[1e-4], g):.1e}, step 1e-6 {rel(g_fd[1e-6], g):.1e}")

    # -- candidates -------------------------------------------------------------------------
    nominal = next(iter(DESIGNS))
    results = {name: {} for name in DESIGNS}
    times = {c: {"t_v": [], "t_f": []} for c in cands}
    for _ in range(repeats):  # interleaved rounds at the nominal design: timing + accuracy
        for cname, solver in cands.items():
            r = solve(system, criterion, as_params(DESIGNS[nominal]), solver)
            times[cname]["t_v"].append(r["t_v"])
            times[cname]["t_f"].append(r["t_f"])
            results[nominal][cname] = r
    for name in list(DESIGNS)[1:]:  # accuracy only (one run; results are deterministic)
        for cname, solver in cands.items():
            results[name][cname] = solve(system, criterion, as_params(DESIGNS[name]), solver)
    med = {c: {k: statistics.median(v) for k, v in d.items()} for c, d in times.items()}

    errs = {}
    for name in DESIGNS:
        ref = refs[name]
        print(f"\n== {name}: errors relative to the reference; nfev = RHS evaluations ==")
        print(f"{'candidate':32s} {'psi err':>9s} {'psi err':>9s} {'grad err':>9s} {'grad err':>9s} "
              f"{'nfev':>7s} {'nfev':>7s}" + (f" {'time':>7s} {'time':>7s}" if name == nominal else ""))
        print(f"{'':32s} {'(values)':>9s} {'(fwd)':>9s} {'(max i)':>9s} {'(inf-nrm)':>9s} "
              f"{'values':>7s} {'fwd':>7s}" + (f" {'values':>7s} {'fwd':>7s}" if name == nominal else ""))
        for cname in cands:
            r = results[name][cname]
            e = dict(
                psi_v=rel(r["psi_v"], ref["psi_v"]), psi_f=rel(r["psi_f"], ref["psi_v"]),
                grad=rel(r["grad"], ref["grad"]),
                grad_n=float(np.max(np.abs(r["grad"] - ref["grad"])) / np.max(np.abs(ref["grad"]))),
            )
            errs.setdefault(cname, {})[name] = e
            line = (f"{cname:32s} {e['psi_v']:9.1e} {e['psi_f']:9.1e} {e['grad']:9.1e} {e['grad_n']:9.1e} "
                    f"{r['nfev_v']:7d} {r['nfev_f']:7d}")
            if name == nominal:
                line += f" {med[cname]['t_v'] / med[BASE]['t_v']:7.2f} {med[cname]['t_f'] / med[BASE]['t_f']:7.2f}"
            print(line)
    print(f"\ntime = median wall time over {repeats} interleaved round(s) at the nominal design, as a ratio "
          f"to {BASE} (values: {med[BASE]['t_v']:.2f} s, fwd: {med[BASE]['t_f']:.2f} s in this run). "
          "grad err (max i) = max_i |g_i - g_ref,i| / |g_ref,i|; (inf-nrm) = max|g - g_ref| / max|g_ref|.")

    # -- the choice ---------------------------------------------------------------------------
    keys = ("psi_v", "psi_f", "grad", "grad_n")
    ok = [c for c in cands
          if all(errs[c][d][k] <= errs[YARDSTICK][d][k] for d in DESIGNS for k in keys)]
    print(f"\nat least as accurate as {YARDSTICK} in all four errors (psi of both solves, gradient max_i and "
          f"inf-norm) at every design, sorted by wall time (values + fwd, nominal design):")
    for c in sorted(ok, key=lambda c: med[c]["t_f"] + med[c]["t_v"]):
        print(f"  {c:32s} time ratio values {med[c]['t_v'] / med[BASE]['t_v']:.2f}, fwd {med[c]['t_f'] / med[BASE]['t_f']:.2f}; "
              f"nfev at nominal values {results[nominal][c]['nfev_v']}, fwd {results[nominal][c]['nfev_f']}")
    fails = {c: [(d, k) for d in DESIGNS for k in keys if errs[c][d][k] > errs[YARDSTICK][d][k]] for c in cands if c not in ok}
    short = {d: f"design {i}" for i, d in enumerate(DESIGNS)}
    print("not as accurate (every failing comparison, candidate > yardstick; designs numbered as listed above, 0 = nominal):")
    for c, f in fails.items():
        items = "; ".join(f"{k} {short[d]} {errs[c][d][k]:.1e} > {errs[YARDSTICK][d][k]:.1e}" for d, k in f)
        print(f"  {c:32s} {len(f):2d} of {len(DESIGNS) * len(keys)}: {items}")
    best = min(ok, key=lambda c: med[c]["t_f"] + med[c]["t_v"]) if ok else None
    best_nfev = min(ok, key=lambda c: results[nominal][c]["nfev_v"] + results[nominal][c]["nfev_f"]) if ok else None
    print(f"\ncheapest (wall time, values + fwd) at least as accurate as the yardstick: {best}")
    if best_nfev != best:
        print(f"  (by nfev, which ignores the per-evaluation cost of each backend: {best_nfev})")
    print(f"tsopt.simulate.Solver() default is {DEFAULT} (atol rtol/100): "
          + ("CONFIRMED" if best == DEFAULT else ("it qualifies but is not the cheapest" if DEFAULT in ok
             else f"REFUTED: less accurate than the yardstick in {len(fails[DEFAULT])} of {len(DESIGNS) * len(keys)} comparisons")))
    print("\nend:", provenance(prov)[0])


if __name__ == "__main__":
    main()
