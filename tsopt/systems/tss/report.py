"""The report of the tether's longitudinal optimization (section 3.4.1): Table 2 and Figure 5.

:class:`TSSLongitudinalReport` is the generic :class:`~tsopt.studies.report.StudyReport` with Table 2's
optimized gains as the reference design, Table 2 itself (initial, optimized by each optimizer,
the paper's optimum, limits) in the paper's normalized units and in physical units, and the
paper's Figure 5:

- the payload's depth ``r`` under the station around the cut-off, against a low-frequency
  reference without structural vibrations. The reference is the uncontrolled design's ``r(t)``
  through a zero-phase low-pass (4th-order Butterworth, ``scipy.signal.filtfilt``) whose cutoff
  is a quarter of the first longitudinal frequency ``sqrt(EA / (L_T M_P))`` (a spring of the
  tether's stiffness with the payload on it): it keeps the libration swing (~1.8 orbit rates,
  period ~50 min) and removes the longitudinal vibration (period ~1 min);
- the energy in the tether stiffness, ``sum c (L_i - l0)^2 / 2`` over the links, over time, for no
  control, the initial gains and the optimized gains.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from scipy.signal import butter, filtfilt

from tsopt.dynamics.tether import elastic_energy
from tsopt.integrate import Solver, simulate
from tsopt.params import design_parameters
from tsopt.studies.plots import line_color, plot_convergence, plt, save
from tsopt.studies.report import StudyReport, rank, tight
from tsopt.systems.tss.criteria import TSSAttitudeCriterion, TSSEnergyCriterion
from tsopt.systems.tss.parameters import GAIN_UNITS

#: Table 2 of the paper: k1 / c_1 and k2 / d_1, initial and optimized, with the limits.
TABLE2 = {"k1": {"initial": 0.0, "optimized": -0.275, "limits": (-0.5, 10.0)},
          "k2": {"initial": 10.0, "optimized": 101.08, "limits": (0.0, 1000.0)}}


def low_frequency_reference(system, t: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``r(t)`` without its longitudinal vibration: the zero-phase low-pass of the module docstring."""
    omega_long = math.sqrt(float(system.EA.nominal) / (system.L_T * system.M_P))  # rad/s
    dt = float(t[1] - t[0])
    wn = (omega_long / 4.0) / math.pi * dt  # cutoff over the Nyquist frequency pi / dt
    b, a = butter(4, wn)
    # odd extension over the whole record: it keeps value and slope at both ends (the default
    # 15-sample pad bends the reference by ~400 m over the last 100 s of the steady climb)
    return filtfilt(b, a, r, padlen=len(r) - 1)


class TSSLongitudinalReport(StudyReport):
    """Table 2 and Figure 5 (see the module docstring). Needs ``normalized_gains`` (Table 2's units).

    Args:
        dt: output step of the Figure 5 simulations (s).
        window: the time span before the cut-off that the depth panel shows (s).
    """

    reference_label = "Paper, Table 2"
    psi_format = ".9g"  # psi ~1.47e7 J s varies by ~1e-3 relative over the gains

    def __init__(self, dt: float = 1.0, window: float = 300.0) -> None:
        self.dt, self.window = float(dt), float(window)

    def reference_designs(self, system) -> dict[str, dict[str, float]]:
        nominal = {k: p.nominal.item() for k, p in design_parameters(system).items()}
        return {"controller": {**nominal, **{k: v["optimized"] for k, v in TABLE2.items() if k in nominal}}}

    def markdown(self, experiment, system, criterion, runs, reference=None, combined=None) -> str:
        text = super().markdown(experiment, system, criterion, runs, reference, combined)
        if not system.normalized_gains:
            return text
        params = design_parameters(system)
        best = {r["optimizer"]: r for r in runs if r["concept"] == "controller"}
        opts = list(best)
        heads = ["parameter", "initially (paper)", "initially (here)"] + [f"optimized, {o}" for o in opts]
        heads += ["optimized (paper)", "limits (paper)", "limits (here)"]
        lines = ["", "## Table 2 beside the paper's", "",
                 f"Gains in Table 2's units (c_1 = EA / l0 = {float(system.EA.nominal) / system.l0:.4g} N/m, "
                 f"d_1 = D / l0 = {float(system.D.nominal) / system.l0:.4g} N s/m; l0 = L_T / (n + 1) = "
                 f"{system.l0:.1f} m), physical values in brackets; `winch_reference = {system.winch_reference}`.", "",
                 "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        for k, paper in TABLE2.items():
            if k not in params:
                continue
            p = params[k]

            def both(v: float, k=k) -> str:
                phys = system.physical_values({k: v})[f"{k} ({GAIN_UNITS[k]})"]
                return f"{v:.4g} [{phys:.4g} {GAIN_UNITS[k]}]"

            cells = [f"{k}/{'c_1' if k == 'k1' else 'd_1'}", f"{paper['initial']:g}", both(p.nominal.item())]
            cells += [both(best[o]["params"][k]) for o in opts]
            cells += [f"{paper['optimized']:g}", f"{paper['limits'][0]:g}; {paper['limits'][1]:g}",
                      f"{p.lower.item():g}; {p.upper.item():g}"]
            lines.append("| " + " | ".join(cells) + " |")
        b = min(runs, key=rank) if runs else None
        psi0, psi1 = (tight(b, "psi_initial"), tight(b, "psi")) if b else (None, None)
        if psi0 is not None and psi1 is not None:
            lines += ["", f"psi falls from {psi0:.8g} to {psi1:.8g} J s ({100 * (psi1 / psi0 - 1):+.3g} %, best: "
                      f"{b['optimizer']}). Most of psi is the large-scale swing, which the winch hardly changes "
                      "(experiments/tss/README.md)."]
        return text + "\n".join(lines) + "\n"

    def figure5_designs(self, system, runs: Sequence[Mapping]) -> dict[str, dict[str, float]]:
        """The designs of Figure 5: no control, the initial gains, every run's optimum."""
        nominal = {k: p.nominal.item() for k, p in design_parameters(system).items()}
        designs = {"no control": {**nominal, **{k: 0.0 for k in ("k1", "k2") if k in nominal}}, "initial gains": nominal}
        for r in runs:
            designs[f"optimized: {r['concept']}/{r['optimizer']}"] = r["params"]
        return designs

    def figures(self, out: Path, system, t, x, labels, runs) -> None:
        plot_convergence(runs, out / "convergence.png")
        designs = self.figure5_designs(system, runs)
        names = list(designs)
        batch = {k: torch.tensor([d[k] for d in designs.values()], dtype=torch.float64) for k in design_parameters(system)}
        t5 = np.arange(0.0, float(system.t_end) + 0.5 * self.dt, self.dt)
        # with the study's criterion, so that the compiled kernel of the optimization serves
        tr = simulate(system, TSSEnergyCriterion(), batch, t_eval=t5, solver=Solver(rtol=1e-8, atol=1e-6))
        X = tr.x.cpu().numpy()  # (T, B, n)
        N = system.N
        r_abs = X[..., : 3 * N].reshape(len(t5), len(names), N, 3)
        depth = -system.orbital_frame(t5, r_abs[:, :, -1] - r_abs[:, :, 0])[..., 0]  # (T, B) m
        prep = system.prepare(system.values(batch))
        energy = np.stack([
            elastic_energy(system.links(t5[i], torch.from_numpy(X[i]), prep)[1], prep["c"], system.l0).numpy()
            for i in range(len(t5))
        ])  # (T, B) J
        ref = low_frequency_reference(system, t5, depth[:, 0])
        np.savez_compressed(out / "figure5.npz", t=t5, depth=depth, energy=energy, reference=ref, labels=np.array(names))
        colors = {"no control": "0.55", "initial gains": "tab:green"}
        fig, ax = plt.subplots(3, 1, figsize=(8.5, 9.5))
        sel = t5 >= float(system.t_end) - self.window
        for j, name in enumerate(names):
            col = colors.get(name, line_color(name))
            ls = "--" if j >= 3 else "-"
            ax[0].plot(t5[sel], depth[sel, j] / 1e3, color=col, lw=1.0, ls=ls, label=name)
            ax[1].plot(t5[sel], depth[sel, j] - ref[sel], color=col, lw=1.0, ls=ls, label=name)
            ax[2].plot(t5, energy[:, j], color=col, lw=0.9, ls=ls, label=name)
        ax[0].plot(t5[sel], ref[sel] / 1e3, color="black", lw=1.4, ls=":", label="low-frequency reference")
        ax[0].set_ylabel(r"depth $r_P$ (km)")
        ax[1].set_ylabel(r"$r_P - r_\mathrm{ref}$ (m)")
        ax[2].set_ylabel(r"energy in the tether stiffness (J)")
        ax[0].set_xlabel("t (s)")
        ax[1].set_xlabel("t (s)")
        ax[2].set_xlabel("t (s)")
        ax[0].set_title(f"Tethered satellite, deorbit back-swing (n = {system.n}): depth before the cut-off "
                        f"(cf. paper Figure 5)", fontsize=9)
        ax[1].set_title("depth minus the low-frequency reference (uncontrolled r_P, zero-phase low-pass "
                        r"at $\omega_\mathrm{long}/4$)", fontsize=9)
        ax[2].set_title(r"elastic energy $\sum c\,(l_i - l_0)^2/2$ over the whole run", fontsize=9)
        for a in ax:
            a.grid(alpha=0.3)
        ax[2].legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=3, frameon=False)
        fig.tight_layout()
        save(fig, out / "fig5_longitudinal.png")


def tilt_from_tether(system, t: np.ndarray, X: np.ndarray, a_P) -> np.ndarray:
    """The payload's tilt from the tether line (rad), ``(T, B)``: the angle whose ``1 - cos`` the
    attitude criterion integrates (:class:`~tsopt.systems.tss.criteria.TSSAttitudeCriterion`)."""
    T, B = X.shape[:2]
    xs = torch.from_numpy(X.reshape(T * B, -1))
    a = torch.as_tensor(a_P, dtype=torch.float64).reshape(-1)
    a = a.repeat(T) if a.numel() == B else a.expand(T * B)
    cos_a = system.kinematics.payload_tether_cos(xs, a).clamp(-1.0, 1.0)
    return torch.arccos(cos_a).numpy().reshape(T, B)


class TSSLateralReport(StudyReport):
    """The lateral-control study: the payload's tilt (from the tether and from the local
    vertical) and its lateral motion, uncontrolled against every optimized design.

    Args:
        dt: output step of the figure's simulations (s); fine enough for the payload's rocking.
    """

    reference_label = "Reference designs"
    psi_format = ".8g"

    def __init__(self, dt: float = 0.5) -> None:
        self.dt = float(dt)
        self._cache: tuple | None = None

    def _simulate(self, system, runs):
        """No control, every run's optimum, then the best optimum with only some of its gains;
        simulated once for the figures and the table of one study (members are solved alone, so
        a design's result does not depend on the others in the batch)."""
        key = (id(system), tuple(tuple(sorted(r["params"].items())) for r in runs))
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        nominal = {k: p.nominal.item() for k, p in design_parameters(system).items()}
        gains = [k for k in ("k1", "k2", "k3", "k4", "k5") if k in nominal]
        designs = {"no control": {**nominal, **{k: 0.0 for k in gains}}}
        designs.update({f"optimized: {r['concept']}/{r['optimizer']}": r["params"] for r in runs})
        if runs:  # which law does the work: the best design with only some of its gains
            best = min(runs, key=lambda r: tight(r, "psi"))
            for label, keep in (("longitudinal law (29) only: k1, k2", ("k1", "k2")),
                                ("lateral laws (24), (25) only: k3, k4, k5", ("k3", "k4", "k5"))):
                if any(k in gains for k in keep):
                    designs[f"best ({best['optimizer']}), {label}"] = {
                        **best["params"], **{k: 0.0 for k in gains if k not in keep}}
        batch = {k: torch.tensor([d[k] for d in designs.values()], dtype=torch.float64) for k in design_parameters(system)}
        t = np.arange(0.0, float(system.t_end) + 0.5 * self.dt, self.dt)
        tr = simulate(system, TSSAttitudeCriterion(), batch, t_eval=t, solver=Solver(rtol=1e-8, atol=1e-6))
        X = tr.x.cpu().numpy()
        tilt_t = tilt_from_tether(system, t, X, batch["a_P"])
        att = system.payload_attitude(t, X)
        N = system.N
        r = X[..., : 3 * N].reshape(len(t), X.shape[1], N, 3)
        rel = system.orbital_frame(t, r[:, :, -1] - r[:, :, 0])
        result = list(designs), t, tilt_t, att["tilt"], rel, [float(v) for v in tr.psi]
        self._cache = (key, result)
        return result

    def summary(self, system, runs) -> list[dict]:
        """One row per design: no control, every optimum, and the best optimum with only its
        longitudinal or only its lateral gains (which law stops the tumbling)."""
        names, t, tilt_t, tilt_v, rel, psi = self._simulate(system, runs)
        out = []
        for j, name in enumerate(names):
            upside = np.nonzero(tilt_v[:, j] > math.pi / 2)[0]
            out.append({"design": name, "psi": psi[j], "tilt_from_tether_max_deg": float(np.degrees(tilt_t[:, j].max())),
                        "tilt_from_vertical_max_deg": float(np.degrees(tilt_v[:, j].max())),
                        "upside_down_first_s": float(t[upside[0]]) if len(upside) else None,
                        "u_P_range_km": [float(rel[:, j, 1].min() / 1e3), float(rel[:, j, 1].max() / 1e3)],
                        "w_P_range_km": [float(rel[:, j, 2].min() / 1e3), float(rel[:, j, 2].max() / 1e3)]})
        return out

    def markdown(self, experiment, system, criterion, runs, reference=None, combined=None) -> str:
        text = super().markdown(experiment, system, criterion, runs, reference, combined)
        rows = self.summary(system, runs)
        lines = ["", "## Does winch control stop the tumbling?", "",
                 f"Simulated at a {self.dt:g} s output step (rtol 1e-8); tilt from the tether: the payload's attachment axis "
                 "against the last link; tilt from the vertical: against the local vertical (> 90 deg: upside down).", "",
                 "| design | psi (s) | max tilt from the tether (deg) | max tilt from the vertical (deg) | first upside down (s) | "
                 "u_P range (km) | w_P range (km) |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            first = "never" if r["upside_down_first_s"] is None else f"{r['upside_down_first_s']:.1f}"
            lines.append(f"| {r['design']} | {r['psi']:.6g} | {r['tilt_from_tether_max_deg']:.1f} | "
                         f"{r['tilt_from_vertical_max_deg']:.1f} | {first} | {r['u_P_range_km'][0]:.2f} .. {r['u_P_range_km'][1]:.2f} | "
                         f"{r['w_P_range_km'][0]:.2f} .. {r['w_P_range_km'][1]:.2f} |")
        return text + "\n".join(lines) + "\n"

    def figures(self, out: Path, system, t, x, labels, runs) -> None:
        plot_convergence(runs, out / "convergence.png")
        names, t, tilt_t, tilt_v, rel, psi = self._simulate(system, runs)
        k = 1 + len(runs)  # the figure shows no control and the optima, not the ablation designs
        names, tilt_t, tilt_v, rel, psi = names[:k], tilt_t[:, :k], tilt_v[:, :k], rel[:, :k], psi[:k]
        np.savez_compressed(out / "lateral.npz", t=t, tilt_from_tether=tilt_t, tilt_from_vertical=tilt_v, rel=rel,
                            labels=np.array(names))
        fig, ax = plt.subplots(4, 1, figsize=(8.5, 11), sharex=True)
        for j, name in enumerate(names):
            col = "0.5" if j == 0 else line_color(name)
            ls = "--" if j >= 2 else "-"
            lab = f"{name} (psi {psi[j]:.4g} s)"
            ax[0].plot(t, np.degrees(tilt_t[:, j]), color=col, lw=0.8, ls=ls, label=lab)
            ax[1].plot(t, np.degrees(tilt_v[:, j]), color=col, lw=0.8, ls=ls, label=lab)
            ax[2].plot(t, rel[:, j, 1] / 1e3, color=col, lw=1.0, ls=ls, label=lab)
            ax[3].plot(t, rel[:, j, 2] / 1e3, color=col, lw=1.0, ls=ls, label=lab)
        ax[1].axhline(90.0, color="0.3", lw=0.6, ls=":")
        ax[1].text(t[-1], 90.0, "90 deg: upside down beyond ", ha="right", va="bottom", fontsize=7, color="0.3")
        ax[0].set_ylabel(r"tilt of $P$ from the tether (deg)")
        ax[1].set_ylabel(r"tilt of $P$ from the vertical (deg)")
        ax[2].set_ylabel(r"$u_P$ in-plane, along-track (km)")
        ax[3].set_ylabel(r"$w_P$ out-of-plane (km)")
        ax[3].set_xlabel("t (s)")
        ax[0].set_title(f"Tethered satellite, 3-D swing (n = {system.n}, {system.t_end:g} s): payload attitude and\n"
                        "lateral motion, uncontrolled and with the optimized winch gains", fontsize=9)
        for a in ax:
            a.grid(alpha=0.3)
        ax[3].legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=2, frameon=False)
        fig.tight_layout()
        save(fig, out / "fig_lateral.png")
