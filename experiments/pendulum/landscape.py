"""Landscape scans of the pendulum criterion psi(c, d, k), eq. (43), in batched solves.

Evidence for the discussion in experiments/pendulum/README.md: where the optima of the three
concepts lie in this model, whether the landscape is multimodal, and what the paper's Table 4
designs score here. Every grid is ONE batched simulation (all designs in one solve).

    python experiments/pendulum/landscape.py [--n 41] [--out experiments/pendulum]

Writes landscape.png, landscape.md (grid minima, paper points) and landscape.npz.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import tsopt  # noqa: E402
from tsopt.systems.pendulum import TABLE4  # noqa: E402


def psi_grid(system, criterion, c, d, k, solver):
    c, d, k = np.broadcast_arrays(c, d, k)
    params = {n: torch.tensor(v.ravel(), dtype=torch.float64) for n, v in (("c", c), ("d", d), ("k", k))}
    tr = tsopt.simulate(system, criterion, params, solver=solver)
    return tr.psi.numpy().reshape(c.shape), tr.failed.numpy().reshape(c.shape)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=41, help="grid points per axis")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent)
    args = ap.parse_args()
    torch.set_num_threads(1)
    solver = tsopt.Solver(rtol=1e-9, atol=1e-11)
    criterion = tsopt.SquaredStateIntegral("theta")
    n = args.n
    ks = np.linspace(-4, 4, 4 * n + 1)
    cs = np.linspace(10, 40, n)
    ds = np.geomspace(0.1, 10, n)
    C, D = np.meshgrid(cs, ds, indexing="ij")
    lines = ["# Landscape of psi = int_0^100 theta^2 dt (rad^2 s)", "",
             f"Grids: k on {len(ks)} points in [-4, 4]; (c, d) on {n} x {n} points (d log-spaced), "
             "scipy DOP853 rtol 1e-9. Command: `python experiments/pendulum/landscape.py`.", ""]
    fig, ax = plt.subplots(2, 3, figsize=(15, 8.5))
    data = {}
    for row, branch in enumerate(("compressed", "stretched")):
        system = tsopt.ElasticPendulum(r0_branch=branch)
        t0 = time.perf_counter()
        psi_k, fail_k = psi_grid(system, criterion, 20.0, 1.0, ks, solver)
        psi_cd, fail_cd = psi_grid(system, criterion, C, D, 1.0, solver)
        psi_cd4, fail_cd4 = psi_grid(system, criterion, C, D, 4.0, solver)
        paper = {c: psi_grid(system, criterion, *(np.array([TABLE4[c][v]]) for v in "cdk"), solver)[0][0] for c in TABLE4}
        wall = time.perf_counter() - t0
        data[branch] = dict(psi_k=psi_k, psi_cd=psi_cd, psi_cd4=psi_cd4)
        ik = np.nanargmin(psi_k)
        icd = np.unravel_index(np.nanargmin(psi_cd), psi_cd.shape)
        icd4 = np.unravel_index(np.nanargmin(psi_cd4), psi_cd4.shape)
        nfail = int(fail_k.sum() + fail_cd.sum() + fail_cd4.sum())
        lines += [f"## r0 branch: {branch} (x0 r = {system.initial_state(system.prepare(system.values()))[0, 1].item():.4f} m at c = 20)", "",
                  f"{len(ks) + 2 * n * n + 3} designs in {wall:.1f} s, {nfail} failed.", "",
                  "| scan | grid minimum | psi |", "|---|---|---|",
                  f"| controller: k, (c, d) = (20, 1) | k = {ks[ik]:.3f} | {psi_k[ik]:.5g} |",
                  f"| structural: (c, d), k = 1 | c = {cs[icd[0]]:.2f}, d = {ds[icd[1]]:.3f} | {psi_cd[icd]:.5g} |",
                  f"| (c, d) at k = 4 | c = {cs[icd4[0]]:.2f}, d = {ds[icd4[1]]:.3f} | {psi_cd4[icd4]:.5g} |",
                  "", "| paper Table 4 design | c, d, k | psi in this model |", "|---|---|---|"]
        lines += [f"| {c} | {TABLE4[c]['c']}, {TABLE4[c]['d']}, {TABLE4[c]['k']} | {paper[c]:.5g} |" for c in TABLE4]
        lines += [""]
        a = ax[row, 0]
        a.semilogy(ks, psi_k, color="k")
        a.axvline(TABLE4["controller"]["k"], color="tab:purple", ls="--", label="paper k = -0.134")
        a.axvline(1.0, color="0.6", ls=":", label="original k = 1")
        a.set_xlabel("k")
        a.set_ylabel(r"$\psi$")
        a.set_title(f"{branch}: controller scan (c=20, d=1)")
        a.legend(fontsize=8)
        for j, (Z, kk, title) in enumerate(((psi_cd, 1.0, "structural scan (k=1)"), (psi_cd4, 4.0, "(c, d) at k=4"))):
            a = ax[row, j + 1]
            m = a.pcolormesh(cs, ds, np.log10(Z.T), shading="auto", cmap="viridis")
            fig.colorbar(m, ax=a, label=r"log$_{10}\psi$")
            a.set_yscale("log")
            a.set_xlabel("c (N/m)")
            a.set_ylabel("d (N s/m)")
            a.set_title(f"{branch}: {title}")
            key = "structural" if kk == 1.0 else "global"
            a.plot(TABLE4[key]["c"], TABLE4[key]["d"], "x", color="tab:purple", ms=10, mew=2, label=f"paper {key}")
            a.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "landscape.png", dpi=110)
    np.savez_compressed(args.out / "landscape.npz", ks=ks, cs=cs, ds=ds,
                        **{f"{b}_{k}": v for b, dd in data.items() for k, v in dd.items()})
    (args.out / "landscape.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
