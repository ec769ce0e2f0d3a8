"""Is the best design the best? An exhaustive grid of the pendulum's whole design box, polished.

Issue 23, item 6: for each of the three concepts of the elastic pendulum (section 4, eq. 43:
psi = int_0^100 theta^2 dt), the whole box on a uniform grid in the scaled coordinates, bounds
included (controller: k on ``nk`` points; structural: (c, d) on ``nc x nd``; global: (c, d, k) on
``nc x nd x nk``), each block of ``--block`` designs ONE batched solve. Every discrete local minimum
of the grid (no lower value among its up to 3**h - 1 grid neighbours, ``scipy.ndimage``) is then
polished by L-BFGS-B, all of them together, one batched solve with sensitivities per round
(``tsopt.optim.batched.polish_batched``, the multi-start's loop, nothing dropped). The distinct
polished minima are the concept's local minima that the grid resolves; the lowest is psi*.

    python experiments/pendulum/exhaustive.py [--n 30 30 40] [--block 4096] [--out experiments/pendulum]

The problem is the optimizer study's (the model's defaults, the default solver, forward
sensitivities), so psi* here is comparable with experiments/optimizers/results.md. Writes
``exhaustive.md`` (the table the pendulum README quotes) and ``exhaustive.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import minimum_filter

import tsopt
from tsopt.optim.batched import polish_batched

CONCEPTS = ("controller", "structural", "global")


def grid_axes(space: tsopt.DesignSpace, n: dict[str, int]) -> list[np.ndarray]:
    """One uniform axis of scaled values per free parameter, both bounds included."""
    return [np.linspace(0.0, 1.0, n[name]) for name in space.names]


def scan(problem: tsopt.DesignProblem, axes: list[np.ndarray], block: int) -> np.ndarray:
    """psi on the grid of ``axes`` (failed designs get the problem's penalty), block by block."""
    U = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    psi = np.empty(len(U))
    for lo in range(0, len(U), block):
        psi[lo:lo + block] = problem.evaluate(U[lo:lo + block])
    return psi.reshape([len(a) for a in axes])


def grid_minima(psi: np.ndarray, penalty: float) -> np.ndarray:
    """Indices ``(m, h)`` of the grid points no higher than any neighbour (ties kept), failed
    designs (psi at the ``penalty``: a plateau of equal values) left out."""
    low = minimum_filter(psi, size=3, mode="nearest")
    return np.argwhere((psi <= low) & (psi < penalty))


def study(concept: str, n: dict[str, int], block: int) -> dict:
    system = tsopt.ElasticPendulum()
    space = tsopt.DesignSpace.for_concept(system, concept)
    problem = tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("theta"), space, sensitivity="forward",
                                  name=concept)
    axes = grid_axes(space, n)
    t0 = time.perf_counter()
    psi = scan(problem, axes, block)
    t_scan = time.perf_counter() - t0
    failed = problem.n_failed
    idx = grid_minima(psi, problem.failure_penalty)
    starts = np.array([[axes[j][i[j]] for j in range(len(axes))] for i in idx])
    sims_scan = problem.n_simulations
    t1 = time.perf_counter()
    out = polish_batched(problem, starts, name="exhaustive", gtol=1e-9, maxfun=200)
    t_polish = time.perf_counter() - t1
    minima = []
    for m in out.minima:
        params = space.physical(np.asarray(m["x"]))
        minima.append({"params": {k: float(params[k]) for k in space.names}, "psi": m["psi"], "grid_minima": m["starts"]})
    i_best = np.unravel_index(np.argmin(psi), psi.shape)
    grid_best = space.physical(np.array([axes[j][i_best[j]] for j in range(len(axes))]))
    return {
        "concept": concept, "free": list(space.names), "bounds": [list(b) for b in space.bounds()],
        "grid": [len(a) for a in axes], "designs": int(psi.size), "failed": int(failed),
        "scan_s": round(t_scan, 1), "polish_s": round(t_polish, 1), "solves_scan": int(sims_scan),
        "solves_polish": int(problem.n_simulations - sims_scan), "grid_minima": len(idx),
        "grid_best": {"params": {k: float(grid_best[k]) for k in space.names}, "psi": float(psi[i_best])},
        "polish_status": {s: sum(1 for q in out.starts if q["status"] == s) for s in sorted({q["status"] for q in out.starts})},
        "minima": minima, "psi_star": minima[0]["psi"] if minima else math.nan,
    }


def markdown(rows: list[dict], command: str) -> str:
    lines = ["# Exhaustive grids of the pendulum's design box, polished", "",
             f"Command: `{command}`. Each grid is uniform in the scaled coordinates, bounds included; every "
             "discrete local minimum of the grid is polished by L-BFGS-B (gtol 1e-9, at most 200 evaluations "
             "each), all together in batched solves. Minima closer than 1e-3 (scaled) are one.", "",
             "| concept | grid | designs (failed) | grid minima polished | scan s | polish s (solves) | distinct minima | psi* |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['concept']} | {' x '.join(map(str, r['grid']))} ({', '.join(r['free'])}) | {r['designs']} "
                     f"({r['failed']}) | {r['grid_minima']} | {r['scan_s']} | {r['polish_s']} ({r['solves_polish']}) | "
                     f"{len(r['minima'])} | {r['psi_star']:.10g} |")
    for r in rows:
        lines += ["", f"## {r['concept']}: the distinct polished minima", "",
                  "| " + " | ".join(r["free"]) + " | psi | grid minima that polish to it |",
                  "|" + "---|" * (len(r["free"]) + 2)]
        for m in r["minima"]:
            lines.append("| " + " | ".join(f"{m['params'][k]:.6g}" for k in r["free"]) + f" | {m['psi']:.10g} | {m['grid_minima']} |")
        gb = r["grid_best"]
        lines += ["", f"Lowest grid point: {', '.join(f'{k} = {v:.4g}' for k, v in gb['params'].items())}, psi {gb['psi']:.6g}. "
                  f"Polish: {', '.join(f'{v} {k}' for k, v in r['polish_status'].items())}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs=3, default=[30, 30, 40], metavar=("NC", "ND", "NK"),
                    help="grid points along c, d and k (default 30 30 40)")
    ap.add_argument("--block", type=int, default=4096, help="designs per batched solve")
    ap.add_argument("--concepts", nargs="+", default=list(CONCEPTS), choices=CONCEPTS)
    ap.add_argument("--out", type=Path, default=Path("experiments/pendulum"))
    args = ap.parse_args(argv)
    if min(args.n) < 3:
        raise SystemExit(f"--n {args.n}: at least 3 points per axis (a local minimum needs neighbours)")
    if args.block < 1:
        raise SystemExit(f"--block={args.block} must be >= 1")
    n = dict(zip(("c", "d", "k"), args.n))
    rows = []
    for concept in args.concepts:
        rows.append(study(concept, n, args.block))
        r = rows[-1]
        print(f"{concept}: {r['designs']} designs in {r['scan_s']} s, {r['grid_minima']} grid minima polished in "
              f"{r['polish_s']} s: {len(r['minima'])} distinct minima, psi* = {r['psi_star']:.10g}", flush=True)
    command = "python experiments/pendulum/exhaustive.py" + ("" if argv is None and args.n == [30, 30, 40] else
                                                              f" --n {' '.join(map(str, args.n))}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "exhaustive.json").write_text(json.dumps(rows, indent=1) + "\n")
    (args.out / "exhaustive.md").write_text(markdown(rows, command))
    return rows


if __name__ == "__main__":
    main()
