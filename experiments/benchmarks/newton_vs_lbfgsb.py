"""Second-order information: Hessian-vector products of psi, and trust-region Newton against L-BFGS-B.

Two tables (issue 12, item 6), each row a median of ``--repeats`` interleaved repeats, every time
a ratio to a denominator measured in the same round:

1. **Hessian-vector products** at the start design of each case: the cost of one product and of
   the whole Hessian (``h`` products, one batched solve) by directional second-order forward
   sensitivities (:mod:`tsopt.optim.hessian`, ``second_order``) as a multiple of one value+gradient
   (forward sensitivities, the optimizers' default), and their relative error (Frobenius norm)
   against central differences of tight forward gradients (``tsopt.optim.hessian.central_hessian``:
   DOP853 rtol 1e-12, steps 2.5e-4 and 1.25e-4 in scaled units, Richardson extrapolated) and, for
   the tuned mass damper, against its exact Hessian (the Lyapunov closed form of ``psi_finite``
   differentiated twice in torch), each at the default tolerance and at rtol 1e-12. Reverse over reverse through
   torchdiffeq (dopri8, rtol 1e-10) on the pendulum at a short horizon, as a multiple of its own
   backprop value+gradient and of the forward one.
2. **Newton against L-BFGS-B** (``optimizer=newton`` against ``optimizer=lbfgsb``, their
   defaults) from the nominal design, on the pendulum's three concepts (t_end = 100 s, the
   paper's) and the tuned mass damper's structural concept (Warburton's closed-form optimum):
   iterations, value+gradient evaluations, Hessian-vector products, simulations, wall time of
   the whole run and to the common optimum (the first iterate within 1e-6 relative of the lower
   final psi of the two), and whether both end at the same optimum (final psi within 1e-6
   relative).

    PYTHONPATH=. python experiments/benchmarks/newton_vs_lbfgsb.py       # ~1.5 min here, 3 repeats
                                   # (plus ~30 s per model for the one-time second-order kernel build)
    PYTHONPATH=. python experiments/benchmarks/newton_vs_lbfgsb.py --t-end 2 --t-end-tmd 20 \\
        --repeats 1 --backend scipy --reverse-t-end 0.5                              # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver
from tsopt.optim import LBFGSB, DesignProblem, TrustNewton
from tsopt.optim.gradients import value_and_grad
from tsopt.optim.hessian import central_hessian, hessian, hessian_vector_product
from tsopt.params import DesignSpace
from tsopt.studies.tracking.records import source_digest
from tsopt.systems.pendulum import ElasticPendulum
from tsopt.systems.tmd import TunedMassDamper

SAME = 1e-6  # relative psi difference that counts as the same optimum


def tmd_exact_hessian(system: TunedMassDamper, space: DesignSpace, u: np.ndarray) -> np.ndarray:
    """d^2 psi_finite / du^2 of the tuned mass damper in closed form: ``x0^T (P - E^T P E) x0``
    with ``A^T P + P A = -C^T C`` (solved as a Kronecker system) and ``E = exp(A t_end)``,
    differentiated twice by torch autograd."""
    lower = torch.tensor([lo for lo, _ in space.bounds()], dtype=torch.float64)
    scale = torch.tensor(space.scale(), dtype=torch.float64)
    nominal = {k: p.nominal.item() for k, p in space.all.items()}
    m1, m2, k1, T = system.m1, system.m2, system.k1, float(system.t_end)

    def psi(uu):
        p = dict(nominal)
        p.update({k: lower[i] + uu[i] * scale[i] for i, k in enumerate(space.names)})
        k_a, c_a, g = (torch.as_tensor(p[k], dtype=torch.float64) for k in ("k_a", "c_a", "g"))
        z, one = torch.zeros((), dtype=torch.float64), torch.ones((), dtype=torch.float64)
        A = torch.stack([
            torch.stack([z, z, one, z]), torch.stack([z, z, z, one]),
            torch.stack([-(k1 + k_a) / m1, k_a / m1, -(c_a + g) / m1, c_a / m1]),
            torch.stack([k_a / m2, -k_a / m2, c_a / m2, -c_a / m2]),
        ])
        eye = torch.eye(4, dtype=torch.float64)
        Q = torch.zeros(4, 4, dtype=torch.float64)
        Q[0, 0] = 1.0
        # row-major vec: vec(A^T P) = (A^T kron I) vec(P), vec(P A) = (I kron A^T) vec(P)
        At = A.T.contiguous()
        P = torch.linalg.solve(torch.kron(At, eye) + torch.kron(eye, At), -Q.reshape(-1)).reshape(4, 4)
        E = torch.linalg.matrix_exp(A * T)
        x0 = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=torch.float64)
        return x0 @ (P - E.T @ P @ E) @ x0

    return torch.autograd.functional.hessian(psi, torch.tensor(u, dtype=torch.float64)).numpy()


def rel(a, b) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def cases(args):
    out = []
    pendulum = ElasticPendulum(t_end=args.t_end)
    theta = SquaredStateIntegral("theta")
    for concept in args.concepts:
        out.append((f"pendulum {concept}", pendulum, theta, DesignSpace.for_concept(pendulum, concept)))
    tmd = TunedMassDamper(t_end=args.t_end_tmd)
    out.append(("tmd structural", tmd, SquaredStateIntegral("x1"), DesignSpace.for_concept(tmd, "structural")))
    return out


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def hvp_table(args, solver) -> list[dict]:
    tight = Solver(backend="scipy" if args.backend == "scipy" else "numba", rtol=1e-12, atol=1e-14)
    rows = []
    for name, system, criterion, space in cases(args):
        u = space.start()
        h = space.dim
        v = np.random.default_rng(0).standard_normal(h)
        # warm-up: kernel builds and loads are not part of the times
        value_and_grad(system, criterion, space, u, solver, "forward")
        hessian_vector_product(system, criterion, space, u, v, solver)
        t_vg, t_one, t_full = [], [], []
        for _ in range(args.repeats):
            t_vg.append(timed(lambda: value_and_grad(system, criterion, space, u, solver, "forward"))[0])
            t_one.append(timed(lambda: hessian_vector_product(system, criterion, space, u, v, solver))[0])
            t_full.append(timed(lambda: hessian(system, criterion, space, u, solver))[0])
        H = hessian(system, criterion, space, u, solver)
        H_fd = central_hessian(system, criterion, space, u, tight)
        H_tight = hessian(system, criterion, space, u, tight)
        row = {"case": name, "h": h, "vg_s": statistics.median(t_vg),
               "one_ratio": statistics.median(a / b for a, b in zip(t_one, t_vg)),
               "full_ratio": statistics.median(a / b for a, b in zip(t_full, t_vg)),
               "err_fd": rel(H, H_fd), "err_fd_tight": rel(H_tight, H_fd),
               "symmetry": rel(H, H.T) if h > 1 else 0.0}
        raw = hessian_vector_product(system, criterion, space, u, np.eye(h), solver).hv
        row["asymmetry"] = float(np.linalg.norm(raw - raw.T) / np.linalg.norm(raw))
        if isinstance(system, TunedMassDamper):
            H_exact = tmd_exact_hessian(system, space, u)
            row["err_exact"], row["err_exact_tight"] = rel(H, H_exact), rel(H_tight, H_exact)
        rows.append(row)
    return rows


def reverse_row(args) -> dict | None:
    if args.reverse_t_end <= 0:
        return None
    system = ElasticPendulum(t_end=args.reverse_t_end)
    criterion, space = SquaredStateIntegral("theta"), DesignSpace.for_concept(system, "global")
    td = Solver(backend="torchdiffeq", method="dopri8", rtol=1e-10, atol=1e-12)
    fwd = Solver(backend=args.backend)
    u, h = space.start(), space.dim
    value_and_grad(system, criterion, space, u, fwd, "forward")
    hessian_vector_product(system, criterion, space, u, np.eye(h), fwd)
    t_bp, t_rev, t_vg = [], [], []
    for _ in range(args.repeats):
        t_vg.append(timed(lambda: value_and_grad(system, criterion, space, u, fwd, "forward"))[0])
        t_bp.append(timed(lambda: value_and_grad(system, criterion, space, u, td, "backprop"))[0])
        t_rev.append(timed(lambda: hessian_vector_product(system, criterion, space, u, np.eye(h), td, "reverse"))[0])
    H_rev = hessian(system, criterion, space, u, td, "reverse")
    H_so = hessian(system, criterion, space, u, fwd)
    return {"t_end": args.reverse_t_end, "h": h, "vs_backprop": statistics.median(a / b for a, b in zip(t_rev, t_bp)),
            "vs_forward": statistics.median(a / b for a, b in zip(t_rev, t_vg)),
            "err_vs_second_order": rel(H_rev, H_so)}


def first_within(history, target) -> dict | None:
    return next((e for e in history if e["psi_best"] is not None and e["psi_best"] <= target * (1 + SAME)), None)


def optimizer_table(args, solver) -> list[dict]:
    rows = []
    for name, system, criterion, space in cases(args):
        pr = DesignProblem(system, criterion, space, solver=solver, name=name)
        opts = {"lbfgsb": LBFGSB(), "newton": TrustNewton()}
        # warm-up (kernel builds and loads), then the two optimizers alternate round by round
        pr.value_and_grad(space.start())
        pr.hessp(space.start(), np.eye(space.dim))
        runs = {k: [] for k in opts}
        for _ in range(args.repeats):
            for key, opt in opts.items():
                runs[key].append(opt.minimize(pr))
                runs[key][-1].n_hessp = pr.n_hessp  # not a field of the record: kept here
        best = min(r.psi for rs in runs.values() for r in rs)
        for key, rs in runs.items():
            r = rs[0]
            hit = [first_within(x.history, best) for x in rs]
            rows.append({
                "case": name, "optimizer": key, "psi": r.psi, "x": r.x,
                "iterations": r.history[-1]["iteration"], "n_gradients": r.n_gradients, "n_hessp": r.n_hessp,
                "n_simulations": r.n_simulations, "wall_s": statistics.median(x.wall_s for x in rs),
                "iterations_to_optimum": None if hit[0] is None else hit[0]["iteration"],
                "sims_to_optimum": None if hit[0] is None else hit[0]["n_simulations"],
                "wall_to_optimum_s": None if None in hit else statistics.median(e["elapsed_s"] for e in hit),
                "stop_reason": r.stop_reason,
            })
        a, b = rows[-2], rows[-1]
        # the two alternate round by round: the ratio within a round sees the same load
        b["wall_ratio"] = statistics.median(n.wall_s / m.wall_s for n, m in zip(runs["newton"], runs["lbfgsb"]))
        a["wall_ratio"] = 1.0
        same = abs(a["psi"] - b["psi"]) <= SAME * min(abs(a["psi"]), abs(b["psi"]))
        for r in (a, b):
            r["same_optimum"] = bool(same)
            r["rel_to_best"] = (r["psi"] - best) / abs(best)
        if isinstance(system, TunedMassDamper):
            ref = space.to_unit(system.h2_optimum())
            for r in (a, b):
                r["x_err_warburton"] = float(np.max(np.abs(np.asarray(r["x"]) - ref)))
    return rows


def fmt(v, spec=".3g") -> str:
    return "-" if v is None else format(v, spec)


def markdown(hvp, rev, opt) -> str:
    lines = ["### Hessian-vector products (directional second-order sensitivities)", "",
             "| case | h | value+gradient (s) | one product / value+gradient | whole Hessian / value+gradient "
             "| rel. error vs central differences (tight) | same at rtol 1e-12 | vs exact | same at rtol 1e-12 | asymmetry |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in hvp:
        lines.append(f"| {r['case']} | {r['h']} | {r['vg_s']:.3g} | {r['one_ratio']:.2f} | {r['full_ratio']:.2f} | "
                     f"{r['err_fd']:.1e} | {r['err_fd_tight']:.1e} | {fmt(r.get('err_exact'), '.1e')} | "
                     f"{fmt(r.get('err_exact_tight'), '.1e')} | {r['asymmetry']:.1e} |")
    if rev is not None:
        lines += ["", f"Reverse over reverse (torchdiffeq dopri8 rtol 1e-10, pendulum global, t_end = {rev['t_end']:g} s, "
                  f"the whole Hessian, h = {rev['h']}): {rev['vs_backprop']:.2f} x its backprop value+gradient, "
                  f"{rev['vs_forward']:.0f} x the forward value+gradient; relative difference from second_order "
                  f"{rev['err_vs_second_order']:.1e}."]
    lines += ["", "### Trust-region Newton (trust-constr + exact hessp) against L-BFGS-B", "",
              "| case | optimizer | psi | iterations | value+gradient | Hessian-vector products | simulations | wall (s) "
              "| wall / L-BFGS-B's | iterations / simulations / wall (s) to the optimum | same optimum |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in opt:
        to = (f"{fmt(r['iterations_to_optimum'], 'd')} / {fmt(r['sims_to_optimum'], 'd')} / "
              f"{fmt(r['wall_to_optimum_s'], '.2f')}")
        same = "yes" if r["same_optimum"] else f"no ({r['rel_to_best']:.1e} above)"
        lines.append(f"| {r['case']} | {r['optimizer']} | {r['psi']:.10g} | {r['iterations']} | {r['n_gradients']} | "
                     f"{r['n_hessp']} | {r['n_simulations']} | {r['wall_s']:.2f} | {r['wall_ratio']:.2f} | {to} | {same} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--t-end", type=float, default=100.0, help="pendulum horizon (s); the paper's 100 s")
    ap.add_argument("--t-end-tmd", type=float, default=300.0, help="tuned mass damper horizon (s)")
    ap.add_argument("--concepts", nargs="+", default=["controller", "structural", "global"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--backend", default="auto", choices=["auto", "numba", "scipy"],
                    help="integration backend of the forward and second-order solves")
    ap.add_argument("--reverse-t-end", type=float, default=10.0, help="horizon of the reverse-over-reverse row (0: skip)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    torch.set_num_threads(1)
    solver = Solver(backend=args.backend)
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores; "
          f"load average at start {os.getloadavg()[0]:.2f}")
    print(f"tsopt sources: {source_digest()}")
    t0 = time.perf_counter()
    hvp = hvp_table(args, solver)
    rev = reverse_row(args)
    opt = optimizer_table(args, solver)
    print(markdown(hvp, rev, opt))
    print(f"\nload average at end {os.getloadavg()[0]:.2f}; {time.perf_counter() - t0:.0f} s")
    rec = {"hvp": hvp, "reverse": rev, "optimizers": opt}
    if args.json is not None:
        args.json.write_text(json.dumps(rec, indent=2))
    return rec


if __name__ == "__main__":
    main()
