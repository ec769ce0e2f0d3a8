"""What an optimization study writes about its results: ``results.md`` and figures.

:class:`StudyReport` is the generic report every system gets: a table with one column per
design parameter (named and with units from the system's :class:`~tsopt.params.BoundedParameter`
s), reference designs beside every row when a system has them (the paper's table for the
pendulum), a note on rows that stopped in a local minimum, the separate optima applied
together, and figures of the trajectories and the convergence. A system that the paper says
more about subclasses it in its own package (``tsopt/systems/<name>/report.py``) and names the
subclass in its config file (``system.report._target_``); the study runner never names a
system.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from tsopt.params import design_parameters
from tsopt.studies.plots import plot_convergence, plot_states


def tight(r: Mapping, key: str = "psi") -> float:
    """``r[key + "_tight"]`` (the tight re-evaluation) where a run record has it, else ``r[key]``."""
    return r[f"{key}_tight"] if r.get(f"{key}_tight") is not None else r[key]


def rank(r: Mapping) -> float:
    """The (tight) psi of a run for ranking; a run without one (every evaluation failed) last."""
    v = tight(r, "psi")
    return math.inf if v is None else v


def best_per_concept(runs: Sequence[Mapping]) -> dict[str, Mapping]:
    """The run with the lowest (tight) psi of each concept."""
    best: dict[str, Mapping] = {}
    for r in runs:
        if r["concept"] not in best or rank(r) < rank(best[r["concept"]]):
            best[r["concept"]] = r
    return best


def number(v, fmt: str) -> str:
    """A table cell: ``v`` in ``fmt``, or ``failed`` where a value is missing (its simulation failed;
    the reason is in results.json beside it)."""
    return "failed" if v is None else f"{v:{fmt}}"


class StudyReport:
    """The generic report of an optimization study (see the module docstring).

    Subclasses override :attr:`reference_label` and :meth:`reference_designs` to put published
    designs beside the results, and :meth:`figures` to draw the system's own figures.
    """

    #: heading of the reference designs' table, e.g. ``"Paper, Table 4"``
    reference_label: str = "Reference designs"
    #: key of the reference designs (with their psi in this model) in ``results.json``
    reference_key: str = "reference_designs"
    #: format of psi in the tables (a criterion that varies little across designs needs more digits)
    psi_format: str = ".6g"

    def reference_designs(self, system) -> dict[str, dict[str, float]]:
        """``{concept: {parameter: value}}`` of published designs (all parameters). Default: none."""
        return {}

    def markdown(
        self, experiment: str, system, criterion, runs: Sequence[Mapping],
        reference: Sequence[Mapping] | None = None, combined: Mapping | None = None,
    ) -> str:
        """``results.md``: the results table, the reference designs and the combined optima.

        Args:
            runs: result records (``OptimizationResult.to_dict()`` with ``psi_tight``).
            reference: ``[{"concept", "params", "psi"}]``: reference designs with their psi
                in this model.
            combined: the separate optima applied together (see ``tsopt.studies.run``).
        """
        params = design_parameters(system)
        names = list(params)
        heads = [f"{k} ({p.unit})" if p.unit else k for k, p in params.items()]
        by_concept = {r["concept"]: r for r in reference or []}
        best = best_per_concept(runs)
        system_name = type(system).__name__
        if experiment == "single" and len(runs) == 1:
            heading = f"# {system_name}: {runs[0]['concept']} concept, {runs[0]['optimizer']}"
        else:
            heading = f"# {experiment} ({system_name})"
        lines = [heading, "", f"psi = {criterion.describe()}, re-evaluated at tight tolerance (psi_tight).", ""]
        cols = ["concept", "optimizer", *heads, "psi", "psi start"]
        if by_concept:
            cols += [f"{self.reference_label} design ({', '.join(names)})", "psi of that design here"]
        cols += ["simulations", "gradients", "failed", "wall (s)", "stop", "note"]
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in runs:
            p = r["params"]
            psi = tight(r, "psi")
            cells = [r["concept"], r["optimizer"]] + [f"{p.get(k, float('nan')):.4g}" for k in names]
            fmt = self.psi_format
            cells += [number(psi, fmt), number(tight(r, "psi_initial"), fmt)]
            if by_concept:
                ref = by_concept.get(r["concept"])
                cells += [", ".join(f"{ref['params'][k]:g}" for k in names), number(ref["psi"], fmt)] if ref else ["", ""]
            b = best[r["concept"]]
            note = ""
            if r.get("every_evaluation_failed"):
                note = "every evaluation failed (stop reason)"
            elif psi is None:
                note = f"the tight re-evaluation failed: {r.get('psi_tight_failure', '')}"
            elif tight(b, "psi") is not None and psi / tight(b, "psi") - 1 > 1e-4:
                # more than solver noise (psi and psi_tight agree to ~1e-8)
                note = f"local minimum: {100 * (psi / tight(b, 'psi') - 1):.2g} % above the best of this concept ({b['optimizer']})"
            wall = f"{r['wall_s']:.1f}" + (" (lockstep group)" if r.get("wall_shared_with") else "")
            cells += [str(r["n_simulations"]), str(r["n_gradients"]), str(r["n_failed"]), wall, r["stop_reason"], note]
            lines.append("| " + " | ".join(cells) + " |")
        shared = sorted({", ".join(r["wall_shared_with"]) for r in runs if r.get("wall_shared_with")})
        for group in shared:
            lines += ["", f"Wall time \"lockstep group\": {group} advanced together, one batched solve per "
                      "generation, so each shows the whole group's time (not its own share)."]
        if reference:
            lines += ["", f"{self.reference_label} (the designs as published; their psi evaluated in this model):", ""]
            head = ["concept", *heads, "psi in this model"]
            lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            for r in reference:
                psi = number(r["psi"], self.psi_format)
                if r["psi"] is None:
                    psi += f" ({r.get('failure_reason', '')})"
                cells = [r["concept"]] + [f"{r['params'][k]:g}" for k in names] + [psi]
                lines.append("| " + " | ".join(cells) + " |")
        if combined:
            design = ", ".join(f"{k} = {v:.4g}" for k, v in combined["params"].items())
            outcome = (f"the simulation fails ({combined['failure_reason']})" if combined["failed"]
                       else f"psi = {combined['psi']:.6g}")
            lines += ["", f"The separate optima applied together ({design}; structural from {combined['from']['structural']}, "
                      f"control from {combined['from']['controller']}): {outcome}, against the global "
                      f"optimum's {number(combined['psi_global'], '.6g')} ({combined['from']['global']})."]
        return "\n".join(lines) + "\n"

    def figures(self, out: Path, system, t: np.ndarray, x: np.ndarray, labels: Sequence[str], runs: Sequence[Mapping]) -> None:
        """Figures from the trajectories ``x`` ``(T, 1 + len(runs), n)`` of the original design
        (column 0) and every run's optimum; the default draws every state and the convergence."""
        plot_states(t, x, labels, system.state_names, out / "trajectories.png",
                    f"{type(system).__name__}: the original and every optimized design", getattr(system, "state_units", ()))
        plot_convergence(runs, out / "convergence.png")
