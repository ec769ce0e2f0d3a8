"""Where Table 2's optimum lies, and how it moves: psi over (k1/c_1, k2/d_1) and the optimum per variant.

For the longitudinal optimization of section 3.4.1 (the model of ``conf/system/tss_longitudinal.yaml``)
this script

- scans psi of eq. (30) over a grid of the two normalized gains (one batched solve per variant),
- runs L-BFGS-B (forward sensitivities) from Table 2's start (0, 10) within its limits,
- for variants of what the paper leaves open: the reading of the law's ``l`` (``winch_reference``:
  ``equilibrium``, the default, or ``rest``) and the scenario's offsets (in-plane swing angle,
  longitudinal displacement),

and writes ``scan.json`` (grids, optima), ``scan.md`` (the table of optima against Table 2's) and
``scan.png`` / ``.pdf`` (psi above its grid minimum, per variant, with the start, Table 2's optimum
and ours marked).

Usage:
    PYTHONPATH=. python experiments/tss/longitudinal_scan.py [--out experiments/tss/longitudinal_scan]
        [--n 20] [--t-end 800] [--grid 12 10] [--variants default rest swing20 swing60 long2 long10 noswing]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import tsopt
from tsopt.studies.plots import plt, save
from tsopt.systems.tss import TetheredSatelliteSystem
from tsopt.systems.tss.criteria import TSSEnergyCriterion
from tsopt.systems.tss.report import TABLE2

#: The Table 2 model (conf/system/tss_longitudinal.yaml) without the scenario's offsets.
MODEL = dict(L_T=20e3, rho_T=0.3e-3, M_P=170.0, EA=31548.6, D=2500.0, control="longitudinal", normalized_gains=True,
             k1={"value": 0.0, "lower": -0.5, "upper": 10.0}, k2={"value": 10.0, "lower": 0.0, "upper": 1000.0})
#: name: (winch_reference, in_plane_deg, longitudinal_m, what it changes)
VARIANTS = {
    "default": ("equilibrium", 40.0, 5.0, "the experiment's scenario"),
    "rest": ("rest", 40.0, 5.0, "l = first-link stretch from its rest length (the start moves with k1)"),
    "swing20": ("equilibrium", 20.0, 5.0, "half the swing"),
    "swing60": ("equilibrium", 60.0, 5.0, "a wider swing"),
    "long2": ("equilibrium", 40.0, 2.0, "smaller longitudinal offset"),
    "long10": ("equilibrium", 40.0, 10.0, "larger longitudinal offset"),
    "noswing": ("equilibrium", 0.0, 5.0, "no swing: longitudinal vibration only"),
}
SCAN_SOLVER = tsopt.Solver(rtol=1e-8, atol=1e-6)
OPT_SOLVER = tsopt.Solver(rtol=1e-10, atol=1e-8)  # as the experiment (conf/experiment/tss_longitudinal.yaml)


def model(variant: str, n: int, t_end: float) -> TetheredSatelliteSystem:
    ref, in_plane, longitudinal, _ = VARIANTS[variant]
    return TetheredSatelliteSystem(n=n, t_end=t_end, winch_reference=ref, in_plane_deg=in_plane,
                                   longitudinal_m=longitudinal, **MODEL)


def scan(system, k1s: np.ndarray, k2s: np.ndarray) -> np.ndarray:
    """psi on the grid ``(len(k1s), len(k2s))``, one batched solve."""
    K1, K2 = np.meshgrid(k1s, k2s, indexing="ij")
    tr = tsopt.simulate(system, TSSEnergyCriterion(), {"k1": torch.tensor(K1.ravel()), "k2": torch.tensor(K2.ravel())},
                        solver=SCAN_SOLVER)
    return tr.psi.numpy().reshape(K1.shape)


def optimize(system) -> dict:
    space = tsopt.DesignSpace.for_concept(system, "controller")
    problem = tsopt.DesignProblem(system, TSSEnergyCriterion(), space, OPT_SOLVER, sensitivity="forward", name="controller")
    r = tsopt.LBFGSB().minimize(problem)
    return {"k1": r.params["k1"], "k2": r.params["k2"], "psi": r.psi, "psi_start": r.psi_initial,
            "n_simulations": r.n_simulations, "stop_reason": r.stop_reason, "wall_s": r.wall_s}


def grid_axes(n1: int, n2: int) -> tuple[np.ndarray, np.ndarray]:
    """k1/c_1 over Table 2's limits, denser near 0; k2/d_1 over [0, 1000], denser near 0."""
    lo1, hi1 = TABLE2["k1"]["limits"]
    k1s = np.unique(np.concatenate([np.linspace(lo1, 0.0, max(2, n1 // 2 + 1)), np.geomspace(0.1, hi1, max(1, n1 - n1 // 2 - 1))]))
    hi2 = TABLE2["k2"]["limits"][1]
    k2s = np.concatenate([[0.0], np.geomspace(1.0, hi2, n2 - 1)]) if n2 > 1 else np.array([0.0])
    return k1s, k2s


def figure(out: Path, results: dict, k1s, k2s) -> None:
    names = list(results)
    cols = min(4, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    x = np.arange(len(k1s))
    for ax, name in zip(axes.ravel(), names):
        r = results[name]
        P = np.asarray(r["psi_grid"])
        rel = (P - np.nanmin(P)) / abs(np.nanmin(P))
        im = ax.pcolormesh(np.arange(len(k2s)), x, np.log10(rel + 1e-7), shading="nearest", cmap="viridis")
        fig.colorbar(im, ax=ax, label=r"$\log_{10}(\psi/\psi_{\min}-1)$")
        ax.set_xticks(np.arange(len(k2s))[::2], [f"{v:.3g}" for v in k2s[::2]], fontsize=7)
        ax.set_yticks(x[::2], [f"{v:.3g}" for v in k1s[::2]], fontsize=7)

        def at(k1, k2):  # grid-index coordinates of a design (piecewise linear in the tick values)
            return np.interp(k2, k2s, np.arange(len(k2s))), np.interp(k1, k1s, x)

        for (k1, k2), mk, lab in (((0.0, 10.0), "o", "start"), ((-0.275, 101.08), "*", "Table 2"),
                                  ((r["optimum"]["k1"], r["optimum"]["k2"]), "x", "L-BFGS-B")):
            ax.plot(*at(k1, k2), mk, color="white" if mk != "x" else "red", ms=9, mec="black", label=lab)
        ax.set_title(f"{name}: {VARIANTS[name][3]}", fontsize=8)
        ax.set_xlabel(r"$k_2/d_1$")
        ax.set_ylabel(r"$k_1/c_1$")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7, loc="upper right")
    fig.suptitle("Tether longitudinal optimization: psi of eq. (30) above the grid minimum, per scenario variant", fontsize=10)
    fig.tight_layout()
    save(fig, out / "scan.png")


def markdown(results: dict) -> str:
    lines = ["| variant | winch_reference | in-plane (deg) | longitudinal (m) | k1/c_1 | k2/d_1 | psi (J s) | psi start (J s) | change | "
             "psi of Table 2's design (J s) | grid minimum (k1/c_1, k2/d_1): psi (J s) | sims | stop |", "|" + "---|" * 13]
    for name, r in results.items():
        ref, ip, lo, _ = VARIANTS[name]
        o = r["optimum"]
        P = np.asarray(r["psi_grid"])
        i, j = np.unravel_index(np.nanargmin(P), P.shape)
        grid_min = f"({r['k1s'][i]:.3g}, {r['k2s'][j]:.3g}): {P[i, j]:.9g}"
        lines.append(f"| {name} | {ref} | {ip:g} | {lo:g} | {o['k1']:.4g} | {o['k2']:.4g} | {o['psi']:.9g} | {o['psi_start']:.9g} | "
                     f"{100 * (o['psi'] / o['psi_start'] - 1):+.3g} % | {r['psi_table2']:.9g} | {grid_min} | {o['n_simulations']} | "
                     f"{o['stop_reason']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="experiments/tss/longitudinal_scan")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--t-end", type=float, default=800.0)
    ap.add_argument("--grid", type=int, nargs=2, default=[12, 10], metavar=("N_K1", "N_K2"))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    a = ap.parse_args(argv)
    if min(a.grid) < 2:
        ap.error("--grid needs at least 2 points per gain")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    k1s, k2s = grid_axes(*a.grid)
    results = {}
    for name in a.variants:
        t0 = time.perf_counter()
        system = model(name, a.n, a.t_end)
        grid = scan(system, k1s, k2s)
        opt = optimize(system)
        table2 = float(tsopt.simulate(system, TSSEnergyCriterion(), {"k1": torch.tensor(-0.275, dtype=torch.float64),
                                                                  "k2": torch.tensor(101.08, dtype=torch.float64)},
                                      solver=OPT_SOLVER).psi[0])
        results[name] = {"psi_grid": grid.tolist(), "k1s": k1s.tolist(), "k2s": k2s.tolist(), "optimum": opt, "psi_table2": table2}
        print(f"{name:8s} k1/c_1 = {opt['k1']:8.4f}  k2/d_1 = {opt['k2']:8.3f}  psi {opt['psi']:.9g} "
              f"(start {opt['psi_start']:.9g}, Table 2's design {table2:.9g})  {time.perf_counter() - t0:.1f} s", flush=True)
    record = {"n": a.n, "t_end": a.t_end, "k1_over_c1": k1s.tolist(), "k2_over_d1": k2s.tolist(), "variants": results}
    (out / "scan.json").write_text(json.dumps(record, indent=1))
    (out / "scan.md").write_text(markdown(results))
    figure(out, results, k1s, k2s)
    return record


if __name__ == "__main__":
    main()
