"""How many starts and which cluster radius the batched multi-start needs on the pendulum's global
concept (issue 23, item 2: the defaults of ``optimizer=multistart``, chosen by this measurement).

For every (n_starts, cluster_radius) pair, ``tsopt.MultiStartLBFGSB`` (Sobol starts) runs from the
random starts of the optimizer study's seeds (``DesignSpace.random_start(seed)``). The script prints
the success rate (psi within 1e-3 relative of the best psi of the whole box, 0.2821319945:
``experiments/pendulum/exhaustive.md``), the solves and the wall time, as a markdown table.

    python experiments/optimizers/multistart_defaults.py [--n-starts 32 64] [--radii 0 0.05] [--seeds 10]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import tsopt

#: psi* of the pendulum's global concept (experiments/pendulum/exhaustive.md)
PSI_STAR = 0.2821319945


def measure(n_starts: int, radius: float, seeds: range, t_end: float) -> dict:
    system = tsopt.ElasticPendulum(t_end=t_end)
    space = tsopt.DesignSpace.for_concept(system, "global")
    problem = tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("theta"), space, sensitivity="forward",
                                  name="global")
    psi, sims, walls = [], [], []
    for seed in seeds:
        opt = tsopt.MultiStartLBFGSB(n_starts=n_starts, cluster_radius=radius, seed=seed)
        t0 = time.perf_counter()
        r = opt.minimize(problem, space.random_start(seed))
        walls.append(time.perf_counter() - t0)
        psi.append(r.psi)
        sims.append(r.n_simulations)
    return {"n_starts": n_starts, "cluster_radius": radius, "psi": psi, "simulations": sims, "wall_s": walls}


def row(m: dict, psi_star: float) -> str:
    ok = sum(p <= psi_star * (1 + 1e-3) for p in m["psi"])
    s, w = m["simulations"], m["wall_s"]
    return (f"| {m['n_starts']} | {m['cluster_radius']:g} | {ok}/{len(s)} | {np.median(s):.0f} ({min(s)}-{max(s)}) | "
            f"{np.median(w):.1f} ({min(w):.1f}-{max(w):.1f}) |")


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-starts", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--radii", type=float, nargs="+", default=[0.0, 0.05])
    ap.add_argument("--seeds", type=int, default=10, help="random starts 1..N (the optimizer study's seeds)")
    ap.add_argument("--t-end", type=float, default=100.0, help="the pendulum's horizon (100 s: section 4)")
    args = ap.parse_args(argv)
    if args.seeds < 1 or min(args.n_starts) < 1 or min(args.radii) < 0:
        raise SystemExit("--seeds and --n-starts must be >= 1, --radii >= 0")
    # psi* is the box's best at the paper's horizon; a shorter horizon (a quick check) has its own
    psi_star = PSI_STAR if args.t_end == 100.0 else None
    results = [measure(n, r, range(1, args.seeds + 1), args.t_end) for n in args.n_starts for r in args.radii]
    if psi_star is None:
        psi_star = min(min(m["psi"]) for m in results)
    print("| starts | cluster_radius | success | solves: median (min-max) | wall s: median (min-max) |\n"
          "|---|---|---|---|---|")
    for m in results:
        print(row(m, psi_star), flush=True)
    return results


if __name__ == "__main__":
    main()
