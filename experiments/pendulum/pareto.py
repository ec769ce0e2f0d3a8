"""Pareto front of the pendulum's two criteria (paper section 2.1): vibration against control effort.

psi_1 = int_0^T theta^2 dt (rad^2 s, eq. 43) and psi_2 = int_0^T u''^2 dt ((m/s^2)^2 s), the
effort of the suspension law u'' = -k theta theta' (eq. 34), both from one simulation per
design (tsopt.WeightedSum's vector). Per concept (controller: k free; global: c, d, k free):

  - a reference set: ONE batched solve of a k grid (controller) or a scrambled Sobol sample
    (global), and its non-dominated points (tsopt.non_dominated);
  - the two ends of the front by the hierarchical method (tsopt.Lexicographic): min psi_1, then
    min psi_2 with psi_1 within --slack of its optimum; min psi_2 (zero gain), then min psi_1
    with psi_2 <= --tolerance;
  - --points designs each by weighted sums (L-BFGS-B on (1 - w) psi_1 / R_1 + w psi_2 / R_2,
    R = nadir - utopia), by the epsilon-constraint method (SLSQP: min psi_2 s.t. psi_1 <= eps,
    eps evenly over [utopia_1, nadir_1]) and by goal attainment (goals at the utopia point,
    weights along evenly spaced directions, L-BFGS-B on the Kreisselmeier-Steinhauser
    surrogate, sharpness --rho / 20 then --rho, the true max evaluated after);
  - every optimization (ends included) from the --starts best samples of its own scalarization
    that lie at least 0.2 apart in scaled units, the best optimum kept: the global concept's
    landscape has several basins (experiments/pendulum/README.md), and a point that another
    point dominates is marked as the local optimum it is;
  - every optimum re-evaluated at rtol 1e-11.

    python experiments/pendulum/pareto.py [--concepts controller global] [--points 9] [--samples 2048]
        [--t-end 100] [--out experiments/pendulum/pareto]

Writes pareto.json, pareto.png (+ .pdf) and results.md into --out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.stats import qmc  # noqa: E402

import tsopt  # noqa: E402
from tsopt.studies.plots import save  # noqa: E402

CONCEPTS = {"controller": ["control"], "global": ["structural", "control"]}
METHODS = ("weighted_sum", "epsilon_constraint", "goal_attainment")
STYLE = {"weighted_sum": ("o", "tab:blue", "weighted sum (L-BFGS-B)"),
         "epsilon_constraint": ("s", "tab:green", r"$\varepsilon$-constraint (SLSQP)"),
         "goal_attainment": ("^", "tab:red", "goal attainment (KS surrogate, L-BFGS-B)")}


def dominated_by(v, V: np.ndarray, rel: float = 1e-5) -> bool:
    """Whether some row of ``V`` is better than ``v`` in both criteria by more than ``rel``."""
    V = V[np.isfinite(V).all(-1)]
    tol = rel * np.maximum(np.abs(np.asarray(v)), 1e-12)
    return bool(np.any(np.all(V < np.asarray(v) - tol, axis=-1)))


def starts(U: np.ndarray, scores: np.ndarray, m: int, min_dist: float = 0.2, first=None) -> list[np.ndarray]:
    """Up to ``m`` starts: the best samples by ``scores``, each at least ``min_dist`` (scaled units)
    from the ones taken before, so that the starts lie in different basins (``first``: scores
    of the one sample to take before them)."""
    chosen: list[int] = []
    for sc, k in ((first, 1), (scores, m)) if first is not None else ((scores, m),):
        sc = np.where(np.isfinite(sc), sc, np.inf)
        for i in np.argsort(sc, kind="stable"):
            if not np.isfinite(sc[i]) or len(chosen) == m or (k == 1 and chosen):
                break
            if all(np.linalg.norm(U[i] - U[j]) >= min_dist for j in chosen):
                chosen.append(int(i))
    return [U[i] for i in chosen] or [U[int(np.argmin(np.where(np.isfinite(scores), scores, np.inf)))]]


def lexicographic_scores(V: np.ndarray, first: int, quantile: float = 0.1) -> np.ndarray:
    """The samples' own hierarchy: among those whose first criterion is in its lowest ``quantile``,
    the second criterion (others: inf). Starts of a hierarchical run, whose later stages search
    the near-optimal set of the earlier ones (a manifold, where the first criterion is flat)."""
    thr = np.nanquantile(V[:, first], quantile)
    return np.where(V[:, first] <= thr, V[:, 1 - first], np.inf)


class _Runs:
    """The optimizations of one front point from several starts, and the best of them."""

    def __init__(self, base, score) -> None:
        self.base, self.score, self.results = base, score, []

    def best(self) -> tuple[tsopt.OptimizationResult, int]:
        """The run whose optimum scores lowest (``score`` of its psi_1, psi_2, one solve for all)."""
        V = tsopt.criteria_at(self.base, np.array([r.x for r in self.results]))
        s = np.array([self.score(v) for v in V])
        return self.results[int(np.argmin(np.where(np.isfinite(s), s, np.inf)))], len(V)


def lexicographic_choice(first: int, slack: float, tolerance: float):
    """Score for picking among hierarchical runs: the lowest second criterion among the runs whose
    first criterion is within the stage bound of the lowest first criterion found."""
    def pick(V: np.ndarray) -> int:
        # each run bounds the first criterion by its OWN stage optimum; a run whose stage optimum
        # lies within one band of the lowest can end anywhere within two bands of it
        best = np.nanmin(V[:, first])
        ok = V[:, first] <= best + 2.0 * (slack * abs(best) + tolerance) + 1e-12
        return int(np.argmin(np.where(ok, V[:, 1 - first], np.inf)))
    return pick


def _record(r: tsopt.OptimizationResult, extra: dict) -> dict:
    return {**extra, "params": r.params, "x": r.x, "psi_optimized": r.psi, "feasible": bool(r.feasible),
            "stop_reason": r.stop_reason}


def front(concept: str, system, solver, tight, args) -> dict:
    """Everything about one concept's Pareto front (see the module docstring)."""
    t0 = time.perf_counter()
    theta, effort = tsopt.SquaredStateIntegral("theta"), tsopt.SlidingModeEffort()
    vector = tsopt.WeightedSum([theta, effort])
    space = tsopt.DesignSpace(system, CONCEPTS[concept])
    base = tsopt.DesignProblem(system, vector, space, solver, name=concept)
    h = space.dim
    if h == 1:
        U = np.linspace(0.0, 1.0, args.samples)[:, None]
    else:
        U = qmc.Sobol(h, scramble=True, seed=1).random_base2(max(1, math.ceil(math.log2(args.samples))))
    V = tsopt.criteria_at(base, U)
    sims = len(U)
    ok = np.isfinite(V).all(-1)
    lbfgsb = tsopt.LBFGSB(maxiter=args.maxiter, maxfun=args.maxiter + 50)
    slsqp = tsopt.SLSQP(maxiter=args.maxiter, maxfun=args.maxiter + 50)

    # the ends of the front: hierarchical optimization in both priority orders, from several starts
    ends = []
    for first, slack, tol in ((0, args.slack, 0.0), (1, 0.0, args.tolerance)):
        lex = tsopt.Lexicographic(order=[first, 1 - first], slack=slack, tolerance=tol, stage=slsqp)
        # twice the starts of a front point: a later stage searches the whole near-optimal set of
        # the earlier one (for psi_2 first, the (c, d) plane at k = 0, which has several basins)
        x0s = starts(U, lexicographic_scores(V, first), 2 * args.starts, first=V[:, first])
        results = [lex.minimize(base, x0) for x0 in x0s]
        W = tsopt.criteria_at(base, np.array([r.x for r in results]))
        n_sim = sum(r.n_simulations for r in results) + len(results)
        sims += n_sim
        ends.append((results[lexicographic_choice(first, slack, tol)(W)], n_sim, len(results)))
    E = tsopt.criteria_at(base, np.array([ends[0][0].x, ends[1][0].x]))
    utopia = np.array([E[0, 0], E[1, 1]])
    nadir = np.array([E[1, 0], E[0, 1]])
    R = np.maximum(nadir - utopia, 1e-12)
    frac = np.linspace(0.0, 1.0, args.points + 2)[1:-1]
    chosen: dict[str, list] = {m: [] for m in METHODS}

    def sweep(method, settings):
        """Each setting from the best samples of its scalarization and from the previous
        setting's optimum (continuation along the front, from the psi_1-first end)."""
        nonlocal sims
        prev = np.asarray(ends[0][0].x)
        for extra, score, run_from in settings:
            group = _Runs(base, score)
            group.results = [run_from(x0) for x0 in [prev] + starts(U, np.array([score(v) for v in V]), args.starts)]
            r, n = group.best()
            n_sim = sum(q.n_simulations for q in group.results) + n
            sims += n_sim
            chosen[method].append((r, {**extra, "n_starts": len(group.results), "n_simulations": n_sim}))
            prev = np.asarray(r.x)

    def weighted(w):
        weights = np.array([(1.0 - w) / R[0], w / R[1]])
        pr = tsopt.DesignProblem(system, tsopt.WeightedSum([theta, effort], weights.tolist()), space, solver, name=concept)
        return {"w": float(w), "weights": weights.tolist()}, lambda v: float(v @ weights), lambda x0: lbfgsb.minimize(pr, x0)

    def bounded(f):
        eps = float(utopia[0] + f * R[0])
        return ({"eps": eps}, lambda v: v[1] if v[0] <= eps * (1 + 1e-9) else math.inf,
                lambda x0: tsopt.epsilon_constraint(base, objective=1, bounds={0: eps}, optimizer=slsqp, x0=x0))

    def goal(f):
        angle = float(f * math.pi / 2)
        weights = np.array([math.cos(angle) * R[0], math.sin(angle) * R[1]])
        # continuation in the surrogate's sharpness: a sharp KS function is a narrow valley along
        # psi_1 = psi_2's switching line, where L-BFGS-B stalls from afar; a blunt one first
        # brings it near, a sharp one finishes
        prs = [tsopt.DesignProblem(system, tsopt.GoalAttainment([theta, effort], goals=utopia.tolist(),
                                                                weights=weights.tolist(), rho=rho), space, solver, name=concept)
               for rho in (args.rho / 20, args.rho)]

        def run_from(x0):
            blunt = lbfgsb.minimize(prs[0], x0)
            r = lbfgsb.minimize(prs[1], blunt.x)
            r.n_simulations += blunt.n_simulations
            return r

        return ({"angle_deg": math.degrees(angle), "goals": utopia.tolist(), "weights": weights.tolist()},
                lambda v: float(np.max((v - utopia) / weights)), run_from)

    sweep("weighted_sum", [weighted(w) for w in frac])  # w small: psi_1 first
    sweep("epsilon_constraint", [bounded(f) for f in frac])  # eps small: psi_1 first
    sweep("goal_attainment", [goal(f) for f in frac[::-1]])  # direction near psi_2's axis: psi_1 first
    chosen["goal_attainment"].reverse()
    # every optimum (and both ends) at the tight tolerance, in one solve
    X = np.array([ends[0][0].x, ends[1][0].x] + [r.x for m in METHODS for r, _ in chosen[m]])
    T = tsopt.criteria_at(base, X, solver=tight)
    everything = np.concatenate([V, T])
    out = {
        "concept": concept, "free": space.names, "wall_s": None,
        "samples": {"n": len(U), "failed": int((~ok).sum()), "front": [
            {"params": space.physical(U[i]), "psi": V[i].tolist()} for i in np.flatnonzero(tsopt.non_dominated(V))]},
        "ends": {
            "psi_1_first": _record(ends[0][0], {"psi": T[0].tolist(), "slack": args.slack, "n_starts": ends[0][2],
                                                "n_simulations": ends[0][1]}),
            "psi_2_first": _record(ends[1][0], {"psi": T[1].tolist(), "tolerance": args.tolerance, "n_starts": ends[1][2],
                                                "n_simulations": ends[1][1]}),
        },
        "utopia": T[[0, 1], [0, 1]].tolist(), "nadir": T[[1, 0], [0, 1]].tolist(), "methods": {},
    }
    i = 2
    for m in METHODS:
        out["methods"][m] = []
        for r, extra in chosen[m]:
            rec = _record(r, {**extra, "psi": T[i].tolist()})
            # dominated by a sample or by another method's point: a local optimum of its scalarization
            rec["dominated"] = dominated_by(T[i], everything)
            if m == "goal_attainment":
                rec["gamma"] = float(np.max((T[i] - utopia) / np.array(extra["weights"])))
            out["methods"][m].append(rec)
            i += 1
    nd = np.flatnonzero(tsopt.non_dominated(everything))
    out["front"] = [{"method": "sample" if j < len(V) else "optimum", "psi": everything[j].tolist()}
                    for j in nd[np.argsort(everything[nd, 0])]]
    out["n_simulations"] = sims
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out["_cloud"] = V  # for the figure only
    return out


def figure(results: dict, path: Path) -> None:
    concepts = list(results)
    fig, ax = plt.subplots(2, len(concepts), figsize=(6.4 * len(concepts), 9.0), squeeze=False,
                           gridspec_kw={"height_ratios": [3, 2]})
    for j, name in enumerate(concepts):
        res = results[name]
        a, b = ax[0, j], ax[1, j]
        V = res["_cloud"]
        z, n = np.array(res["utopia"]), np.array(res["nadir"])
        span = n - z
        lo, hi = z - 0.08 * span, n + 0.15 * span
        inside = np.isfinite(V).all(-1) & np.all((V >= lo) & (V <= hi), axis=-1)
        a.plot(V[inside, 0], V[inside, 1], ".", color="0.75", ms=3, zorder=1,
               label=f"samples in view ({inside.sum()} of {len(V)})")
        F = np.array([p["psi"] for p in res["front"]])
        a.plot(F[:, 0], F[:, 1], "-", color="0.45", lw=1.0, zorder=2, label="non-dominated set of all points")
        for m in METHODS:
            marker, color, label = STYLE[m]
            P = np.array([r["psi"] for r in res["methods"][m]]).reshape(-1, 2)
            dom = np.array([r["dominated"] for r in res["methods"][m]], dtype=bool)
            a.plot(P[~dom, 0], P[~dom, 1], marker, mfc="none", mec=color, ms=8, mew=1.4, zorder=4, label=label)
            if dom.any():
                a.plot(P[dom, 0], P[dom, 1], marker, mfc=color, mec=color, alpha=0.35, ms=8, zorder=4,
                       label=f"  dominated: a local optimum ({dom.sum()})")
            if m == "goal_attainment":
                for r in res["methods"][m]:
                    g = r["gamma"]
                    w = np.array(r["weights"])
                    a.plot([z[0], z[0] + g * w[0]], [z[1], z[1] + g * w[1]], ":", color=color, lw=0.7, zorder=3)
        for key in ("psi_1_first", "psi_2_first"):
            p = res["ends"][key]["psi"]
            a.plot(p[0], p[1], "*", color="k", ms=12, zorder=5,
                   label=r"lexicographic ends ($\psi_1$ first, $\psi_2$ first)" if key == "psi_1_first" else None)
        a.plot(*z, "+", color="k", ms=10, label="utopia point")
        a.set_xlim(lo[0], hi[0])
        a.set_ylim(lo[1], hi[1])
        a.set_xlabel(r"$\psi_1=\int\theta^2\,dt$ (rad$^2$ s)")
        a.set_ylabel(r"$\psi_2=\int \ddot u^2\,dt$ ((m/s$^2$)$^2$ s)")
        a.set_title(f"{name} concept ({', '.join(res['free'])} free)", fontsize=10)
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
        # the designs along the front (epsilon-constraint points and both ends), normalized to their bounds
        pts = [res["ends"]["psi_1_first"]] + res["methods"]["epsilon_constraint"] + [res["ends"]["psi_2_first"]]
        psi1 = [p["psi"][0] for p in pts]
        for k, nm in enumerate(res["free"]):
            b.plot(psi1, [p["x"][k] for p in pts], "-s", ms=4, label=nm)
        b.set_xlabel(r"$\psi_1$ (rad$^2$ s) along the $\varepsilon$-constraint front")
        b.set_ylabel("design, scaled to its bounds (0: lower, 1: upper)")
        b.set_ylim(-0.05, 1.05)
        b.grid(alpha=0.3)
        b.legend(fontsize=8)
    fig.suptitle(f"Elastic pendulum: vibration against control effort, T = {results[concepts[0]]['t_end']:g} s", fontsize=11)
    fig.tight_layout()
    save(fig, path)


def _fmt(params: dict, free) -> str:
    return ", ".join(f"{params[k]:.4g}" for k in free)


def markdown(results: dict, meta: dict) -> str:
    lines = ["# Pareto front of the pendulum: vibration psi_1 against control effort psi_2", "",
             f"psi_1 = int_0^T theta^2 dt (rad^2 s), psi_2 = int_0^T u''^2 dt ((m/s^2)^2 s), T = {meta['t_end']:g} s. "
             f"Command: `{meta['command']}`; {meta['wall_s']:.0f} s wall on {meta['machine']}. "
             "Every psi is re-evaluated at rtol 1e-11.", ""]
    for name, res in results.items():
        free = ", ".join(res["free"])
        lines += [f"## {name} concept ({free} free)", "",
                  f"{res['samples']['n']} reference samples in one batched solve ({res['samples']['failed']} failed), "
                  f"{len(res['samples']['front'])} of them non-dominated; {res['n_simulations']} simulations, "
                  f"{res['wall_s']:.0f} s in all.", "",
                  f"| method | setting | {free} | psi_1 | psi_2 | starts | simulations | dominated |", "|---|---|---|---|---|---|---|---|"]
        for key, lab in (("psi_1_first", "lexicographic, psi_1 first"), ("psi_2_first", "lexicographic, psi_2 first")):
            e = res["ends"][key]
            setting = f"slack {e['slack']:g}" if "slack" in e else f"tolerance {e['tolerance']:g}"
            lines.append(f"| {lab} | {setting} | {_fmt(e['params'], res['free'])} | {e['psi'][0]:.6g} | {e['psi'][1]:.6g} | "
                         f"{e['n_starts']} | {e['n_simulations']} | |")
        for m in METHODS:
            for r in res["methods"][m]:
                setting = (f"w = {r['w']:.3g}" if m == "weighted_sum" else f"eps = {r['eps']:.5g}" if m == "epsilon_constraint"
                           else f"direction {r['angle_deg']:.1f} deg, gamma {r['gamma']:.4g}")
                lines.append(f"| {m.replace('_', ' ')} | {setting} | {_fmt(r['params'], res['free'])} | {r['psi'][0]:.6g} | "
                             f"{r['psi'][1]:.6g} | {r['n_starts']} | {r['n_simulations']} | {'yes' if r['dominated'] else 'no'} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--concepts", nargs="+", default=list(CONCEPTS), choices=list(CONCEPTS))
    ap.add_argument("--points", type=int, default=9, help="designs per method (>= 1)")
    ap.add_argument("--samples", type=int, default=2048, help="reference samples (k grid or Sobol points, >= 3)")
    ap.add_argument("--t-end", type=float, default=100.0, help="horizon (s); the paper's is 100")
    ap.add_argument("--maxiter", type=int, default=100, help="iterations of every L-BFGS-B / SLSQP run")
    ap.add_argument("--starts", type=int, default=6, help="starts per front point (the best samples of its scalarization)")
    ap.add_argument("--slack", type=float, default=1e-3, help="lexicographic slack of psi_1 (relative)")
    ap.add_argument("--tolerance", type=float, default=1e-6, help="lexicographic bound of psi_2 at zero gain (absolute)")
    ap.add_argument("--rho", type=float, default=200.0, help="sharpness of the goal attainment surrogate (1/gamma)")
    ap.add_argument("--backend", default="auto", choices=["auto", "scipy"], help="integrator backend (auto: compiled)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "pareto")
    args = ap.parse_args(argv)
    if args.points < 1 or args.samples < 3 or args.maxiter < 1 or args.starts < 1:
        ap.error("--points >= 1, --samples >= 3, --maxiter >= 1 and --starts >= 1 are needed")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    solver = tsopt.Solver(backend=args.backend)
    tight = tsopt.Solver(backend=args.backend, rtol=1e-11, atol=1e-13)
    system = tsopt.ElasticPendulum(t_end=args.t_end)
    results = {}
    for concept in args.concepts:
        results[concept] = front(concept, system, solver, tight, args)
        results[concept]["t_end"] = args.t_end
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    meta = {"command": " ".join(["python experiments/pendulum/pareto.py", *(sys.argv[1:] if argv is None else argv)]),
            "t_end": args.t_end, "wall_s": time.perf_counter() - t0,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, load average {load:.1f} at the end",
            "solver": {"backend": args.backend, "rtol": solver.rtol, "atol": solver.atol},
            "args": {k: v for k, v in vars(args).items() if k != "out"}}
    args.out.mkdir(parents=True, exist_ok=True)
    figure(results, args.out / "pareto.png")
    data = {"meta": meta, "concepts": {k: {kk: vv for kk, vv in v.items() if kk != "_cloud"} for k, v in results.items()}}
    (args.out / "pareto.json").write_text(json.dumps(data, indent=1) + "\n")
    (args.out / "results.md").write_text(markdown(results, meta))
    return data


if __name__ == "__main__":
    main()
