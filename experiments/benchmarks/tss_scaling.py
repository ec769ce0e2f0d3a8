"""The tether's cost per simulated second against n, and what sets the steps (issue 11, section 1's last target).

The cost of one solve is (steps) x (evaluations per step) x (cost per evaluation). The cost per
evaluation grows ~linearly in n (``tss_engine.py``, section 4). This script measures the other
factor, the steps, and what sets them, for n = 10, 20, 50, 100 on the model of the Table 2 study
(``tss_engine.MODEL``: deorbit back-swing, law (29), criterion (30); the experiments' rtol 1e-8,
atol 1e-6):

1. the yardstick: DOP853 at rtol 1e-12 (atol 1e-10), and its own spread, the largest payload-depth
   difference from a solve at rtol 1e-13; every solve below is compared with it on the payload
   depth over the horizon. Beside it how far the same solve's payload depth moves when the
   initial stretch is ``--perturb`` longer (1 nm, 1 um): a move proportional to the kick is the
   model's sensitivity, one that does not grow with it the tight solve's own noise floor, below
   which no error is measured here;
2. the spectrum of the model linearized about stationkeeping (:mod:`tsopt.systems.tss.linear`):
   the fastest decay rate ``max |Re lambda|`` (the damped top mode of the chain, which holds an
   explicit method's step at its stability limit) and the highest frequency of the lightly
   damped modes (damping ratio < 0.1; among them the undamped transverse string modes, n per
   plane, which an accurate method of any kind must follow where they are excited);
3. one solve with the compiled DOP853: evaluations, the mean step ``12 T / nfev`` (DOP853 takes
   12 evaluations per step) and that step times ``max |Re lambda|``, which stays at DOP853's
   stability boundary on the negative real axis (6.39, from scipy's tableau) where the step is held by
   that mode;
4. one solve with each of scipy's A-stable implicit methods (Radau, BDF) on the compiled
   right-hand side and its sparse Jacobian (``solver.method=Radau|BDF``,
   :mod:`tsopt.integrate.backends.numba.implicit`): no stability limit, so their step count is the one the
   accuracy asks for; steps, evaluations, Jacobians, LU factorizations;
5. the implicit methods of ``--accurate-methods`` (Radau) at the ``--accurate`` tolerances (rtol
   1e-10, atol 1e-8), tight enough for the tests' 1e-5 m on the payload depth where the
   yardstick itself is that sharp;
6. optionally (``--atols``), the implicit methods again at looser atol: how much of the step
   count the tolerance on small motions buys, and (summary) the steps each would take
   for one payload-depth error (``--match-depth``) at every n, interpolated log-log between the
   two tolerances, since equal tolerances give different errors at different n.

Writes ``--out``/tss_scaling.json and tss_scaling.png (steps and cost per simulated second
against n, with the n^1 line that a linear cost would follow).

Usage:
    PYTHONPATH=. python experiments/benchmarks/tss_scaling.py [--ns 10 20 50 100] [--t-end 800]
        [--methods Radau BDF] [--atols 1e-4] [--accurate 1e-10 1e-8] [--accurate-methods Radau]
        [--sharp RTOL ...] [--out experiments/benchmarks/tss_scaling]
    PYTHONPATH=. python experiments/benchmarks/tss_scaling.py --ns 50 --methods --accurate-methods --perturb \
        --sharp 1e-11 1e-12 --out experiments/benchmarks/tss_scaling/sharp_n50   # is the n = 50 floor DOP853's?
    PYTHONPATH=. python experiments/benchmarks/tss_scaling.py --replot experiments/benchmarks/tss_scaling/tss_scaling.json
        (the figure alone, from a written record)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.integrate
import scipy.sparse
from scipy.sparse.csgraph import reverse_cuthill_mckee

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tss_engine import ATOL, MODEL, RTOL, depth, load  # noqa: E402 - the sibling benchmark's model and helpers

from tsopt.integrate import Solver, simulate  # noqa: E402
from tsopt.integrate.backends import traced  # noqa: E402
from tsopt.integrate.backends.numba.implicit import model as implicit_model  # noqa: E402
from tsopt.studies.tracking.records import provenance  # noqa: E402
from tsopt.systems.tss import TetheredSatelliteSystem  # noqa: E402
from tsopt.systems.tss.criteria import TSSEnergyCriterion  # noqa: E402
from tsopt.systems.tss.linear import linearize, modes  # noqa: E402

#: damping ratio below which a mode counts as lightly damped
LIGHT = 0.1
#: the yardstick's solver (the step budget raised: a tight solve at n = 100 takes ~0.7 million steps)
TIGHT = Solver("numba", "DOP853", 1e-12, 1e-10, max_steps=10_000_000)
#: where DOP853's stability region meets the negative real axis: |R(z)| = 1 at z = -6.39 (scipy's tableau)
DOP853_BOUNDARY = 6.39


def spectrum(system) -> dict:
    """The linearized model's fastest decay rate and its lightly damped modes (``LIGHT``)."""
    J = linearize(system)[0]
    lam = np.linalg.eigvals(J)
    light = [e for e in modes(system)["all"] if e["damping"] < LIGHT * np.hypot(e["damping"], e["omega"])]
    kinds: dict[str, list[float]] = {}
    for e in light:
        kinds.setdefault(e["kind"], []).append(e["omega"])
    return {"max_decay_rate": float(-lam.real.min()), "max_light_omega": max(e["omega"] for e in light),
            "n_light": len(light), "light_by_kind": {k: {"count": len(v), "max_omega": max(v)} for k, v in kinds.items()}}


def jacobian_structure(system, criterion) -> dict:
    """The pattern of d f / d x that the implicit path found for ``system`` (after a solve,
    :mod:`tsopt.integrate.backends.numba.implicit`), its column colors, and its bandwidths (below, above
    the diagonal) after a reverse Cuthill-McKee ordering: what a banded LU would cost per step."""
    criterion.bind(system)
    values = system.values()
    model = implicit_model(traced(system, criterion, values, system.prepare(values)))
    n_state = system.n_state
    # the state block: the pattern holds no criterion rows or columns
    A = scipy.sparse.csr_matrix((np.ones(len(model.rows)), (model.rows, model.cols)), shape=(n_state, n_state))
    perm = reverse_cuthill_mckee(scipy.sparse.csr_matrix(A + A.T), symmetric_mode=True)
    r, c = A[perm][:, perm].nonzero()
    return {"n_state": n_state, "nnz": int(A.nnz), "colors": int(model.color.max()) + 1,
            "rcm_band_below": int((r - c).max()), "rcm_band_above": int((c - r).max())}


def timed_solve(s, c, grid, sol: Solver):
    """``(wall seconds, trajectory)`` of one solve on ``grid`` (the kernel built before timing);
    the trajectory's ``stats`` hold the steps, evaluations, Jacobians and factorizations."""
    simulate(s, c, t_eval=[0.0, 1.0], solver=sol)
    t0 = time.perf_counter()
    tr = simulate(s, c, t_eval=grid, solver=sol)
    return time.perf_counter() - t0, tr


def one_n(n: int, a) -> dict:
    s = TetheredSatelliteSystem(n=n, t_end=a.t_end, **MODEL)
    c = TSSEnergyCriterion()
    grid = np.linspace(0.0, a.t_end, 401)
    row = {"n": n, "spectrum": spectrum(s)}
    sp = row["spectrum"]
    # the yardstick: DOP853 at rtol 1e-12, and its own spread against rtol 1e-13
    refs = [timed_solve(s, c, grid, sol)[1] for sol in (TIGHT, dataclasses.replace(TIGHT, rtol=1e-13, atol=1e-11))]
    if any(bool(r.failed.any()) for r in refs):
        raise RuntimeError(f"n = {n}: the tight reference solve failed")
    d_ref = depth(s, refs[0].x[:, 0].numpy())

    def off(system, tr) -> float:
        """The largest payload-depth difference of ``tr`` from the yardstick over the horizon."""
        return float(np.abs(depth(system, tr.x[:, 0].numpy()) - d_ref).max())

    row["reference_spread_m"] = off(s, refs[1])
    # the same tight solve from initial stretches --perturb longer: a response proportional to the
    # kick is the model's sensitivity; one that does not grow with it is the solve's own noise floor
    row["perturbed_start_change_m"] = {}
    for dl in a.perturb:
        moved = TetheredSatelliteSystem(n=n, t_end=a.t_end, **{**MODEL, "longitudinal_m": MODEL["longitudinal_m"] + dl})
        row["perturbed_start_change_m"][f"{dl:g}"] = off(moved, timed_solve(moved, c, grid, TIGHT)[1])
    # optional: Radau at tight tolerances (--sharp), against the yardstick and against each other:
    # whether a floor in the yardstick's spread is DOP853's alone
    sharp = {}
    for rt in a.sharp:
        tr = timed_solve(s, c, grid, Solver("numba", "Radau", rt, 100 * rt, max_steps=10_000_000))[1]
        sharp[f"{rt:g}"] = depth(s, tr.x[:, 0].numpy())
    if sharp:
        keys = list(sharp)
        row["sharp_radau"] = {"vs_tight_m": {k: float(np.abs(v - d_ref).max()) for k, v in sharp.items()},
                              "between_m": {f"{k1} vs {k2}": float(np.abs(sharp[k1] - sharp[k2]).max())
                                            for i, k1 in enumerate(keys) for k2 in keys[i + 1:]}}
    kinds = ", ".join(f"{k} {v['count']}" for k, v in sp["light_by_kind"].items())
    print(f"\n n = {n} ({load()}): max |Re lambda| {sp['max_decay_rate']:.3g} 1/s, {sp['n_light']} lightly damped modes "
          f"up to {sp['max_light_omega']:.3g} rad/s ({kinds})\n   payload depth over the horizon: rtol 1e-13 vs 1e-12 "
          f"{row['reference_spread_m']:.1e} m; a longer initial stretch moves it: "
          + ", ".join(f"{k} m -> {v:.1e} m" for k, v in row["perturbed_start_change_m"].items()))
    if sharp:
        print("   Radau at rtol " + ", ".join(sharp) + " (atol 100 rtol): payload depth vs the yardstick "
              + ", ".join(f"{v:.1e}" for v in row["sharp_radau"]["vs_tight_m"].values()) + " m; between them "
              + ", ".join(f"{k}: {v:.1e}" for k, v in row["sharp_radau"]["between_m"].items()) + " m")
    w, tr = timed_solve(s, c, grid, Solver("numba", "DOP853", RTOL, ATOL))
    nfev = int(tr.nfev)
    h = 12.0 * a.t_end / nfev
    row["DOP853"] = {"wall_s": w, "ms_per_sim_s": 1e3 * w / a.t_end, "nfev": nfev, "steps": nfev / 12.0,
                     "mean_step_s": h, "step_x_rate": h * sp["max_decay_rate"], "psi": float(tr.psi[0]),
                     "depth_vs_tight_m": off(s, tr)}
    print(f"   DOP853                      {w:8.3f} s  {row['DOP853']['ms_per_sim_s']:8.3f} ms/sim s  nfev {nfev:8d}  "
          f"mean step {h:.4f} s  step x max|Re lambda| {row['DOP853']['step_x_rate']:.2f}  max |depth - tight| "
          f"{row['DOP853']['depth_vs_tight_m']:.1e} m")
    runs = [(m, RTOL, atol) for m in a.methods for atol in (ATOL, *a.atols)]
    runs += [(m, a.accurate[0], a.accurate[1]) for m in a.accurate_methods]
    for method, rtol, atol in runs:
        w, tr = timed_solve(s, c, grid, Solver("numba", method, rtol, atol))
        st = {k: tr.stats[k] for k in ("steps", "nfev", "njev", "nlu")}
        err = off(s, tr)
        key = method if (rtol, atol) == (RTOL, ATOL) else (
            f"{method} atol={atol:g}" if rtol == RTOL else f"{method} rtol={rtol:g} atol={atol:g}")
        if "jacobian" not in row:
            row["jacobian"] = jacobian_structure(s, c)
        row[key] = {"wall_s": w, "ms_per_sim_s": 1e3 * w / a.t_end, "rtol": rtol, "atol": atol, **st,
                    "mean_step_s": a.t_end / max(st.get("steps", 0), 1), "depth_vs_tight_m": err,
                    "psi": float(tr.psi[0]), "failed": bool(tr.failed.any())}
        print(f"   {key:27s} {w:8.3f} s  {row[key]['ms_per_sim_s']:8.3f} ms/sim s  steps {st.get('steps', 0):6d}  "
              f"nfev {st.get('nfev', 0):7d}  njev {st.get('njev', 0):5d}  nlu {st.get('nlu', 0):5d}  "
              f"max |depth - tight| {err:.1e} m")
    if "jacobian" in row:
        j = row["jacobian"]
        print(f"   Jacobian: {j['n_state']} states, {j['nnz']} nonzeros, {j['colors']} colors; bandwidth after reverse "
              f"Cuthill-McKee {j['rcm_band_below']} below, {j['rcm_band_above']} above the diagonal")
    return row


def solver_rows(row: dict) -> list[str]:
    """The solves of a row that the summary and the figure compare across n: DOP853, each
    implicit method at the experiments' tolerances and at ``--accurate`` (not the looser atols)."""
    return [k for k, v in row.items() if isinstance(v, dict) and "ms_per_sim_s" in v and (" atol=" not in k or " rtol=" in k)]


def summary(rows: list[dict], methods, match: float) -> list[str]:
    r0, r1 = rows[0], rows[-1]
    k = r1["n"] / r0["n"]
    lines = [f"n {r0['n']} -> {r1['n']} (x{k:g}): a linear cost per simulated second would grow x{k:g}"]
    for m in solver_rows(r0):
        if m in r1:
            lines.append(f"  {m:27s} steps x{r1[m]['steps'] / r0[m]['steps']:.2f}, cost per simulated second "
                         f"x{r1[m]['ms_per_sim_s'] / r0[m]['ms_per_sim_s']:.1f} ("
                         + ", ".join(f"{r[m]['ms_per_sim_s']:.3g}" for r in rows) + " ms; payload depth - tight "
                         + ", ".join(f"{r[m]['depth_vs_tight_m']:.1e}" for r in rows) + " m)")
    lines.append("  payload depth, rtol 1e-13 vs rtol 1e-12 (the yardstick's own spread): "
                 + ", ".join(f"{r['reference_spread_m']:.1e}" for r in rows) + " m")
    for k in rows[0]["perturbed_start_change_m"]:  # (none with --perturb given no values)
        lines.append(f"  payload depth moved by a {k} m longer initial stretch: "
                     + ", ".join(f"{r['perturbed_start_change_m'][k]:.1e}" for r in rows) + " m")
    string = [r["spectrum"]["light_by_kind"]["transversal_in_plane"]["max_omega"] for r in (r0, r1)]
    lines.append(f"  max |Re lambda| x{r1['spectrum']['max_decay_rate'] / r0['spectrum']['max_decay_rate']:.1f}, "
                 f"highest transverse string mode x{string[1] / string[0]:.1f} ({string[0]:.3g} -> {string[1]:.3g} rad/s)")
    for m in methods:
        at = [matched_steps(r, m, match) for r in rows]
        if any(f"{m} atol=" in k for k in r0):
            ratio = f"; x{at[-1] / at[0]:.2f}" if at[0] and at[-1] else ""
            lines.append(f"  {m:7s} steps for a payload-depth error of {match:g} m (log-log between the two atols): "
                         + ", ".join(f"n={r['n']}: " + ("n/a" if v is None else f"{v:.0f}") for r, v in zip(rows, at))
                         + ratio)
    return lines


def matched_steps(row: dict, method: str, err: float) -> float | None:
    """Steps ``method`` would take for a payload-depth error ``err``, interpolated log-log
    between its run at the default atol and its first looser one (None without a looser run,
    where the error did not grow as the tolerance was loosened, or where ``err`` lies more than
    10x outside the two measured errors)."""
    loose = [k for k in row if k.startswith(f"{method} atol=")]
    if method not in row or not loose:
        return None
    (s0, e0), (s1, e1) = ((row[k]["steps"], row[k]["depth_vs_tight_m"]) for k in (method, loose[0]))
    if not (0 < s1 < s0 and 0 < e0 < e1):  # n/a where the looser atol did not give fewer steps and a larger error
        return None
    if not e0 / 10 <= err <= e1 * 10:  # no extrapolation far outside the measured errors
        return None
    slope = np.log(s1 / s0) / np.log(e1 / e0)  # d log(steps) / d log(error), < 0
    return float(s0 * (err / e0) ** slope)


def figure(rows: list[dict], methods, t_end: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = np.array([r["n"] for r in rows], dtype=float)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 5.2))
    for m, style in zip(solver_rows(rows[0]), ("o-", "s-", "^-", "D-", "v-", "x-")):
        if all(m in r for r in rows):
            ax1.loglog(ns, [r[m]["steps"] for r in rows], style, label=m)
            ax2.loglog(ns, [r[m]["ms_per_sim_s"] for r in rows], style, label=m)
    rate = np.array([r["spectrum"]["max_decay_rate"] for r in rows])
    ax1.loglog(ns, t_end * rate / DOP853_BOUNDARY, "k:", label="T max|Re lambda| / 6.39 (DOP853's stability limit)")
    ax1.set_xlabel("particles n")
    ax1.set_ylabel("steps over the horizon")
    ax1.set_title("steps")
    ax1.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    for m, style in (("DOP853", "k--"), (solver_rows(rows[0])[-1], "k:")):  # DOP853, and the last (accurate) implicit row
        if m in rows[0]:
            base = rows[0][m]["ms_per_sim_s"]
            ax2.loglog(ns, base * ns / ns[0], style, lw=1, label=f"linear in n from {m} at the first n")
    ax2.set_xlabel("particles n")
    ax2.set_ylabel("ms per simulated second")
    ax2.set_title("cost")
    ax2.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ns", type=int, nargs="+", default=[10, 20, 50, 100])
    ap.add_argument("--t-end", type=float, default=800.0)
    ap.add_argument("--methods", nargs="*", default=["Radau", "BDF"], choices=["Radau", "BDF"])
    ap.add_argument("--atols", type=float, nargs="*", default=[], help="looser atols to run the implicit methods at too")
    ap.add_argument("--accurate", type=float, nargs=2, default=[1e-10, 1e-8], metavar=("RTOL", "ATOL"),
                    help="the tolerances of one more implicit solve per n, tight enough for the payload depth")
    ap.add_argument("--accurate-methods", nargs="*", default=["Radau"], choices=["Radau", "BDF"])
    ap.add_argument("--sharp", type=float, nargs="*", default=[], metavar="RTOL",
                    help="also solve with Radau at these rtols (atol 100 rtol), compared with the yardstick and each other")
    ap.add_argument("--perturb", type=float, nargs="*", default=[1e-9, 1e-6],
                    help="m added to the initial stretch, one tight solve each: the yardstick's response to a kick")
    ap.add_argument("--match-depth", type=float, default=1e-3,
                    help="payload-depth error (m) at which the summary compares the implicit methods' steps (needs --atols)")
    ap.add_argument("--out", default="experiments/benchmarks/tss_scaling")
    ap.add_argument("--replot", metavar="JSON", help="only redraw the figure of a written tss_scaling.json, into --out")
    a = ap.parse_args(argv)
    if a.replot:
        record = json.loads(Path(a.replot).read_text())
        Path(a.out).mkdir(parents=True, exist_ok=True)
        figure(record["rows"], record.get("methods", a.methods), record["t_end"], Path(a.out) / "tss_scaling.png")
        return record
    prov = provenance()
    print(f"tether steps against n: the experiments' rtol {RTOL:g}, atol {ATOL:g}, {a.t_end:g} s; {load()}")
    rows = [one_n(n, a) for n in a.ns]
    lines = summary(rows, a.methods, a.match_depth) if len(rows) > 1 else []
    print("\n" + "\n".join(lines))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"provenance": prov, "methods": a.methods, "rtol": RTOL, "atol": ATOL,
              "t_end": a.t_end, "rows": rows, "summary": lines, "load_end": load()}
    (out / "tss_scaling.json").write_text(json.dumps(record, indent=1))
    figure(rows, a.methods, a.t_end, out / "tss_scaling.png")
    print(f"\nwrote {out / 'tss_scaling.json'} and {out / 'tss_scaling.png'} ({load()})")
    return record


if __name__ == "__main__":
    main()
