"""Speed of tsopt on the elastic pendulum, as ratios measured in one run.

Every timing is the median of interleaved repeats (``time.perf_counter``, wall clock) and is
printed beside its denominator measured in the same section of the same run:

(a) one forward simulation, ``simulate(system, criterion)`` with tsopt's defaults, and one with
    torchdiffeq dopri8, each as a ratio to a plain scipy reference: eqs. (33)-(34) written with
    python floats, theta^2 as a 5th state, ``solve_ivp`` DOP853 at tsopt's default rtol/atol,
    from the same initial state (taken from ``ElasticPendulum.initial_state``).
(b) value and gradient w.r.t. (c, d, k) (``DesignSpace`` of the global concept,
    ``value_and_grad``) for each method, as a ratio to one tsopt default forward simulation.
(c) 64 random designs in one batched solve (values; and values + gradient by forward
    sensitivities), per design, as a ratio to a loop of the scipy reference.

and what limits (a): the RHS time per evaluation, measured inside the solves, times nfev.

    PYTHONPATH=. python experiments/benchmarks/pendulum_speed.py           # ~2-3.5 min here, t_end=100 s
    PYTHONPATH=. python experiments/benchmarks/pendulum_speed.py --quick   # t_end=10 s smoke run
    PYTHONPATH=. python experiments/benchmarks/pendulum_speed.py [--quick] [--dopri8-rtol 1e-8] [--t-end T]
        [--repeats N] [--micro-calls N]
``--t-end`` overrides the horizon (default 100 s, 10 s with ``--quick``), ``--repeats`` sets every timed
row's repeat count (default 7/3/2 for fast/mid/slow rows, 3/3/1 with ``--quick``), ``--micro-calls``
the calls per loop of the isolated-piece timings (default 20000, 2000 with ``--quick``); small values
make a smoke run.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import inspect
import math
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import scipy.integrate
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.params import DesignSpace
from tsopt.sensitivity import full_params, value_and_grad
from tsopt.systems.pendulum import ElasticPendulum

tsim = importlib.import_module("tsopt.integrate.backends")
DEFAULT = Solver()
#: torchdiffeq dopri8 at the tolerance that pendulum_accuracy.py finds at least as accurate
#: as dopri5 at rtol 1e-8 / atol 1e-10 (see README.md); override with --dopri8-rtol.
DOPRI8_RTOL = 1e-8
N_DESIGNS = 64
TARGETS = {"vg": 2.0, "batch": 0.5, "forward": 5.0}


# -- the plain scipy reference ----------------------------------------------------------------
def reference_problem(system: ElasticPendulum, design: dict[str, float]):
    """RHS of eqs. (33)-(34) + theta^2 on python floats, and the initial state ``(5,)``."""
    values = {k: torch.tensor(float(v), dtype=torch.float64) for k, v in design.items()}
    p = system.prepare(values)
    x0 = system.initial_state(p).detach().numpy().reshape(-1)  # identical start to tsopt's
    m, g = system.m, system.g
    c, d, k, l0 = (float(p[name].detach()) for name in ("c", "d", "k", "l0"))
    cm, dm = c / m, d / m

    def rhs(t, y):
        theta, r, theta_dot, r_dot, _ = y.tolist()
        # M = diag(m r^2, m); k = [2 m r r' theta', -m r theta'^2];
        # q = [-m r g_eff sin(theta), m g_eff cos(theta) - c (r - l0) - d r'], eq. (33),
        # with g_eff = g - u'' and u'' = -k theta theta' (eq. 34)
        g_eff = g + k * theta * theta_dot
        theta_dd = (-2.0 * r_dot * theta_dot - g_eff * math.sin(theta)) / r
        r_dd = theta_dot * theta_dot * r + g_eff * math.cos(theta) - cm * (r - l0) - dm * r_dot
        return [theta_dot, r_dot, theta_dd, r_dd, theta * theta]

    return rhs, np.concatenate([x0, [0.0]])


def reference_solve(system, design, rtol=DEFAULT.rtol, atol=DEFAULT.atol):
    rhs, y0 = reference_problem(system, design)
    sol = scipy.integrate.solve_ivp(rhs, (0.0, float(system.t_end)), y0, method="DOP853", rtol=rtol, atol=atol)
    assert sol.success, sol.message
    return float(sol.y[4, -1]), sol.nfev


# -- timing -------------------------------------------------------------------------------------
def bench(rows: dict[str, tuple[Callable, int]]) -> tuple[dict[str, float], dict[str, int], dict]:
    """Interleaved rounds: round i runs every row whose repeat count exceeds i.

    Returns medians (s), repeat counts and the last result of each row.
    """
    times = {k: [] for k in rows}
    last = {}
    for i in range(max(n for _, n in rows.values())):
        for name, (fn, n) in rows.items():
            if i < n:
                t0 = time.perf_counter()
                last[name] = fn()
                times[name].append(time.perf_counter() - t0)
    return ({k: statistics.median(v) for k, v in times.items()}, {k: len(v) for k, v in times.items()}, last)


class Instrument:
    """Times every RHS call inside solve_ivp (scipy path) and _Extended.forward (torch path).

    Monkeypatches ``tsopt.integrate.backends.solve_ivp`` / ``Extended.forward`` for one call only;
    tsopt itself is unchanged. The two perf_counter calls add ~0.1 us per RHS call.
    """

    def __init__(self):
        self.rhs_s = 0.0
        self.calls = 0
        self.solver_s = 0.0

    def wrap_rhs(self, fun):
        def timed(t, y):
            t0 = time.perf_counter()
            out = fun(t, y)
            self.rhs_s += time.perf_counter() - t0
            self.calls += 1
            return out
        return timed

    def solve_ivp(self, fun, *args, **kwargs):
        t0 = time.perf_counter()
        sol = scipy.integrate.solve_ivp(self.wrap_rhs(fun), *args, **kwargs)
        self.solver_s += time.perf_counter() - t0
        return sol

    def run_tsopt(self, fn, torch_path: bool = False):
        orig_ivp, orig_fwd = tsim.solve_ivp, tsim.Extended.forward
        inst = self

        def fwd(module, t, s):
            t0 = time.perf_counter()
            out = orig_fwd(module, t, s)
            inst.rhs_s += time.perf_counter() - t0
            inst.calls += 1
            return out

        if torch_path:
            tsim.Extended.forward = fwd
        else:
            tsim.solve_ivp = self.solve_ivp
        try:
            t0 = time.perf_counter()
            fn()
            return time.perf_counter() - t0
        finally:
            tsim.solve_ivp, tsim.Extended.forward = orig_ivp, orig_fwd


def micro(fn, n: int, repeats: int = 5) -> float:
    """Median seconds per call of ``fn()`` over ``repeats`` loops of ``n`` calls."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        ts.append((time.perf_counter() - t0) / n)
    return statistics.median(ts)


def us(s: float) -> str:
    return f"{s * 1e6:7.1f} us"


def verdict(ratio: float, target: float) -> str:
    return "meets" if ratio <= target else "MISSES"



def provenance(start: dict | None = None) -> tuple[str, dict]:
    """Load average and hashes of the tsopt sources on disk (the tree is not committed).

    With ``start`` (the hashes printed at the start, i.e. of the sources this run imported),
    says whether the files changed on disk during the run.
    """
    root = os.path.dirname(importlib.import_module("tsopt").__file__)
    # the file that defines ElasticPendulum (systems/pendulum.py, or wherever the model moved)
    model = os.path.relpath(inspect.getsourcefile(ElasticPendulum), root)
    h = {f: hashlib.sha1(open(os.path.join(root, f), "rb").read()).hexdigest()[:10]
         for f in ("integrate/simulation.py", "integrate/forward.py", "integrate/backends.py", "sensitivity.py", model)}
    text = f"load average {os.getloadavg()[0]:.2f} (2 cores); tsopt sources sha1 {h}"
    if start is not None:
        changed = [f for f in h if h[f] != start[f]]
        text += f"; changed on disk during the run (this run used the start versions): {changed}" if changed else "; unchanged"
    return text, h


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="t_end=10 s and fewer repeats (smoke run)")
    ap.add_argument("--dopri8-rtol", type=float, default=DOPRI8_RTOL, help="dopri8 rtol (atol = rtol/100)")
    ap.add_argument("--t-end", type=float, default=None, help="horizon in s (default 100; 10 with --quick)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="repeats of every timed row (default 7/3/2 for fast/mid/slow rows; 3/3/1 with --quick)")
    ap.add_argument("--micro-calls", type=int, default=None,
                    help="calls per loop of the isolated-piece timings (default 20000; 2000 with --quick)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # tiny tensors: intra-op threads only add overhead
    quick = args.quick
    t_end = args.t_end if args.t_end is not None else (10.0 if quick else 100.0)
    # repeats per row: fast = ~1 s rows, mid = torchdiffeq / batched rows, slow = backprop, adjoint
    R = dict(fast=3, mid=3, slow=1) if quick else dict(fast=7, mid=3, slow=2)
    if args.repeats is not None:
        R = dict.fromkeys(R, args.repeats)
    system = ElasticPendulum(t_end=t_end)
    criterion = SquaredStateIntegral("theta")
    dopri8 = Solver("torchdiffeq", "dopri8", args.dopri8_rtol, args.dopri8_rtol / 100)
    nominal = {k: float(getattr(system, k).nominal) for k in ("c", "d", "k")}
    space = DesignSpace.for_concept(system, "global")
    u0 = space.start()
    print(f"elastic pendulum, t_end={t_end:g} s, psi = int theta^2 dt, nominal design {nominal}; "
          f"torch threads = {torch.get_num_threads()}")
    print(f"tsopt default solver: {DEFAULT.backend} {DEFAULT.method} rtol={DEFAULT.rtol:g} atol={DEFAULT.atol:g}; "
          f"torchdiffeq: dopri8 rtol={dopri8.rtol:g} atol={dopri8.atol:g}")
    print("all times: median wall time (time.perf_counter) of interleaved repeats in this run; ratios within a section")
    prov_text, prov = provenance()
    print("start:", prov_text)

    # warm-up: first calls pay lazy imports and allocations
    warm = ElasticPendulum(t_end=1.0)
    simulate(warm, criterion)
    simulate(warm, criterion, solver=dopri8)
    value_and_grad(warm, criterion, DesignSpace.for_concept(warm, "global"), u0, solver=dopri8, method="backprop")
    reference_solve(warm, nominal)

    # -- (a) one forward simulation -----------------------------------------------------------
    rows = {
        "scipy reference (python-float RHS, DOP853)": (lambda: reference_solve(system, nominal), R["fast"]),
        "tsopt simulate() defaults (scipy DOP853, numpy RHS)": (lambda: simulate(system, criterion), R["fast"]),
        f"tsopt simulate() torchdiffeq dopri8 rtol={dopri8.rtol:g}": (lambda: simulate(system, criterion, solver=dopri8), R["mid"]),
    }
    med, reps, last = bench(rows)
    names = list(rows)
    t_ref, t_fwd = med[names[0]], med[names[1]]
    psi_ref, nfev_ref = last[names[0]]
    tr_def, tr_d8 = last[names[1]], last[names[2]]
    print("\n(a) one forward simulation (values only)")
    print(f"{'row':58s} {'reps':>4s} {'median':>8s} {'nfev':>6s} {'ratio to ref':>12s}")
    nfevs = [nfev_ref, tr_def.nfev, tr_d8.nfev]
    for name, nf in zip(names, nfevs):
        print(f"{name:58s} {reps[name]:4d} {med[name]:7.3f}s {nf:6d} {med[name] / t_ref:12.2f}")
    r_fwd = t_fwd / t_ref
    print(f"target: one forward within {TARGETS['forward']:g}x of scipy -> default {r_fwd:.2f}x "
          f"({verdict(r_fwd, TARGETS['forward'])}); dopri8 {med[names[2]] / t_ref:.2f}x")
    print(f"check: psi tsopt default {float(tr_def.psi[0]):.15g} vs reference {psi_ref:.15g} "
          f"(rel. diff. {abs(float(tr_def.psi[0]) - psi_ref) / psi_ref:.1e}); dopri8 {float(tr_d8.psi[0]):.15g}")

    # -- what limits (a): RHS cost x nfev ---------------------------------------------------------
    ref_rhs, y0 = reference_problem(system, nominal)
    parts = {"tsopt": [], "ref": [], "d8": []}
    for _ in range(R["mid"]):
        ins = Instrument()
        total = ins.run_tsopt(lambda: simulate(system, criterion))
        parts["tsopt"].append((total, ins.solver_s, ins.rhs_s, ins.calls))
        ins = Instrument()
        t0 = time.perf_counter()
        scipy.integrate.solve_ivp(ins.wrap_rhs(ref_rhs), (0.0, t_end), y0, method="DOP853", rtol=DEFAULT.rtol, atol=DEFAULT.atol)
        dt = time.perf_counter() - t0
        parts["ref"].append((dt, dt, ins.rhs_s, ins.calls))
    ins = Instrument()
    total = ins.run_tsopt(lambda: simulate(system, criterion, solver=dopri8), torch_path=True)
    parts["d8"].append((total, total, ins.rhs_s, ins.calls))
    md = {k: [statistics.median(col) for col in zip(*v)] for k, v in parts.items()}
    # isolated pieces of the numpy path, for one design (arrays of shape (1, .))
    p_np = {k: v.detach().numpy() for k, v in system.prepare(system.values()).items()}
    x1 = y0[None, :4].copy()
    f1 = system.rhs(0.0, x1, p_np)
    out1 = np.concatenate([f1, criterion.integrand(0.0, x1, f1, p_np)], axis=-1)
    n_micro = args.micro_calls or (2000 if quick else 20000)
    t_sys_rhs = micro(lambda: system.rhs(0.0, x1, p_np), n_micro)
    t_integrand = micro(lambda: criterion.integrand(0.0, x1, f1, p_np), n_micro)
    t_valid_where = micro(lambda: np.where(system.valid(x1, p_np)[..., None], out1, 0.0), n_micro)
    t_concat = micro(lambda: np.concatenate([f1, out1[:, 4:]], axis=-1), n_micro)
    cols = [x1[..., i] for i in range(4)]
    t_stack = micro(lambda: np.stack(cols, axis=-1), n_micro)  # how ElasticPendulum.rhs assembles its result
    t_ref_rhs = micro(lambda: ref_rhs(0.0, y0), n_micro)
    print(f"\nwhat limits (a): RHS time per evaluation measured inside the solves (median of {R['mid']} instrumented runs)")
    print(f"{'':40s} {'total':>8s} {'in solver':>9s} {'RHS total':>9s} {'nfev':>6s} {'per RHS':>10s} {'rest/nfev':>10s}")
    for label, key in (("scipy reference", "ref"), ("tsopt default (numpy path)", "tsopt"), ("tsopt torchdiffeq dopri8 (torch)", "d8")):
        total, solver_s, rhs_s, calls = md[key]
        print(f"{label:40s} {total:7.3f}s {solver_s:8.3f}s {rhs_s:8.3f}s {int(calls):6d} {us(rhs_s / calls):>10s} "
              f"{us((solver_s - rhs_s) / calls):>10s}")
    print("(in solver = inside solve_ivp for scipy, the whole call for torchdiffeq; rest/nfev = (in solver - RHS total) / nfev)")
    ref_tot, _, ref_rhs_s, ref_calls = md["ref"]
    ts_tot, ts_solver, ts_rhs_s, ts_calls = md["tsopt"]
    per_ts, per_ref = ts_rhs_s / ts_calls, ref_rhs_s / ref_calls
    print(f"tsopt numpy RHS {us(per_ts).strip()} vs python-float RHS {us(per_ref).strip()} per evaluation "
          f"({per_ts / per_ref:.1f}x); x nfev: {ts_rhs_s:.3f}s vs {ref_rhs_s:.3f}s")
    print(f"share of the tsopt default forward time: RHS {ts_rhs_s / ts_tot:.0%}, scipy stepping "
          f"{(ts_solver - ts_rhs_s) / ts_tot:.0%}, outside solve_ivp (prepare/initial state/criterion) "
          f"{(ts_tot - ts_solver) / ts_tot:.0%}")
    print(f"predicted ratio from the RHS alone: (ref total + nfev x (tsopt RHS - ref RHS)) / ref total = "
          f"{(ref_tot + ts_calls * per_ts - ref_calls * per_ref) / ref_tot:.2f}  (measured, instrumented: {ts_tot / ref_tot:.2f})")
    print(f"=> the forward ratio is limited by the RHS: with the reference's per-evaluation RHS cost the tsopt "
          f"default would be {(ts_tot - ts_calls * per_ts + ts_calls * per_ref) / ref_tot:.2f}x the reference "
          f"(same DOP853 stepping code, nfev {int(ts_calls)} vs {int(ref_calls)})")
    print(f"isolated numpy pieces per call (shape (1, 4)): ElasticPendulum.rhs {us(t_sys_rhs).strip()}, "
          f"criterion.integrand {us(t_integrand).strip()}, valid + where {us(t_valid_where).strip()}, "
          f"concatenate {us(t_concat).strip()}; of ElasticPendulum.rhs: its final np.stack of 4 (1,) arrays "
          f"{us(t_stack).strip()}; reference rhs {us(t_ref_rhs).strip()}")
    d8_tot, _, d8_rhs_s, d8_calls = md["d8"]
    print(f"torchdiffeq dopri8: torch RHS {us(d8_rhs_s / d8_calls).strip()} per evaluation x {int(d8_calls)} = "
          f"{d8_rhs_s:.3f}s of {d8_tot:.3f}s ({d8_rhs_s / d8_tot:.0%}); the rest is torchdiffeq's step logic "
          "(eager torch ops on tiny tensors) and module-call overhead")

    # -- (b) value and gradient ------------------------------------------------------------------
    def vg(method, solver=None):
        return lambda: value_and_grad(system, criterion, space, u0, solver=solver, method=method)

    rows = {
        "one tsopt default forward (denominator)": (lambda: simulate(system, criterion), R["fast"]),
        "forward (scipy DOP853, default)": (vg("forward"), R["fast"]),
        "fd (scipy DOP853, default, 7 designs in 1 solve)": (vg("fd"), R["mid"]),
        "forward (torchdiffeq dopri8)": (vg("forward", dopri8), R["mid"]),
        "backprop (torchdiffeq dopri8)": (vg("backprop", dopri8), R["slow"]),
        "adjoint (torchdiffeq dopri8)": (vg("adjoint", dopri8), R["slow"]),
    }
    med, reps, last = bench(rows)
    names = list(rows)
    base = med[names[0]]
    ref_tr = simulate(system, criterion, full_params(space, u0), solver=Solver("scipy", "DOP853", 1e-12, 1e-14),
                      sensitivity="forward", wrt=space.names)
    g_ref = np.array([float(ref_tr.dpsi[k][0]) for k in space.names]) * space.scale()
    psi_ref12 = float(ref_tr.psi[0])
    print(f"\n(b) value and gradient w.r.t. {space.names} (global concept), ratio to one tsopt default forward "
          f"({base:.3f}s here)")
    print(f"{'method':50s} {'reps':>4s} {'median':>8s} {'ratio':>6s} {'target':>7s} {'psi err':>8s} {'grad err':>8s}")
    for name in names[1:]:
        ev = last[name]
        ratio = med[name] / base
        perr = abs(float(ev.psi[0]) - psi_ref12) / psi_ref12
        gerr = float(np.max(np.abs(ev.grad[0] - g_ref) / np.abs(g_ref)))
        print(f"{name:50s} {reps[name]:4d} {med[name]:7.3f}s {ratio:6.2f} {'<=' + format(TARGETS['vg'], 'g'):>7s} "
              f"{perr:8.1e} {gerr:8.1e}  {verdict(ratio, TARGETS['vg'])}")
    print(f"(errors vs scipy DOP853 rtol 1e-12 forward sensitivities; grad err = max_i relative; "
          f"denominator repeated {reps[names[0]]}x in this section)")

    # -- (c) 64 designs in one solve ----------------------------------------------------------------
    rng = np.random.default_rng(0)
    U = rng.random((N_DESIGNS, space.dim))
    params = full_params(space, U)
    designs = [{k: float(params[k][i]) for k in space.names} for i in range(N_DESIGNS)]
    n_loop = 8 if quick else 16
    sub = designs[:n_loop]
    rows = {
        f"scipy reference loop over {n_loop} of the {N_DESIGNS} designs": (lambda: [reference_solve(system, d) for d in sub], R["mid"]),
        f"tsopt {N_DESIGNS} designs, one batched solve, values": (lambda: simulate(system, criterion, params), R["mid"]),
        f"tsopt {N_DESIGNS} designs, one forward-sensitivity solve": (
            lambda: simulate(system, criterion, params, sensitivity="forward", wrt=space.names), R["mid"]),
        "one tsopt default forward, nominal design (for the last line)": (lambda: simulate(system, criterion), R["mid"]),
    }
    med, reps, last = bench(rows)
    names = list(rows)
    per_ref = med[names[0]] / n_loop
    loop_res = last[names[0]]
    tr_b, tr_bf = last[names[1]], last[names[2]]
    print(f"\n(c) {N_DESIGNS} random designs (u ~ U[0,1]^3, seed 0), per design; the reference loop is timed over "
          f"the first {n_loop} designs and divided by {n_loop}")
    print(f"{'row':58s} {'reps':>4s} {'median':>8s} {'per design':>10s} {'nfev':>6s} {'ratio to ref':>12s} {'target':>7s}")
    mean_nfev = statistics.mean(nf for _, nf in loop_res)
    print(f"{names[0]:58s} {reps[names[0]]:4d} {med[names[0]]:7.3f}s {per_ref:9.4f}s {mean_nfev:6.0f} {1.0:12.2f}")
    for name, tr in zip(names[1:], (tr_b, tr_bf)):
        per = med[name] / N_DESIGNS
        ratio = per / per_ref
        tgt = TARGETS["batch"] if tr is tr_b else float("nan")
        print(f"{name:58s} {reps[name]:4d} {med[name]:7.3f}s {per:9.4f}s {tr.nfev:6d} {ratio:12.2f} "
              + (f"{'<=' + format(tgt, 'g'):>7s}  {verdict(ratio, tgt)}" if tr is tr_b else f"{'':>7s}  (values + gradient)"))
    print(f"(reference nfev: mean over the {n_loop} looped designs, max {max(nf for _, nf in loop_res)}; tsopt nfev: one "
          "batched evaluation counts once; the whole batch shares one step-size sequence)")
    print(f"failed designs in the batch: {int(tr_b.failed.sum())}; forward-sensitivity batch per design vs one tsopt "
          f"default forward of the nominal design ({med[names[3]]:.3f}s, {reps[names[3]]} reps, this section): "
          f"{med[names[2]] / N_DESIGNS / med[names[3]]:.2f}")
    diffs = [abs(float(tr_b.psi[i]) - psi) / psi for i, (psi, _) in enumerate(loop_res)]
    print(f"accuracy of the batch: max rel. diff. of psi to the per-design reference over the {n_loop} looped designs "
          f"{max(diffs):.1e} (values), "
          f"{max(abs(float(tr_bf.psi[i]) - psi) / psi for i, (psi, _) in enumerate(loop_res)):.1e} (forward solve)")
    print("\nend:", provenance(prov)[0])


if __name__ == "__main__":
    main()
