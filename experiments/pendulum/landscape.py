"""Landscape scans of the pendulum criterion psi(c, d, k), eq. (43), in batched solves.

Evidence for the discussion in experiments/pendulum/README.md: where the optima of the three
concepts lie in this model, whether the landscape is multimodal, what the paper's Table 4
designs score here, and how the reading of W_ini (section 4.2) and the branch of eq. (42) move
the optima. Every grid is ONE batched simulation (all designs in one solve).

    python experiments/pendulum/landscape.py [--n 41] [--out experiments/pendulum] [--t-end 100]

Scans, for the default model (W_ini_reading=literal, r0_branch=compressed):
  - k on 4 n + 1 points at Table 3's (c, d) (the controller concept), and a fine k scan around
    the optimum and the paper's printed gain;
  - (c, d) on n x n points (d log-spaced) at k = 1 (the structural concept), at k = 4 (where
    the paper's global design lies) and at k = -4 (where CMA-ES finds the lowest psi);
  - d on 8 n + 1 points along c = 40, k = 4 through the paper's global design.
and the k and (c, d) scans at k = 1 for the other readings (literal/stretched and
above_equilibrium/compressed, the reading this code used before issue 7).

Writes landscape.png (default model), landscape_readings.png (other readings), landscape.md
(grid minima, the paper's points) and landscape.npz.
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

#: (W_ini_reading, r0_branch) of the scans; the first is the default model
MODELS = [("literal", "compressed"), ("literal", "stretched"), ("above_equilibrium", "compressed")]


def psi_grid(system, criterion, c, d, k, solver):
    c, d, k = np.broadcast_arrays(c, d, k)
    params = {n: torch.tensor(v.ravel(), dtype=torch.float64) for n, v in (("c", c), ("d", d), ("k", k))}
    tr = tsopt.simulate(system, criterion, params, solver=solver)
    return tr.psi.numpy().reshape(c.shape), tr.failed.numpy().reshape(c.shape)


def _cd_panel(fig, a, cs, ds, Z, title, marks):
    cmap = plt.get_cmap("viridis").copy()
    cmap = cmap.with_extremes(bad="0.85")  # failed designs (psi NaN: the length collapsed below r_min)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = a.pcolormesh(cs, ds, np.ma.masked_invalid(np.log10(Z.T)), shading="auto", cmap=cmap)
    if np.isnan(Z).any():
        title += f" (grey: {int(np.isnan(Z).sum())} failed)"
    fig.colorbar(m, ax=a, label=r"$\log_{10}\psi$ (rad$^2$ s)")
    a.set_yscale("log")
    a.set_xlabel("c (N/m)")
    a.set_ylabel("d (N s/m)")
    a.set_title(title, fontsize=10)
    i = np.unravel_index(np.nanargmin(Z), Z.shape)
    a.plot(cs[i[0]], ds[i[1]], "o", mfc="none", mec="w", ms=9, mew=1.5, label="grid minimum")
    for (c, d), label in marks:
        a.plot(c, d, "x", color="tab:red", ms=10, mew=2, label=label)
    a.legend(fontsize=7, loc="upper right")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=41, help="grid points per axis (>= 3)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent)
    ap.add_argument("--t-end", type=float, default=100.0, help="horizon of psi (s); the paper's is 100")
    args = ap.parse_args(argv)
    if args.n < 3:
        ap.error(f"--n={args.n}: need at least 3 grid points per axis")
    torch.set_num_threads(1)
    solver = tsopt.Solver(rtol=1e-9, atol=1e-11)
    criterion = tsopt.SquaredStateIntegral("theta")
    n = args.n
    ks = np.linspace(-4, 4, 4 * n + 1)
    k_fine = np.linspace(-1.6, 0.0, 4 * n + 1)
    cs = np.linspace(10, 40, n)
    ds = np.geomspace(0.1, 10, n)
    d_line = np.linspace(0.1, 0.3, 8 * n + 1)
    C, D = np.meshgrid(cs, ds, indexing="ij")
    lines = [f"# Landscape of psi = int_0^{args.t_end:g} theta^2 dt (rad^2 s)", "",
             f"Grids: k on {len(ks)} points in [-4, 4] and {len(k_fine)} in [-1.6, 0]; (c, d) on {n} x {n} points "
             f"(c in [10, 40], d log-spaced in [0.1, 10]); d on {len(d_line)} points in [0.1, 0.3] at c = 40, k = 4. "
             f"scipy DOP853 rtol 1e-9. Command: `python experiments/pendulum/landscape.py`"
             + ("" if n == 41 else f" --n {n}") + ("" if args.t_end == 100.0 else f" --t-end {args.t_end:g}") + ".", ""]
    data = {}
    fig, ax = plt.subplots(2, 3, figsize=(16, 9))
    fig2, ax2 = plt.subplots(len(MODELS) - 1, 2, figsize=(11, 4.2 * (len(MODELS) - 1)), squeeze=False)
    for row, (reading, branch) in enumerate(MODELS):
        system = tsopt.ElasticPendulum(W_ini_reading=reading, r0_branch=branch, t_end=args.t_end)
        tag = f"{reading}_{branch}"
        r0 = system.initial_state(system.prepare(system.values()))[0, 1].item()
        t0 = time.perf_counter()
        scans = {"k": psi_grid(system, criterion, 20.0, 1.0, ks, solver),
                 "cd_k1": psi_grid(system, criterion, C, D, 1.0, solver)}
        if row == 0:
            scans["k_fine"] = psi_grid(system, criterion, 20.0, 1.0, k_fine, solver)
            scans["cd_k4"] = psi_grid(system, criterion, C, D, 4.0, solver)
            scans["cd_km4"] = psi_grid(system, criterion, C, D, -4.0, solver)
            scans["d_c40_k4"] = psi_grid(system, criterion, 40.0, d_line, 4.0, solver)
        paper = {c: psi_grid(system, criterion, *(np.array([TABLE4[c][v]]) for v in "cdk"), solver)[0][0] for c in TABLE4}
        wall = time.perf_counter() - t0
        for key, (psi, fail) in scans.items():
            data[f"{tag}_{key}"] = psi
            data[f"{tag}_{key}_failed"] = fail
        nfail = int(sum(f.sum() for _, f in scans.values()))
        ndes = int(sum(p.size for p, _ in scans.values())) + len(TABLE4)
        default = " (the default model)" if row == 0 else ""
        lines += [f"## W_ini_reading = {reading}, r0_branch = {branch}{default}", "",
                  f"r(0) = {r0:.4f} m at c = 20. {ndes} designs in {wall:.1f} s, {nfail} failed.", "",
                  "| scan | grid minimum | psi |", "|---|---|---|"]

        def minimum(key, *axes):
            psi = scans[key][0]
            i = np.unravel_index(np.nanargmin(psi), psi.shape)
            return [ax_[j] for ax_, j in zip(axes, i)], psi[i]

        (kmin,), pk = minimum("k", ks)
        lines.append(f"| controller: k, (c, d) = (20, 1) | k = {kmin:.3f} | {pk:.6g} |")
        if row == 0:
            (kf,), pkf = minimum("k_fine", k_fine)
            lines.append(f"| controller, fine: k in [-1.6, 0] | k = {kf:.3f} | {pkf:.6g} |")
        (c1, d1), p1 = minimum("cd_k1", cs, ds)
        lines.append(f"| structural: (c, d), k = 1 | c = {c1:.2f}, d = {d1:.3f} | {p1:.6g} |")
        if row == 0:
            for key, kk in (("cd_k4", 4), ("cd_km4", -4)):
                (cc, dd), pp = minimum(key, cs, ds)
                lines.append(f"| (c, d) at k = {kk} | c = {cc:.2f}, d = {dd:.3f} | {pp:.6g} |")
            (dl,), pdl = minimum("d_c40_k4", d_line)
            lines.append(f"| d at c = 40, k = 4 | d = {dl:.4f} | {pdl:.6g} |")
        lines += ["", "| paper Table 4 design | c, d, k | psi in this model |", "|---|---|---|"]
        lines += [f"| {c} | {TABLE4[c]['c']}, {TABLE4[c]['d']}, {TABLE4[c]['k']} | {paper[c]:.6g} |" for c in TABLE4]
        lines += [""]
        title = f"{reading} / {branch}"
        paper_ctrl = TABLE4["controller"]["k"]
        if row == 0:
            a = ax[0, 0]
            a.semilogy(ks, scans["k"][0], color="k", label=r"$\psi(k)$")
            a.axvline(paper_ctrl, color="tab:red", ls="--", label=f"paper k = {paper_ctrl}")
            a.axvline(1.0, color="0.6", ls=":", label="original k = 1")
            a.set_xlabel(r"k (m/(s rad$^2$))")
            a.set_ylabel(r"$\psi$ (rad$^2$ s)")
            a.set_title(f"{title}: controller scan, c = 20 N/m, d = 1 N s/m", fontsize=10)
            a.legend(fontsize=7)
            a = ax[0, 1]
            a.plot(k_fine, scans["k_fine"][0], color="k")
            a.axvline(paper_ctrl, color="tab:red", ls="--", label=f"paper k = {paper_ctrl}")
            a.axvline(kf, color="tab:blue", ls="-.", label=f"grid minimum k = {kf:.3f}")
            a.axvline(10 * paper_ctrl, color="tab:green", ls=":", label=f"10 x paper k = {10 * paper_ctrl:.2f}")
            a.set_xlabel(r"k (m/(s rad$^2$))")
            a.set_ylabel(r"$\psi$ (rad$^2$ s)")
            a.set_title("controller scan, zoom", fontsize=10)
            a.legend(fontsize=7)
            a = ax[0, 2]
            a.semilogy(d_line, scans["d_c40_k4"][0], color="k")
            a.axvline(TABLE4["global"]["d"], color="tab:red", ls="--", label=f"paper d = {TABLE4['global']['d']}")
            a.axvline(dl, color="tab:blue", ls="-.", label=f"grid minimum d = {dl:.4f}")
            a.set_xlabel("d (N s/m)")
            a.set_ylabel(r"$\psi$ (rad$^2$ s)")
            a.set_title("d scan through the paper's global design, c = 40 N/m, k = 4", fontsize=10)
            a.legend(fontsize=7)
            _cd_panel(fig, ax[1, 0], cs, ds, scans["cd_k1"][0], f"{title}: structural scan, k = 1",
                      [((TABLE4["structural"]["c"], TABLE4["structural"]["d"]), "paper structural")])
            _cd_panel(fig, ax[1, 1], cs, ds, scans["cd_k4"][0], "(c, d) at k = 4",
                      [((TABLE4["global"]["c"], TABLE4["global"]["d"]), "paper global")])
            _cd_panel(fig, ax[1, 2], cs, ds, scans["cd_km4"][0], "(c, d) at k = -4", [])
        else:
            a = ax2[row - 1, 0]
            a.semilogy(ks, scans["k"][0], color="k")
            a.axvline(paper_ctrl, color="tab:red", ls="--", label=f"paper k = {paper_ctrl}")
            a.set_xlabel(r"k (m/(s rad$^2$))")
            a.set_ylabel(r"$\psi$ (rad$^2$ s)")
            a.set_title(f"{title}: controller scan, c = 20 N/m, d = 1 N s/m", fontsize=10)
            a.legend(fontsize=7)
            _cd_panel(fig2, ax2[row - 1, 1], cs, ds, scans["cd_k1"][0], f"{title}: structural scan, k = 1",
                      [((TABLE4["structural"]["c"], TABLE4["structural"]["d"]), "paper structural")])
    fig.suptitle(r"Elastic pendulum, $\psi = \int_0^{100} \theta^2 dt$, default model (W_ini literal, compressed start)")
    fig.tight_layout()
    fig2.suptitle(r"Elastic pendulum, $\psi$ under the other readings of W_ini and branches of eq. (42)")
    fig2.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    for f, name in ((fig, "landscape"), (fig2, "landscape_readings")):
        f.savefig(args.out / f"{name}.png", dpi=150)
        plt.close(f)
    np.savez_compressed(args.out / "landscape.npz", ks=ks, k_fine=k_fine, cs=cs, ds=ds, d_line=d_line, **data)
    (args.out / "landscape.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
