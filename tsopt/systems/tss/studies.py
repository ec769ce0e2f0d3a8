"""Simulation studies of the tethered satellite system (paper section 3.3, Table 1, Figures 3-4).

Each function is an ``analysis.fn`` of :func:`tsopt.study.run`: ``fn(cfg, output_dir)`` builds
the system from ``cfg.system.model``, simulates with ``cfg.solver``, writes figures, the
trajectory data (``trajectory.npz``) and ``results.json`` into ``output_dir`` and returns the
record. ``cfg.analysis`` holds the study's own settings (output step, convergence check, ...).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate

from tsopt.integrate import Solver, simulate
from tsopt.plots import plt
from tsopt.systems.tss.linear import (
    MODE_KEYS,
    TABLE1_MODI,
    TABLE1_PAPER,
    analytic_longitudinal,
    analytic_transversal,
    modes,
)
from tsopt.systems.tss.model import TetheredSatelliteSystem
from tsopt.tracking import write_atomic

log = logging.getLogger("tsopt")


def _write_json(path: Path, record: dict) -> None:
    write_atomic(path, json.dumps(record, indent=2, default=float))


def _get(cfg, key, default):
    a = cfg.analysis
    return a[key] if a is not None and key in a and a[key] is not None else default


def _model(cfg, **overrides) -> TetheredSatelliteSystem:
    """A new model from ``cfg.system.model``, ``overrides`` (e.g. ``t_end``) replacing its keys."""
    return instantiate(cfg.system.model, **overrides)


def _output_times(system: TetheredSatelliteSystem, dt: float) -> np.ndarray:
    """Every ``dt`` seconds from 0 to ``system.t_end``, the last one clipped to ``t_end``."""
    t_eval = np.arange(0.0, system.t_end + 0.5 * dt, dt)
    t_eval[-1] = min(t_eval[-1], system.t_end)
    return t_eval


def _available_bytes() -> int:
    """Memory available to this process (MemAvailable of /proc/meminfo, else physical memory)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_memory(system: TetheredSatelliteSystem, what: str, nbytes: float) -> None:
    """Refuse, with the estimate, work that cannot fit in memory, before allocating any of it
    (issue 10: ``system.n=100000`` failed only when the allocator did)."""
    avail = _available_bytes()
    if nbytes > 0.8 * avail:
        raise ValueError(
            f"system.n={system.n}: the {what} needs about {nbytes / 2**30:.3g} GiB, more than the "
            f"{avail / 2**30:.3g} GiB available; use fewer particles (system.n) or a coarser output "
            "step (analysis.dt)"
        )


def _simulate(system: TetheredSatelliteSystem, solver: Solver, dt: float, criterion=None):
    """Simulate ``system`` to its ``t_end`` with output step ``dt`` (s); returns the trajectory and the wall time."""
    t_eval = _output_times(system, dt)
    # the trajectory, its numpy copies and the derived signals: ~6 arrays of (T, n_state) doubles
    check_memory(system, f"trajectory ({len(t_eval)} output times x {system.n_state} states)",
                 6.0 * 8 * len(t_eval) * system.n_state)
    t0 = time.perf_counter()
    tr = simulate(system, criterion, t_eval=t_eval, solver=solver)
    wall = time.perf_counter() - t0
    return tr, wall


def relative_motion(system: TetheredSatelliteSystem, t: np.ndarray, x: np.ndarray) -> dict[str, np.ndarray]:
    """Motion relative to the station in the reference orbital frame, for one design.

    Args:
        t: ``(T,)`` s. x: ``(T, n_state)``.

    Returns:
        ``r`` ``(T, n+1)`` depth below the station (m, radially towards the Earth) of the
        particles 1..n and the payload, ``u`` ``(T, n+1)`` in-plane transversal (along-track) and
        ``w`` ``(T, n+1)`` out-of-plane transversal displacements (m); the paper's r, u, w.
    """
    N = system.N
    r = x[:, : 3 * N].reshape(len(t), N, 3)
    rel = system.orbital_frame(t, r[:, 1:] - r[:, :1])
    return {"r": -rel[..., 0], "u": rel[..., 1], "w": rel[..., 2]}


def spectral_peak(t: np.ndarray, y: np.ndarray, omega_orbit: float, guess: float, window: float = 0.25) -> float | None:
    """Normalized frequency (eq. 27) of the spectral peak of ``y(t)`` near ``guess`` (normalized).

    Hann window, 16x zero padding, parabolic interpolation of the log-magnitude. ``None`` when the
    record holds fewer than 3 periods of ``guess`` (the Hann main lobe would be wider than the
    search window), the maximum sits on the window's edge, or the peak is not clearly above the
    spectrum around it (10x the median in ``[guess / 4, 4 guess]``): the spectrum does not show
    the mode. The search window ``guess (1 +- window)`` comes from the linearization.
    """
    T = t[-1] - t[0]
    if guess is None or guess * omega_orbit * T / (2 * math.pi) < 3.0:
        return None
    y = y - np.polyval(np.polyfit(t, y, 1), t)
    dt = t[1] - t[0]
    nfft = 16 * len(y)
    spec = np.abs(np.fft.rfft(y * np.hanning(len(y)), nfft))
    om = 2 * math.pi * np.fft.rfftfreq(nfft, dt) / omega_orbit
    sel = np.nonzero((om > guess * (1 - window)) & (om < guess * (1 + window)))[0]
    if len(sel) < 3:
        return None
    peak = sel[np.argmax(spec[sel])]
    ctx = spec[(om > guess / 4) & (om < 4 * guess)]
    if peak in (sel[0], sel[-1]) or spec[peak] < 10 * np.median(ctx):
        return None
    a, b, c = np.log(spec[peak - 1 : peak + 2] + 1e-300)
    shift = 0.5 * (a - c) / (a - 2 * b + c)
    return float(om[peak] + shift * (om[1] - om[0]))


def _convergence(cfg, solver: Solver, dt: float, horizon: float, observable) -> dict:
    """Max change of an observable when both tolerances are halved (a convergence check).

    Runs a new model of the study's config with ``t_end = horizon`` (s); ``observable(system,
    t, x)`` maps a trajectory ``(T,)``, ``(T, n_state)`` to a signal ``(T,)`` (m).
    """
    system = _model(cfg, t_end=horizon)
    half = dataclasses.replace(solver, rtol=solver.rtol / 2, atol=solver.atol / 2)  # budgets kept
    a, _ = _simulate(system, solver, dt)
    b, _ = _simulate(system, half, dt)
    ya = observable(system, a.t.numpy(), a.x[:, 0].numpy())
    yb = observable(system, b.t.numpy(), b.x[:, 0].numpy())
    return {"horizon_s": horizon, "rtol": solver.rtol, "atol": solver.atol, "max_change_m": float(np.abs(ya - yb).max()),
            "observable_range_m": float(ya.max() - ya.min())}


def _record_base(cfg, system, solver, tr, wall) -> dict:
    return {
        "experiment": str(cfg.experiment_name),
        "n": system.n,
        "omega_orbit": None,
        "solver": {"backend": solver.backend, "method": solver.method, "rtol": solver.rtol, "atol": solver.atol},
        "t_end": float(tr.t[-1]),
        "wall_s": wall,
        "nfev": tr.nfev,
        "failed": bool(tr.failed.any()),
        "n_failed": int(tr.failed.sum()),  # failed simulations (tsopt-gather counts them)
        "reasons": [r for r in tr.reasons if r],
        "params": {name: float(v.detach().reshape(-1)[0]) for name, v in system.values().items()},
        "slack": slack_summary(system, tr),
    }


def slack_summary(system, tr) -> dict:
    """Whether the tether went slack (a link shorter than its unstretched length l0) along the
    trajectory: with ``slack=False`` (the paper's bilateral spring) such a link pushes, which a
    real tether cannot, so a record says so (issue 10)."""
    x = tr.x[:, 0]
    if not bool(torch.isfinite(x).all()):
        return {"model": "slack" if system.slack else "bilateral", "evaluated": False}
    with torch.no_grad():
        _, L, _, _ = system.kinematics.links(x, tr.params["a_P"].reshape(-1)[:1])
    strain = (L / system.l0 - 1.0).numpy()  # (T, n+1)
    slack = strain < 0.0
    return {
        "model": "slack (links carry no compression)" if system.slack else "bilateral spring (compressed links push)",
        "evaluated": True,
        "any": bool(slack.any()),
        "min_strain": float(strain.min()),
        "time_fraction": float(slack.any(-1).mean()),  # of the output times with a slack link
        "links_ever_slack": int(slack.any(0).sum()),
    }


def _save_trajectory(out: Path, system, tr, extra: dict, every: int = 1) -> None:
    """``trajectory.npz``: times, full states and the derived signals, every ``every``-th output."""
    kept = slice(None, None, max(int(every), 1))
    np.savez_compressed(out / "trajectory.npz", t=tr.t.numpy()[kept], x=tr.x[kept, 0].numpy(),
                        state_names=np.array(system.state_names), **{key: v[kept] for key, v in extra.items()})


def stationkeeping(cfg, output_dir) -> dict:
    """Figure 3 and Table 1: stationkeeping, eq. (26), from the solved equilibrium."""
    out = Path(output_dir)
    system = _model(cfg)
    solver: Solver = instantiate(cfg.solver)
    dt = float(_get(cfg, "dt", 2.0))
    # the dense Jacobian by vectorized autograd (batched intermediates) and its complex
    # eigenvectors: ~100 doubles per Jacobian entry, an upper estimate (not measured)
    check_memory(system, f"linearization ({system.n_state} x {system.n_state} Jacobian and its eigenvectors)",
                 100.0 * 8 * system.n_state ** 2)
    lin = modes(system)
    omega_orbit = lin["omega_orbit"]
    tr, wall = _simulate(system, solver, dt)
    t, x = tr.t.numpy(), tr.x[:, 0].numpy()
    rel = relative_motion(system, t, x)
    r_P, u, w = rel["r"][:, -1], rel["u"], rel["w"]  # payload depth, in-plane and out-of-plane displacements
    # transversal string motion: lateral displacement minus the straight line through the
    # payload (which carries the libration)
    s_frac = rel["r"] / rel["r"][:, -1:]
    mid = system.n // 2 - 1
    u_str = u[:, mid] - s_frac[:, mid] * u[:, -1]
    w_str = w[:, mid] - s_frac[:, mid] * w[:, -1]
    f = lin["frequencies"]
    out_of_plane = np.abs(w).max() > 1e-6
    fft = {
        "libration_in_plane": spectral_peak(t, u[:, -1], omega_orbit, f["libration_in_plane"]),
        "libration_out_of_plane": spectral_peak(t, w[:, -1], omega_orbit, f["libration_out_of_plane"]) if out_of_plane else None,
        "longitudinal_1": spectral_peak(t, r_P, omega_orbit, f["longitudinal_1"]),
        "transversal_in_plane_1": spectral_peak(t, u_str, omega_orbit, f["transversal_in_plane_1"]),
        "transversal_out_of_plane_1": spectral_peak(t, w_str, omega_orbit, f["transversal_out_of_plane_1"]) if out_of_plane else None,
    }
    # the strongest in-plane string response (the paper's "1st transversal" 57.7 sits there)
    u_fft = spectral_peak(t, u_str, omega_orbit, f["longitudinal_1"], window=0.3)
    record = _record_base(cfg, system, solver, tr, wall)
    record.update({
        "omega_orbit": omega_orbit,
        "omega_kepler_R0": system.W,
        "frequencies": {key: f[key] for key in MODE_KEYS},
        "frequencies_fft": fft,
        "transversal_response_near_longitudinal_fft": u_fft,
        "analytic": {
            "libration_in_plane": math.sqrt(3.0), "libration_out_of_plane": 2.0,
            "longitudinal_1": analytic_longitudinal(float(system.EA.value.detach()), system.rho_T, system.L_T, system.M_P,
                                                    omega_orbit),
            "transversal_in_plane_1_wkb": analytic_transversal(system.rho_T, system.L_T, system.M_P, omega_orbit),
        },
        "paper_table1": TABLE1_PAPER,
        "modi_table1": TABLE1_MODI,
        "equilibrium_residual_max": lin["residual_max"],
        "modes_low": [e for e in lin["all"] if e["normalized"] < 80],
        "payload_depth_m": {"min": float(r_P.min()), "max": float(r_P.max())},
    })
    conv_h = float(_get(cfg, "convergence_horizon", 0.0))
    if conv_h > 0:
        record["convergence"] = _convergence(cfg, solver, dt, conv_h, _payload_depth)
    _save_trajectory(out, system, tr, {"r": rel["r"], "u": u, "w": w}, int(_get(cfg, "save_every", 1)))
    if cfg.figures:
        fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        ax[0].plot(t, r_P / 1e3, color="black", lw=0.8)
        ax[0].set_ylabel(r"$r_P$ (km)")
        for i in sorted({system.n // 4, system.n // 2, 3 * system.n // 4}):
            ax[1].plot(t, u[:, i - 1], lw=0.7, label=f"particle {i}")
        ax[1].plot(t, u[:, -1], lw=0.9, color="black", label="payload P")
        ax[1].set_ylabel(r"$u_i$ (m)")
        ax[1].set_xlabel("t (s)")
        ax[1].legend(fontsize=8)
        ax[0].set_title(f"Stationkeeping, L_T = {system.L_T / 1e3:g} km, n = {system.n} (cf. paper Figure 3)")
        for a in ax:
            a.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "fig3_stationkeeping.png", dpi=120)
        plt.close(fig)
    _write_json(out / "results.json", record)
    log.info("stationkeeping: results written to %s", out)
    return record


def _payload_depth(system, t, x):
    """Depth of the payload below the station (m), the convergence observable of stationkeeping."""
    return relative_motion(system, t, x)["r"][:, -1]


def _payload_u(system, t, x):
    """In-plane displacement of the payload (m), the convergence observable of the swings."""
    return relative_motion(system, t, x)["u"][:, -1]


def _swing_figure(out: Path, system, t, rel, att, title: str, name: str) -> None:
    picks = [i for i in (7, 14) if i <= system.n]
    fig, ax = plt.subplots(5, 1, figsize=(8, 11), sharex=True)
    ax[0].plot(t, rel["r"][:, -1] / 1e3, color="black", lw=0.8)
    ax[0].set_ylabel("r (km)")
    for i in picks:
        ax[1].plot(t, rel["u"][:, i - 1] / 1e3, lw=0.8, label=f"u_{i}")
        ax[2].plot(t, rel["w"][:, i - 1] / 1e3, lw=0.8, label=f"w_{i}")
    ax[1].plot(t, rel["u"][:, -1] / 1e3, lw=0.8, color="black", label="u_P")
    ax[2].plot(t, rel["w"][:, -1] / 1e3, lw=0.8, color="black", label="w_P")
    ax[1].set_ylabel("u (km)")
    ax[2].set_ylabel("w (km)")
    ax[3].plot(t, np.degrees(att["beta"]), lw=0.8, label=r"$\beta_P$")
    ax[3].plot(t, np.degrees(att["gamma"]), lw=0.8, label=r"$\gamma_P$")
    ax[3].set_ylabel("angle (deg)")
    ax[4].plot(t, np.degrees(att["tilt"]), lw=0.8, color="black")
    ax[4].axhline(90, color="0.6", lw=0.6, ls="--")
    ax[4].set_ylabel("tilt of P (deg)")
    ax[4].set_xlabel("t (s)")
    for a in ax[1:4]:
        a.legend(fontsize=8, loc="upper right")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].set_title(title)
    fig.tight_layout()
    fig.savefig(out / name, dpi=120)
    plt.close(fig)


def swing(cfg, output_dir) -> dict:
    """Figure 4: three-dimensional swing, eq. (28); r, u, w of particles 7, 14 and P, beta_P, gamma_P."""
    out = Path(output_dir)
    system = _model(cfg)
    solver: Solver = instantiate(cfg.solver)
    dt = float(_get(cfg, "dt", 1.0))
    tr, wall = _simulate(system, solver, dt)
    t, x = tr.t.numpy(), tr.x[:, 0].numpy()
    rel = relative_motion(system, t, x)
    att = {name: v[:, 0] for name, v in system.payload_attitude(t, tr.x.numpy()).items()}
    gamma_turns = float((np.unwrap(att["gamma"]) - att["gamma"][0]).__abs__().max() / (2 * math.pi))
    record = _record_base(cfg, system, solver, tr, wall)
    record.update({
        "omega_orbit": system.W,
        "payload_tilt_max_deg": float(np.degrees(att["tilt"].max())),
        "payload_overturned": bool(att["tilt"].max() > math.pi / 2),
        "first_overturn_s": float(t[np.argmax(att["tilt"] > math.pi / 2)]) if att["tilt"].max() > math.pi / 2 else None,
        "payload_gamma_turns_max": gamma_turns,
        "u_P_range_m": [float(rel["u"][:, -1].min()), float(rel["u"][:, -1].max())],
        "w_P_range_m": [float(rel["w"][:, -1].min()), float(rel["w"][:, -1].max())],
        "r_P_range_m": [float(rel["r"][:, -1].min()), float(rel["r"][:, -1].max())],
    })
    conv_h = float(_get(cfg, "convergence_horizon", 0.0))
    if conv_h > 0:
        record["convergence"] = _convergence(cfg, solver, dt, conv_h, _payload_u)
    _save_trajectory(out, system, tr, {"r": rel["r"], "u": rel["u"], "w": rel["w"], **{f"att_{name}": v for name, v in att.items()}},
                     int(_get(cfg, "save_every", 1)))
    if cfg.figures:
        _swing_figure(out, system, t, rel, att, f"Three-dimensional swing, L_T = {system.L_T / 1e3:g} km, n = {system.n} "
                      "(cf. paper Figure 4)", "fig4_swing.png")
    _write_json(out / "results.json", record)
    log.info("swing: results written to %s", out)
    return record


def deorbit(cfg, output_dir) -> dict:
    """Deorbit back-swing (sections 3.1, 3.4) until the cut-off, with the energy criterion (30)."""
    out = Path(output_dir)
    system = _model(cfg)
    criterion = instantiate(cfg.system.criterion)
    solver: Solver = instantiate(cfg.solver)
    dt = float(_get(cfg, "dt", 1.0))
    tr, wall = _simulate(system, solver, dt, criterion)
    t, x = tr.t.numpy(), tr.x[:, 0].numpy()
    rel = relative_motion(system, t, x)
    att = {name: v[:, 0] for name, v in system.payload_attitude(t, tr.x.numpy()).items()}
    record = _record_base(cfg, system, solver, tr, wall)
    record.update({
        "omega_orbit": system.W,
        "psi": float(tr.psi[0]),
        "psi_integrand_final": float(tr.integrals[-1, 0, 0]),
        "u_P_range_m": [float(rel["u"][:, -1].min()), float(rel["u"][:, -1].max())],
        "r_P_range_m": [float(rel["r"][:, -1].min()), float(rel["r"][:, -1].max())],
        "payload_tilt_max_deg": float(np.degrees(att["tilt"].max())),
    })
    conv_h = float(_get(cfg, "convergence_horizon", 0.0))
    if conv_h > 0:
        record["convergence"] = _convergence(cfg, solver, dt, conv_h, _payload_u)
    _save_trajectory(out, system, tr, {"r": rel["r"], "u": rel["u"], "w": rel["w"], "psi_integral": tr.integrals[:, 0, 0].numpy()})
    if cfg.figures:
        _swing_figure(out, system, t, rel, att, f"Deorbit back-swing until cut-off, n = {system.n}", "fig_deorbit.png")
    _write_json(out / "results.json", record)
    log.info("deorbit: results written to %s", out)
    return record


def table1(ns=(10, 20, 50), **model) -> list[dict]:
    """Table 1 by linearization for several particle counts (stationkeeping parameters)."""
    rows = []
    for n in ns:
        m = modes(TetheredSatelliteSystem(n=n, **model))
        rows.append({"n": n, "omega_orbit": m["omega_orbit"], **m["frequencies"]})
    return rows


__all__ = ["deorbit", "relative_motion", "spectral_peak", "stationkeeping", "swing", "table1"]
