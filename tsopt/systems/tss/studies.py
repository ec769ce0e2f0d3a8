"""Simulation studies of the tethered satellite system (paper section 3.3, Table 1, Figures 3-4).

Each function is an ``analysis.fn`` of :func:`tsopt.studies.run.run`: ``fn(cfg, output_dir)`` builds
the system from ``cfg.system.model``, simulates with ``cfg.solver``, writes figures (PNG and
PDF, :func:`tsopt.studies.plots.save`), the trajectory data (``trajectory.npz``), ``results.md`` (the
tables, with units) and, last, ``results.json`` into ``output_dir`` and returns the record.
``cfg.analysis`` holds the study's own settings (output step, convergence check, ...). Each phase
is logged on the ``tsopt`` logger (``progress=true``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate

from tsopt.integrate import Solver, simulate
from tsopt.params import design_parameters
from tsopt.studies.plots import plt, save
from tsopt.studies.tracking.records import write_atomic
from tsopt.systems.tss.linear import (
    MODE_KEYS,
    TABLE1_MODI,
    TABLE1_PAPER,
    analytic_longitudinal,
    analytic_transversal,
    modes,
)
from tsopt.systems.tss.model import TetheredSatelliteSystem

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
    (``system.n=100000`` would otherwise fail only when the allocator does)."""
    avail = _available_bytes()
    if nbytes > 0.8 * avail:
        raise ValueError(
            f"system.n={system.n}: the {what} needs about {nbytes / 2**30:.3g} GiB, more than the "
            f"{avail / 2**30:.3g} GiB available; use fewer particles (system.n) or a coarser output "
            "step (analysis.dt)"
        )


#: the scenario each study simulates, as a heading names it
SCENARIOS = {
    "stationkeeping": "stationkeeping (paper section 3.3.1, eq. 26)",
    "swing": "three-dimensional swing (paper section 3.3.2, eq. 28)",
    "deorbit": "deorbit back-swing until the cut-off (paper sections 3.1, 3.4)",
}
_SYMBOLS_TEX = {"EA": "EA", "D": "D", "a_P": "a_P", "k1": "k_1", "k2": "k_2", "k3": "k_3", "k4": "k_4", "k5": "k_5"}
_LAWS = {"longitudinal": "(23)", "lateral": "(24)", "nonlinear": "(25)", "sum": "(23)+(24)+(25)"}
#: legends beside the axes, never over the curves
_LEGEND = dict(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8, frameon=False)


def _num(v: float | None, digits: int = 4) -> str:
    """``v`` to ``digits`` significant digits, exponents as ``2.8e5`` (``-`` for None)."""
    if v is None:
        return "-"
    s = f"{v:.{digits}g}"
    if "e" in s:
        mant, exp = s.split("e")
        s = f"{mant}e{int(exp)}"
    return s


def _design(system: TetheredSatelliteSystem, tex: bool = False, sep: str = "; ") -> str:
    """The tether and payload, then the design parameters and the control law of ``system``,
    with units, joined by ``sep`` (a newline in a figure title)."""
    sym = (lambda s: f"${s}$") if tex else (lambda s: s)
    rho = r"\rho_T" if tex else "rho_T"
    tether = [f"{sym('L_T')} = {_num(system.L_T / 1e3)} km", f"{sym(rho)} = {_num(system.rho_T * 1e3)} kg/km",
              f"{sym('M_P')} = {_num(system.M_P)} kg"]
    params = []
    for name, prm in design_parameters(system).items():
        label = _SYMBOLS_TEX.get(name, name) if tex else name
        params.append(f"{sym(label)} = {_num(float(prm.detach().reshape(-1)[0]))} {prm.unit}".rstrip())
    law = "no winch control" if system.control == "none" else f"{system.control} winch law {_LAWS.get(system.control, '')}"
    links = "slack links (no compression)" if system.slack else "bilateral spring"
    return ", ".join(tether) + sep + ", ".join(params) + f"; {law}; {links}"


def _start(system: TetheredSatelliteSystem) -> str:
    """The initial offsets from the solved equilibrium, in words with units."""
    parts = []
    if system.in_plane:
        parts.append(f"{math.degrees(system.in_plane):g} deg in-plane")
    if system.out_of_plane:
        parts.append(f"{math.degrees(system.out_of_plane):g} deg out-of-plane")
    rotation = f"straight tether rotated {' and '.join(parts)} about the station attachment" if parts else "solved equilibrium"
    return rotation + (f", payload moved {system.longitudinal:g} m along the tether" if system.longitudinal else "")


def _simulate(system: TetheredSatelliteSystem, solver: Solver, dt: float, criterion=None, *, study: str = "tss",
              what: str = "main simulation"):
    """Simulate ``system`` to its ``t_end`` with output step ``dt`` (s); returns the trajectory and the wall time."""
    t_eval = _output_times(system, dt)
    # the trajectory, its numpy copies and the derived signals: ~6 arrays of (T, n_state) doubles
    check_memory(system, f"trajectory ({len(t_eval)} output times x {system.n_state} states)",
                 6.0 * 8 * len(t_eval) * system.n_state)
    log.info("%s: %s over 0..%g s, output every %g s (%d times), %s %s rtol %g atol %g ...", study, what,
             system.t_end, dt, len(t_eval), solver.backend, solver.method, solver.rtol, solver.atol)
    t0 = time.perf_counter()
    tr = simulate(system, criterion, t_eval=t_eval, solver=solver)
    wall = time.perf_counter() - t0
    failed = "; FAILED: " + "; ".join(r for r in tr.reasons if r) if bool(tr.failed.any()) else ""
    log.info("%s: %s done in %.1f s (%d right-hand-side evaluations)%s", study, what, wall, tr.nfev, failed)
    return tr, wall


def _build(cfg, study: str, **overrides) -> TetheredSatelliteSystem:
    system = _model(cfg, **overrides)
    log.info("%s: model built: n = %d particles, %d states, %s (a new model variant's first solve traces "
             "and compiles its kernel, ~30 s, cached on disk)", study, system.n, system.n_state, _design(system))
    return system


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


def _convergence(cfg, solver: Solver, dt: float, horizon: float, observable, study: str = "tss",
                 criterion=None) -> dict:
    """Max change of an observable when both tolerances are halved (a convergence check).

    Runs a new model of the study's config with ``t_end = horizon`` (s); ``observable(system,
    t, x)`` maps a trajectory ``(T,)``, ``(T, n_state)`` to a signal ``(T,)`` (m). ``criterion``:
    the main run's, so that the check solves the same equations (and reuses its compiled kernel).
    """
    log.info("%s: convergence check: re-running 0..%g s with the tolerances and with them halved ...", study, horizon)
    system = _model(cfg, t_end=horizon)
    half = dataclasses.replace(solver, rtol=solver.rtol / 2, atol=solver.atol / 2)  # budgets kept
    a, _ = _simulate(system, solver, dt, criterion, study=study, what="convergence run")
    b, _ = _simulate(system, half, dt, criterion, study=study, what="convergence run, halved tolerances")
    ya = observable(system, a.t.numpy(), a.x[:, 0].numpy())
    yb = observable(system, b.t.numpy(), b.x[:, 0].numpy())
    out = {"horizon_s": horizon, "rtol": solver.rtol, "atol": solver.atol, "max_change_m": float(np.abs(ya - yb).max()),
           "observable_range_m": float(ya.max() - ya.min())}
    log.info("%s: convergence check: max change %.3g m of a %.3g m range", study, out["max_change_m"], out["observable_range_m"])
    return out


def _record_base(cfg, system, solver, tr, wall) -> dict:
    return {
        "experiment": str(cfg.experiment_name),
        "n": system.n,
        "omega_orbit": None,
        "solver": {"backend": solver.backend, "method": solver.method, "rtol": solver.rtol, "atol": solver.atol},
        "path": tr.path.to_dict(),  # what the main simulation ran
        "t_end": float(tr.t[-1]),
        "wall_s": wall,
        "nfev": tr.nfev,
        "failed": bool(tr.failed.any()),
        "n_failed": int(tr.failed.sum()),  # failed simulations (tsopt-gather counts them)
        "reasons": [r for r in tr.reasons if r],
        "params": {name: float(v.detach().reshape(-1)[0]) for name, v in design_parameters(system).items()},
        "slack": slack_summary(system, tr),
    }


def slack_summary(system, tr) -> dict:
    """Whether the tether went slack (a link shorter than its unstretched length l0) along the
    trajectory: with ``slack=False`` (the paper's bilateral spring) such a link pushes, which a
    real tether cannot, so a record says so."""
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


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table, one line per row."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def _heading(study: str, record: dict, system: TetheredSatelliteSystem, dt: float) -> list[str]:
    """The heading of a study's ``results.md``: system, scenario, n, design, start, horizon."""
    return [
        f"# Tethered satellite system: {SCENARIOS[study]}, n = {system.n}",
        "",
        f"Experiment `{record['experiment']}`. Design: {_design(system)}.",
        "",
        f"Start: {_start(system)}. Horizon 0..{record['t_end']:g} s ({record['t_end'] * system.W / (2 * math.pi):.2f} "
        f"orbits), output every {dt:g} s.",
        "",
    ]


def _run_rows(record: dict, observable: str) -> list[list[str]]:
    """Rows (quantity, value, unit) of what every study reports: convergence, slack, failures, cost."""
    rows = []
    conv = record.get("convergence")
    if conv is not None:
        rows.append([f"convergence: max change of {observable} with rtol, atol halved, over 0..{conv['horizon_s']:g} s",
                     f"{_num(conv['max_change_m'], 3)} (of a {_num(conv['observable_range_m'], 3)} m range)", "m"])
    else:
        rows.append(["convergence check", "not run (analysis.convergence_horizon = 0)", "-"])
    sl = record["slack"]
    if not sl["evaluated"]:
        slack = "not evaluated (non-finite trajectory)"
    elif sl["any"]:
        slack = (f"yes: {100 * sl['time_fraction']:.1f} % of the output times, {sl['links_ever_slack']} link(s), "
                 f"min strain {_num(sl['min_strain'], 3)}")
    else:
        slack = f"no (min strain {_num(sl['min_strain'], 3)})"
    rows.append([f"tether slack (a link shorter than its rest length; {sl['model']})", slack, "-"])
    rows.append(["simulation failed", ("yes: " + "; ".join(record["reasons"])) if record["failed"] else "no", "-"])
    rows.append(["wall time: main simulation / whole study", f"{record['wall_s']:.2f} / {record['wall_total_s']:.1f}", "s"])
    rows.append(["right-hand-side evaluations (main simulation)", str(record["nfev"]), "-"])
    s = record["solver"]
    rows.append(["solver", f"{s['backend']} {s['method']}, rtol {s['rtol']:g}, atol {s['atol']:g}", "-"])
    return rows


def _range(v: list[float], scale: float = 1.0) -> str:
    """``lo .. hi`` (in units of ``scale``) with the decimals that resolve the span to ~3 digits."""
    lo, hi = v[0] / scale, v[1] / scale
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo <= 0:
        return f"{_num(lo)} .. {_num(hi)}"
    decimals = min(max(0, 2 - math.floor(math.log10(hi - lo))), 9)
    return f"{lo:.{decimals}f} .. {hi:.{decimals}f}"


def _stationkeeping_markdown(record: dict, system: TetheredSatelliteSystem, dt: float) -> str:
    n, w = record["n"], record["omega_orbit"]
    lin, fft, ana = record["frequencies"], record["frequencies_fft"], record["analytic"]
    ana = {**ana, "transversal_in_plane_1": ana.get("transversal_in_plane_1_wkb")}
    paper, modi = record["paper_table1"], record["modi_table1"]
    rows = []
    for key in MODE_KEYS:
        f = lin[key]
        diff = f"{100 * (f / paper[key] - 1):+.1f} %" if f is not None and key in paper else "-"
        rows.append([key, _num(modi.get(key)), _num(paper.get(key)), _num(ana.get(key)), _num(f), _num(fft[key]), diff,
                     _num(None if f is None else f * w), _num(None if f is None else 2 * math.pi / (f * w))])
    resp = record["transversal_response_near_longitudinal_fft"]
    rows.append(["in-plane string response near longitudinal_1 (FFT) (b)", "-", _num(paper["transversal_in_plane_1"]), "-",
                 "-", _num(resp), "-" if resp is None else f"FFT {100 * (resp / paper['transversal_in_plane_1'] - 1):+.1f} %",
                 _num(None if resp is None else resp * w), _num(None if resp is None else 2 * math.pi / (resp * w))])
    depth = record["payload_depth_m"]
    summary = [
        ["depth r_P of the payload below the station (radial, towards the Earth)",
         _range([depth["min"], depth["max"]], 1e3), "km"],
        ["in-plane transversal u_P of the payload (along-track)", _range(record["u_P_range_m"]), "m"],
        ["out-of-plane transversal w_P of the payload (orbit normal)", _range(record["w_P_range_m"]), "m"],
        ["orbit rate of the equilibrium Omega (orbital period)", f"{_num(w, 5)} ({2 * math.pi / w:.0f} s)", "rad/s"],
        ["residual of the solved equilibrium (largest right-hand-side component, rotating frame)",
         _num(record["equilibrium_residual_max"], 3), "m/s, m/s^2"],
    ] + _run_rows(record, "r_P")
    lines = _heading("stationkeeping", record, system, dt) + [
        "## Table 1: eigenfrequencies normalized by the orbit rate (eq. 27)",
        "",
        f"Columns Modi et al. .. FFT: omega / Omega (dimensionless), Omega = {_num(w, 5)} rad/s the orbit rate of the "
        "solved equilibrium. `lin.`: linearization about the equilibrium; `FFT`: spectral peak of this run within "
        "+-25 % of the linear value (`-`: the spectrum does not show the mode, e.g. no out-of-plane motion); "
        "`lin. vs paper`: relative difference to the paper's value; omega (rad/s) and the period (s) from `lin.` "
        "(last row: from `FFT`). Modi et al. and the paper list no out-of-plane values.",
        "",
        *_table(["mode", "Modi et al.", "paper", "analytic (a)", f"lin. n={n}", f"FFT n={n}", "lin. vs paper",
                 "omega (rad/s)", "period (s)"], rows),
        "",
        "(a) libration sqrt(3) and 2 (short dumbbell), longitudinal: massive rod with tip mass, transversal: WKB "
        "string under the gravity-gradient tension.",
        "(b) the paper's \"1st transversal\" 57.7: the lowest string mode of this model lies at ~6 Omega (row "
        "transversal_in_plane_1); the string's spectrum peaks near the longitudinal mode instead, energy transferred "
        "from the longitudinal vibration (experiments/tss/README.md, Table 1).",
        "",
        "## Run",
        "",
        *_table(["quantity", "value", "unit"], summary),
        "",
    ]
    return "\n".join(lines)


def _swing_markdown(study: str, record: dict, system: TetheredSatelliteSystem, dt: float) -> str:
    overturn = record["first_overturn_s"]
    rows = [
        ["depth r_P of the payload below the station (radial, towards the Earth)", _range(record["r_P_range_m"], 1e3), "km"],
        ["in-plane transversal u_P of the payload (along-track)", _range(record["u_P_range_m"], 1e3), "km"],
        ["out-of-plane transversal w_P of the payload (orbit normal)", _range(record["w_P_range_m"], 1e3), "km"],
        ["largest tilt of the payload (its attachment axis from the local vertical)", f"{record['payload_tilt_max_deg']:.1f}", "deg"],
        ["payload upside down (tilt > 90 deg)", f"yes, first at {overturn:.1f} s" if overturn is not None
         else "no" if math.isfinite(record["payload_tilt_max_deg"]) else "unknown (non-finite trajectory)", "-"],
        ["turns of the payload: largest rotation of gamma_P from its start", f"{record['payload_gamma_turns_max']:.2f}", "turns"],
    ]
    if "psi" in record:
        rows.append(["psi, energy criterion (30)", _num(record["psi"], 6), "J s"])
    lines = _heading(study, record, system, dt) + [
        "## Summary",
        "",
        *_table(["quantity", "value", "unit"], rows + _run_rows(record, "u_P")),
        "",
    ]
    return "\n".join(lines)


def _finish(study: str, out: Path, record: dict, markdown: Callable[[dict], str], t_start: float) -> dict:
    """``results.md`` (``markdown(record)``), then ``results.json`` (last: its presence means the run completed)."""
    log.info("%s: writing results.md and results.json ...", study)
    record["wall_total_s"] = time.perf_counter() - t_start
    write_atomic(out / "results.md", markdown(record))
    _write_json(out / "results.json", record)
    log.info("%s: results written to %s (whole study %.1f s)", study, out, record["wall_total_s"])
    return record


def _panel(ax, text: str) -> None:
    """A panel's caption above it, left-aligned: what is plotted and in which direction."""
    ax.set_title(text, loc="left", fontsize=9)


def _wrapped(t: np.ndarray, deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``t``, ``deg`` with a break where the angle wraps through +-180 deg: the curve runs to the
    edge it leaves by, a NaN, and on from the opposite edge (no line across the panel)."""
    jumps = np.nonzero(np.abs(np.diff(deg)) > 180.0)[0]
    if not len(jumps):
        return t, deg
    edge = np.where(deg[jumps] > 0, 180.0, -180.0)  # the edge the curve leaves by
    after = deg[jumps + 1] + 2 * edge  # the next sample, unwrapped
    frac = (edge - deg[jumps]) / (after - deg[jumps])
    tc = t[jumps] + frac * (t[jumps + 1] - t[jumps])
    ins = np.repeat(jumps + 1, 3)
    return (np.insert(t, ins, np.stack([tc, tc, tc], -1).ravel()),
            np.insert(deg, ins, np.stack([edge, np.full_like(edge, np.nan), -edge], -1).ravel()))


def _stationkeeping_figure(path: Path, system: TetheredSatelliteSystem, t: np.ndarray, rel: dict, title: str) -> None:
    """Figure 3: the payload's depth ``r_P`` and the in-plane displacements ``u`` of three particles and P."""
    fig, ax = plt.subplots(2, 1, figsize=(10, 6.6), sharex=True, layout="constrained")
    ax[0].plot(t, rel["r"][:, -1] / 1e3, color="black", lw=0.8)
    ax[0].set_ylabel(r"$r_P$ (km)")
    _panel(ax[0], r"depth $r_P$ of the payload below the station (radial, towards the Earth)")
    for i in sorted({max(system.n // 4, 1), max(system.n // 2, 1), max(3 * system.n // 4, 1)}):
        ax[1].plot(t, rel["u"][:, i - 1], lw=0.7, label=f"$u_{{{i}}}$")
    ax[1].plot(t, rel["u"][:, -1], lw=0.9, color="black", label="$u_P$")
    ax[1].set_ylabel(r"$u$ (m)")
    _panel(ax[1], r"in-plane transversal displacement $u$ (along-track) of particles $i$ and the payload $P$")
    ax[1].set_xlabel(r"$t$ (s)")
    ax[1].legend(**_LEGEND)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    save(fig, path)


def _swing_figure(path: Path, system: TetheredSatelliteSystem, t: np.ndarray, rel: dict, att: dict, title: str,
                  zoom_s: float) -> None:
    """Figure 4 (and the deorbit figure): ``r_P``; ``u``, ``w`` of particles 7, 14 and P; ``beta_P``,
    ``gamma_P``; the tilt of P; a ``zoom_s`` (s) window (0: none) on the attitude, from just before
    the first overturn, else around the largest tilt: at full width a ~10 s rocking is a band."""
    planar = float(np.abs(rel["w"]).max()) < 1e-3  # m: an in-plane start stays in the plane
    picks = [i for i in (7, 14) if i <= system.n]
    n_main = 4 if planar else 5
    zoom = zoom_s > 0 and t[-1] - t[0] > 2 * zoom_s  # only where it shows more than the full panel
    fig = plt.figure(figsize=(10, 2.1 * (n_main + zoom) + 1.0), layout="constrained")
    gs = fig.add_gridspec(n_main + zoom, 1)
    ax = [fig.add_subplot(gs[0])]
    ax += [fig.add_subplot(gs[k], sharex=ax[0]) for k in range(1, n_main)]
    for a in ax[:-1]:
        a.tick_params(labelbottom=False)
    panels = iter(ax)
    a = next(panels)
    a.plot(t, rel["r"][:, -1] / 1e3, color="black", lw=0.8)
    a.set_ylabel(r"$r_P$ (km)")
    _panel(a, r"depth $r_P$ of the payload below the station (radial, towards the Earth)")
    directions = {"u": "in-plane transversal displacement $u$ (along-track)",
                  "w": "out-of-plane transversal displacement $w$ (along the orbit normal)"}
    for key in ("u",) if planar else ("u", "w"):
        a = next(panels)
        for i in picks:
            a.plot(t, rel[key][:, i - 1] / 1e3, lw=0.8, label=f"${key}_{{{i}}}$")
        a.plot(t, rel[key][:, -1] / 1e3, lw=0.8, color="black", label=f"${key}_P$")
        a.set_ylabel(f"${key}$ (km)")
        which = f"particles {', '.join(map(str, picks))} and the payload $P$" if picks else "the payload $P$"
        _panel(a, f"{directions[key]} of {which}")
        a.legend(**_LEGEND)
    beta, gamma, tilt = (np.degrees(att[k]) for k in ("beta", "gamma", "tilt"))
    a_ang = next(panels)
    a_ang.plot(*_wrapped(t, beta), lw=0.6, color="tab:blue", label=r"$\beta_P$")
    a_ang.plot(*_wrapped(t, gamma), lw=0.6, color="tab:orange", label=r"$\gamma_P$")
    a_ang.set_ylabel("angle (deg)")
    _panel(a_ang, r"attitude of $P$ in the orbital frame: Cardan angles $\beta_P$ (about its body y axis), "
                  r"$\gamma_P$ (body z axis)")
    a_ang.legend(**_LEGEND)
    a_tilt = next(panels)
    a_tilt.plot(t, tilt, lw=0.6, color="black", label="tilt of $P$")
    a_tilt.axhline(90.0, color="tab:red", lw=0.8, ls="--", label="90 deg: payload\nupside down beyond")
    a_tilt.set_ylim(0.0, 180.0)
    a_tilt.set_yticks([0, 45, 90, 135, 180])
    a_tilt.set_ylabel("tilt (deg)")
    _panel(a_tilt, r"tilt of $P$: angle between its attachment axis and the local vertical")
    a_tilt.set_xlabel(r"$t$ (s)")
    if zoom:
        over = tilt > 90.0
        if over.any():  # the first overturn, from a little before it
            where, lo = "from just before the first overturn", t[np.argmax(over)] - zoom_s / 4
        else:
            where, lo = f"around the largest tilt ({tilt.max():.0f} deg)", t[np.argmax(tilt)] - zoom_s / 2
        lo = float(np.clip(lo, t[0], t[-1] - zoom_s))
        hi = lo + zoom_s
        for a in (a_ang, a_tilt):
            a.axvspan(lo, hi, color="tab:green", alpha=0.12, lw=0, label="zoom below" if a is a_tilt else None)
        az = fig.add_subplot(gs[n_main])
        sel = (t >= lo) & (t <= hi)
        # the tilt broad and light beneath: in a planar run it is |gamma_P| and would hide it
        az.plot(t[sel], tilt[sel], lw=2.2, color="0.75", label="tilt of $P$")
        az.plot(*_wrapped(t[sel], beta[sel]), lw=0.8, color="tab:blue", label=r"$\beta_P$")
        az.plot(*_wrapped(t[sel], gamma[sel]), lw=0.8, color="tab:orange", label=r"$\gamma_P$")
        az.axhline(90.0, color="tab:red", lw=0.8, ls="--", label="90 deg")
        az.set_xlim(lo, hi)
        az.set_ylabel("angle (deg)")
        az.set_xlabel(r"$t$ (s)")
        _panel(az, f"zoom on {lo:.0f}..{hi:.0f} s, {where}: output step {t[1] - t[0]:.3g} s")
        az.legend(**_LEGEND)
        az.grid(alpha=0.3)
    a_tilt.legend(**_LEGEND)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title + ("\nplanar motion: $w = 0$ throughout (no out-of-plane panel)" if planar else ""), fontsize=10)
    save(fig, path)


def _figure_title(study: str, system: TetheredSatelliteSystem, paper_figure: str = "") -> str:
    """System, scenario and n; the tether and payload; the design; the start (four lines)."""
    cf = f" (cf. paper {paper_figure})" if paper_figure else ""
    design = _design(system, tex=True, sep="\n")
    return f"Tethered satellite system: {SCENARIOS[study]}, $n$ = {system.n}{cf}\n{design}\nstart: {_start(system)}"


def stationkeeping(cfg, output_dir) -> dict:
    """Figure 3 and Table 1: stationkeeping, eq. (26), from the solved equilibrium."""
    study, t_start = "stationkeeping", time.perf_counter()
    out = Path(output_dir)
    system = _build(cfg, study)
    solver: Solver = instantiate(cfg.solver)
    dt = float(_get(cfg, "dt", 2.0))
    # the dense Jacobian by vectorized autograd (batched intermediates) and its complex
    # eigenvectors: ~100 doubles per Jacobian entry, an upper estimate (not measured)
    check_memory(system, f"linearization ({system.n_state} x {system.n_state} Jacobian and its eigenvectors)",
                 100.0 * 8 * system.n_state ** 2)
    log.info("%s: linearization about the solved equilibrium (%d x %d Jacobian and its eigenvalues) ...", study,
             system.n_state, system.n_state)
    lin = modes(system)
    omega_orbit = lin["omega_orbit"]
    tr, wall = _simulate(system, solver, dt, study=study)
    t, x = tr.t.numpy(), tr.x[:, 0].numpy()
    rel = relative_motion(system, t, x)
    r_P, u, w = rel["r"][:, -1], rel["u"], rel["w"]  # payload depth, in-plane and out-of-plane displacements
    log.info("%s: spectral analysis of r_P, u_P, w_P and the string's transversal motion ...", study)
    # transversal string motion: lateral displacement minus the straight line through the
    # payload (which carries the libration)
    s_frac = rel["r"] / rel["r"][:, -1:]
    mid = max(system.n // 2 - 1, 0)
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
        "u_P_range_m": [float(u[:, -1].min()), float(u[:, -1].max())],
        "w_P_range_m": [float(w[:, -1].min()), float(w[:, -1].max())],
        "output_dt_s": dt,
    })
    conv_h = float(_get(cfg, "convergence_horizon", 0.0))
    if conv_h > 0:
        record["convergence"] = _convergence(cfg, solver, dt, conv_h, _payload_depth, study)
    _save_trajectory(out, system, tr, {"r": rel["r"], "u": u, "w": w}, int(_get(cfg, "save_every", 1)))
    if cfg.figures:
        log.info("%s: drawing figures into %s ...", study, out)
        _stationkeeping_figure(out / "fig3_stationkeeping.png", system, t, rel,
                               _figure_title(study, system, "Figure 3"))
    return _finish(study, out, record, lambda rec: _stationkeeping_markdown(rec, system, dt), t_start)


def _payload_depth(system, t, x):
    """Depth of the payload below the station (m), the convergence observable of stationkeeping."""
    return relative_motion(system, t, x)["r"][:, -1]


def _payload_u(system, t, x):
    """In-plane displacement of the payload (m), the convergence observable of the swings."""
    return relative_motion(system, t, x)["u"][:, -1]


def _attitude_summary(t: np.ndarray, rel: dict, att: dict) -> dict:
    """Ranges of r, u, w of the payload (m), its largest tilt, first overturn and turns of gamma_P."""
    over = att["tilt"] > math.pi / 2
    return {
        "payload_tilt_max_deg": float(np.degrees(att["tilt"].max())),
        "payload_overturned": bool(over.any()),
        "first_overturn_s": float(t[np.argmax(over)]) if over.any() else None,
        "payload_gamma_turns_max": float(np.abs(np.unwrap(att["gamma"]) - att["gamma"][0]).max() / (2 * math.pi)),
        "u_P_range_m": [float(rel["u"][:, -1].min()), float(rel["u"][:, -1].max())],
        "w_P_range_m": [float(rel["w"][:, -1].min()), float(rel["w"][:, -1].max())],
        "r_P_range_m": [float(rel["r"][:, -1].min()), float(rel["r"][:, -1].max())],
    }


def swing(cfg, output_dir) -> dict:
    """Figure 4: three-dimensional swing, eq. (28); r, u, w of particles 7, 14 and P, beta_P, gamma_P."""
    study, t_start = "swing", time.perf_counter()
    out = Path(output_dir)
    system = _build(cfg, study)
    solver: Solver = instantiate(cfg.solver)
    dt = float(_get(cfg, "dt", 0.2))
    tr, wall = _simulate(system, solver, dt, study=study)
    t, x = tr.t.numpy(), tr.x[:, 0].numpy()
    rel = relative_motion(system, t, x)
    att = {name: v[:, 0] for name, v in system.payload_attitude(t, tr.x.numpy()).items()}
    record = _record_base(cfg, system, solver, tr, wall)
    record.update({"omega_orbit": system.W, **_attitude_summary(t, rel, att), "output_dt_s": dt})
    conv_h = float(_get(cfg, "convergence_horizon", 0.0))
    if conv_h > 0:
        record["convergence"] = _convergence(cfg, solver, dt, conv_h, _payload_u, study)
    _save_trajectory(out, system, tr, {"r": rel["r"], "u": rel["u"], "w": rel["w"], **{f"att_{name}": v for name, v in att.items()}},
                     int(_get(cfg, "save_every", 1)))
    if cfg.figures:
        log.info("%s: drawing figures into %s ...", study, out)
        _swing_figure(out / "fig4_swing.png", system, t, rel, att, _figure_title(study, system, "Figure 4"),
                      float(_get(cfg, "zoom_s", 120.0)))
    return _finish(study, out, record, lambda rec: _swing_markdown(study, rec, system, dt), t_start)


def deorbit(cfg, output_dir) -> dict:
    """Deorbit back-swing (sections 3.1, 3.4) until the cut-off, with the energy criterion (30)."""
    study, t_start = "deorbit", time.perf_counter()
    out = Path(output_dir)
    system = _build(cfg, study)
    criterion = instantiate(cfg.system.criterion)
    solver: Solver = instantiate(cfg.solver)
    dt = float(_get(cfg, "dt", 0.1))
    tr, wall = _simulate(system, solver, dt, criterion, study=study)
    t, x = tr.t.numpy(), tr.x[:, 0].numpy()
    rel = relative_motion(system, t, x)
    att = {name: v[:, 0] for name, v in system.payload_attitude(t, tr.x.numpy()).items()}
    record = _record_base(cfg, system, solver, tr, wall)
    record.update({
        "omega_orbit": system.W,
        "psi": float(tr.psi[0]),
        "psi_integrand_final": float(tr.integrals[-1, 0, 0]),
        **_attitude_summary(t, rel, att),
        "output_dt_s": dt,
    })
    conv_h = float(_get(cfg, "convergence_horizon", 0.0))
    if conv_h > 0:
        record["convergence"] = _convergence(cfg, solver, dt, conv_h, _payload_u, study, criterion)
    _save_trajectory(out, system, tr, {"r": rel["r"], "u": rel["u"], "w": rel["w"], "psi_integral": tr.integrals[:, 0, 0].numpy()},
                     int(_get(cfg, "save_every", 1)))
    if cfg.figures:
        log.info("%s: drawing figures into %s ...", study, out)
        _swing_figure(out / "fig_deorbit.png", system, t, rel, att, _figure_title(study, system),
                      float(_get(cfg, "zoom_s", 120.0)))
    return _finish(study, out, record, lambda rec: _swing_markdown(study, rec, system, dt), t_start)


def table1(ns=(10, 20, 50), **model) -> list[dict]:
    """Table 1 by linearization for several particle counts (stationkeeping parameters)."""
    rows = []
    for n in ns:
        m = modes(TetheredSatelliteSystem(n=n, **model))
        rows.append({"n": n, "omega_orbit": m["omega_orbit"], **m["frequencies"]})
    return rows


__all__ = ["deorbit", "relative_motion", "spectral_peak", "stationkeeping", "swing", "table1"]
