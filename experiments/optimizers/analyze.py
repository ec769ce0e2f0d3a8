"""Deterministic against stochastic optimizers: success rates, cost to success and convergence
curves from a sweep of ``tsopt -m experiment=optimizer_study`` (issue 12, item 7).

For every system and concept the reference psi* is the lowest tight-tolerance psi any run of the
sweep found (for the tuned mass damper's structural concept the closed-form optimum is printed
beside it). A run *succeeds* when its optimum's tight psi is within ``--rtol`` (default 1e-3)
relative of psi*; its cost to success is the simulations and wall time at the first history
entry whose best-so-far psi is within that band. The script writes

- ``study.json``: per (system, concept, optimizer) the success rate, median and quartiles of
  simulations and wall time to success, the runs' seeds, psi and stop reasons;
- ``results.md``: the table, psi* per system and concept, and the runs that stopped without
  moving from their start;
- ``convergence.png`` / ``.pdf``: best psi above psi* (relative) against simulations, the median
  over seeds with the quartile band, one panel per system and concept.

Usage:
    python experiments/optimizers/analyze.py <sweep dir> [<sweep dir> ...] [--out experiments/optimizers] [--rtol 1e-3]
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from tsopt.studies.plots import plt, save

CONCEPTS = ("controller", "structural", "global")
#: optimizers in the order of the table: deterministic first, then stochastic
ORDER = ("lbfgsb", "slsqp", "trust_constr", "newton", "multistart", "multistart_clustered", "screen", "cmaes",
         "cmaes_bipop", "de", "dual_annealing")
#: one colour per optimizer (matplotlib's ten, then black), the same in every panel
COLOR = {name: f"C{i}" if i < 10 else "k" for i, name in enumerate(ORDER)}
KIND = {"lbfgsb": "deterministic", "slsqp": "deterministic", "trust_constr": "deterministic",
        "newton": "deterministic", "multistart": "deterministic, multi-start",
        "multistart_clustered": "deterministic, multi-start", "screen": "screen + polish", "cmaes": "stochastic",
        "cmaes_bipop": "stochastic, restarts", "de": "stochastic", "dual_annealing": "stochastic"}


def load_runs(root: Path | list[Path]) -> tuple[list[dict], dict]:
    """Every run of the sweep(s) (one record per concept and optimizer of each job) and the
    reference designs a system's report supplies (closed-form optima), per system."""
    if isinstance(root, list):
        runs, references = [], {}
        for r in root:
            more, refs = load_runs(r)
            runs += more
            references.update(refs)
        return runs, references
    runs, references = [], {}
    files = sorted(root.rglob("results.json"))
    if not files:
        raise SystemExit(f"{root}: no results.json below it; give the sweep directory of "
                         "`tsopt -m experiment=optimizer_study`")
    for f in files:
        rec = json.loads(f.read_text())
        if rec.get("experiment") != "optimizer_study":
            continue
        start = rec.get("start") or {}
        for r in rec["runs"]:
            runs.append({**r, "system": rec["system"], "start_seed": start.get("seed"), "path": str(f.parent)})
        for key in ("reference_designs",):
            if key in rec:
                references[rec["system"]] = rec[key]
    if not runs:
        raise SystemExit(f"{root}: no run of experiment=optimizer_study found")
    return runs, references


def _final_psi(r: dict) -> float:
    v = r.get("psi_tight")
    return math.inf if v is None or not r.get("feasible", True) else float(v)


def _history(r: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h = r["history"]
    sims = np.array([e["n_simulations"] for e in h], dtype=float)
    best = np.array([math.inf if e["psi_best"] is None else e["psi_best"] for e in h], dtype=float)
    wall = np.array([e.get("elapsed_s", math.nan) for e in h], dtype=float)
    return sims, best, wall


def to_success(r: dict, threshold: float) -> tuple[float, float] | None:
    """(simulations, wall s) at the first history entry within the threshold; None if the run
    failed. A run whose tight optimum passes but whose history (optimization tolerance) never
    did counts at its end."""
    if _final_psi(r) > threshold:
        return None
    sims, best, wall = _history(r)
    hit = np.nonzero(best <= threshold)[0]
    i = int(hit[0]) if len(hit) else len(sims) - 1
    return float(sims[i]), float(wall[i]) if math.isfinite(wall[i]) else float(r["wall_s"])


def _quartiles(values) -> dict | None:
    if not values:
        return None
    q1, med, q3 = np.percentile(values, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3)}


def _stalled(r: dict) -> bool:
    """The optimizer reported a stop without moving from its start (e.g. SLSQP's first QP
    step rejected under a very large gradient)."""
    xs = r.get("x_start")
    return xs is not None and np.allclose(r["x"], xs, rtol=0, atol=1e-12) and r["n_simulations"] <= 2


def summarize(runs: list[dict], rtol: float) -> dict:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in runs:
        groups[(r["system"], r["concept"], r["optimizer"])].append(r)
    best: dict[tuple, float] = {}
    for r in runs:
        key = (r["system"], r["concept"])
        best[key] = min(best.get(key, math.inf), _final_psi(r))
    rows = []
    for (system, concept, opt), rs in groups.items():
        psi_star = best[(system, concept)]
        threshold = psi_star + rtol * abs(psi_star)
        hits = [to_success(r, threshold) for r in rs]
        ok = [h for h in hits if h is not None]
        rows.append({
            "system": system, "concept": concept, "optimizer": opt, "kind": KIND.get(opt, ""),
            "n_runs": len(rs), "n_success": len(ok), "success_rate": len(ok) / len(rs),
            "simulations_to_success": _quartiles([h[0] for h in ok]),
            "wall_s_to_success": _quartiles([h[1] for h in ok]),
            "simulations_total": _quartiles([r["n_simulations"] for r in rs]),
            "psi_reached": {"median": float(np.median([_final_psi(r) for r in rs])),
                            "min": min(_final_psi(r) for r in rs), "max": max(_final_psi(r) for r in rs)},
            "psi_star": psi_star, "n_stalled": sum(_stalled(r) for r in rs),
            "runs": [{"seed": r["start_seed"], "psi_tight": r.get("psi_tight"), "psi_initial_tight": r.get("psi_initial_tight"),
                      "n_simulations": r["n_simulations"], "wall_s": r["wall_s"], "success": h is not None,
                      "stop_reason": r["stop_reason"]} for r, h in zip(rs, hits)],
        })
    rank = {o: i for i, o in enumerate(ORDER)}
    rows.sort(key=lambda x: (x["system"], CONCEPTS.index(x["concept"]) if x["concept"] in CONCEPTS else 9,
                             rank.get(x["optimizer"], 99)))
    return {"rtol": rtol, "psi_star": {f"{s}/{c}": v for (s, c), v in best.items()}, "rows": rows}


def _cell(q: dict | None, fmt: str) -> str:
    if q is None:
        return "-"
    return f"{q['median']:{fmt}} ({q['q1']:{fmt}}-{q['q3']:{fmt}})"


def _psi_cell(q: dict) -> str:
    return f"{q['median']:.5g} ({q['min']:.5g}-{q['max']:.5g})"


def recommend(summary: dict) -> dict | None:
    """The optimizer for a user who does not know whether the problem has one basin: among those
    run on every system and concept of the summary, the one whose *lowest* success rate over them
    is highest; ties go to the one whose slowest concept (median wall time of a whole run) is
    fastest. ``None`` when no optimizer ran on every concept."""
    pairs = {(r["system"], r["concept"]) for r in summary["rows"]}
    by_opt: dict[str, list[dict]] = defaultdict(list)
    for r in summary["rows"]:
        by_opt[r["optimizer"]].append(r)
    scored = []
    for opt, rows in by_opt.items():
        if {(r["system"], r["concept"]) for r in rows} != pairs:
            continue
        worst = min(rows, key=lambda r: r["success_rate"])
        slowest = max(float(np.median([x["wall_s"] for x in r["runs"]])) for r in rows)
        scored.append((-worst["success_rate"], slowest, opt, worst))
    if not scored:
        return None
    _, slowest, opt, worst = min(scored)
    return {"optimizer": opt, "lowest_success": f"{worst['n_success']}/{worst['n_runs']}",
            "where": f"{worst['system']}/{worst['concept']}", "slowest_median_wall_s": slowest}


def markdown(summary: dict, references: dict) -> str:
    rtol = summary["rtol"]
    lines = [
        "# Optimizer study: success rate and cost to success", "",
        f"Success: the optimum's tight psi within {rtol:g} relative of psi*, the lowest psi any run found "
        "for that system and concept. Cost to success: simulations and wall time at the first iteration "
        "within that band, median (quartiles) over the successful runs. Simulations count every solve "
        "(a solve with sensitivities counts one). `stalled`: runs that stopped without moving from their start.", "",
        "| system | concept | optimizer | kind | success | simulations to success | wall s to success | simulations in all "
        "| psi reached: median (min-max) | stalled |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["rows"]:
        lines.append(
            f"| {r['system']} | {r['concept']} | {r['optimizer']} | {r['kind']} | {r['n_success']}/{r['n_runs']} | "
            f"{_cell(r['simulations_to_success'], '.0f')} | {_cell(r['wall_s_to_success'], '.2f')} | "
            f"{_cell(r['simulations_total'], '.0f')} | {_psi_cell(r['psi_reached'])} | {r['n_stalled']} |")
    lines += ["", "| system/concept | psi* (best found, tight) |", "|---|---|"]
    lines += [f"| {k} | {v:.10g} |" for k, v in summary["psi_star"].items()]
    for system, ref in references.items():
        lines += ["", f"Reference designs of `{system}` (its report; closed form where it has one):", "",
                  "| concept | psi | params |", "|---|---|---|"]
        for d in ref:
            params = ", ".join(f"{k}={v:.6g}" for k, v in d["params"].items())
            lines.append(f"| {d['concept']} | {d['psi']:.10g} | {params} |")
    rec = recommend(summary)
    if rec is not None:
        lines += ["", f"Recommended where the number of basins is unknown (the highest lowest success rate over "
                  f"every system and concept, ties to the fastest slowest concept): `{rec['optimizer']}`, "
                  f"lowest success {rec['lowest_success']} ({rec['where']}), median wall time of a run at most "
                  f"{rec['slowest_median_wall_s']:.1f} s."]
    return "\n".join(lines) + "\n"


def figure(runs: list[dict], summary: dict, out: Path) -> Path:
    systems = sorted({r["system"] for r in runs})
    concepts = [c for c in CONCEPTS if any(r["concept"] == c for r in runs)]
    concepts += sorted({r["concept"] for r in runs} - set(concepts))
    fig, axes = plt.subplots(len(systems), len(concepts), figsize=(4.2 * len(concepts), 3.3 * len(systems)),
                             squeeze=False, sharey="row")
    rtol = summary["rtol"]
    # below 1e-8 the gap is the optimization tolerance's noise (psi* is a tight re-evaluation)
    floor, ceiling = 1e-8, 1e6
    for i, system in enumerate(systems):
        for j, concept in enumerate(concepts):
            ax = axes[i][j]
            psi_star = summary["psi_star"].get(f"{system}/{concept}")
            mine = [r for r in runs if r["system"] == system and r["concept"] == concept]
            if psi_star is None or not mine:
                ax.set_visible(False)
                continue
            top = max(max(r["history"][-1]["n_simulations"] for r in mine), 2)
            grid = np.unique(np.round(np.logspace(0, math.log10(top), 120)))
            opts = sorted({r["optimizer"] for r in mine}, key=lambda o: ORDER.index(o) if o in ORDER else 99)
            for opt in opts:
                curves = []
                for r in (r for r in mine if r["optimizer"] == opt):
                    sims, best, _ = _history(r)
                    idx = np.searchsorted(sims, grid, side="right") - 1
                    vals = np.where(idx >= 0, best[np.clip(idx, 0, None)], np.inf)
                    # no feasible design yet (inf) is drawn at the top of the axis
                    curves.append(np.clip((vals - psi_star) / abs(psi_star), floor, ceiling))
                c = np.array(curves)
                q1, med, q3 = np.percentile(c, [25, 50, 75], axis=0)
                color = COLOR.get(opt, "k")
                kind = KIND.get(opt, "")
                style = "-" if kind.startswith("deterministic") else "-." if kind.startswith("screen") else "--"
                ax.plot(grid, med, style, color=color, label=opt, lw=1.4)
                ax.fill_between(grid, q1, q3, color=color, alpha=0.15, lw=0)
            ax.axhline(rtol, color="k", lw=0.8, ls=":")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{system}, {concept}: psi* = {psi_star:.6g}", fontsize=9)
            if i == len(systems) - 1:
                ax.set_xlabel("simulations")
            if j == 0:
                ax.set_ylabel("(best psi - psi*) / psi*")
    by_label = {}
    for ax in axes.flat:
        for h, label in zip(*ax.get_legend_handles_labels()):
            by_label.setdefault(label, h)
    labels = sorted(by_label, key=lambda o: ORDER.index(o) if o in ORDER else 99)
    handles = [by_label[label] for label in labels]
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), frameon=False)
    fig.suptitle(f"Best psi against simulations: median over seeds, quartile band; dotted: success band ({rtol:g})",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    path = out / "convergence.png"
    save(fig, path)
    return path


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", type=Path, nargs="+",
                    help="sweep directories of tsopt -m experiment=optimizer_study (psi* is the lowest of them all)")
    ap.add_argument("--out", type=Path, default=Path("experiments/optimizers"))
    ap.add_argument("--rtol", type=float, default=1e-3, help="success band, relative to psi*")
    args = ap.parse_args(argv)
    if not args.rtol > 0:
        raise SystemExit(f"--rtol={args.rtol} must be > 0")
    runs, references = load_runs(args.sweep)
    summary = summarize(runs, args.rtol)
    args.out.mkdir(parents=True, exist_ok=True)
    summary["recommended"] = recommend(summary)
    (args.out / "study.json").write_text(json.dumps(summary, indent=1) + "\n")
    (args.out / "results.md").write_text(markdown(summary, references))
    figure(runs, summary, args.out)
    print(markdown(summary, references))
    return summary


if __name__ == "__main__":
    main()
