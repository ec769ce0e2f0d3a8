"""The pendulum benchmark's report: Table 4 beside the results, Figures 7 and 8."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from tsopt.params import design_parameters
from tsopt.studies.plots import plot_convergence
from tsopt.studies.report import StudyReport, best_per_concept, number
from tsopt.systems.pendulum.model import TABLE4
from tsopt.systems.pendulum.plots import plot_pendulum, plot_pendulum_concepts, plot_pendulum_designs, plot_phase_portraits


class PendulumReport(StudyReport):
    """:class:`~tsopt.studies.report.StudyReport` with the paper's Table 4 and Figures 7-8."""

    reference_label = "Paper, Table 4"
    reference_key = "paper_table4"

    def reference_designs(self, system) -> dict[str, dict[str, float]]:
        return {concept: dict(design) for concept, design in TABLE4.items()}

    def figures(self, out: Path, system, t: np.ndarray, x: np.ndarray, labels: Sequence[str], runs: Sequence[Mapping]) -> None:
        nominal = {k: float(v.detach().reshape(-1)[0]) for k, v in design_parameters(system).items()}
        psi0 = runs[0]["psi_initial"] if runs and runs[0]["psi_initial"] is not None else float("nan")
        plot_pendulum(
            t, x[:, 0],
            f"Elastic pendulum, original design {_design(nominal)}: psi = {psi0:.5g} rad$^2$ s (cf. paper Figure 7)\n"
            f"{UNITS}; r(0) = {x[0, 0, 1]:.4f} m follows from c (the start holds W_ini = {system.W_ini:g} N m, eq. 42)",
            out / "fig7_original.png",
        )
        curves: dict[str, dict[str, np.ndarray]] = {}
        for i, r in enumerate(runs, start=1):
            label = f"{r['optimizer']}: {_design(r['params'])}, psi={number(r['psi'], '.4g')}"
            curves.setdefault(r["concept"], {"original": x[:, 0]})[label] = x[:, i]
        plot_pendulum_designs(t, curves, out / "fig8_optimized.png",
                              f"Elastic pendulum, optimized designs (cf. paper Figure 8); {UNITS}")
        best = best_per_concept(runs)
        index = {id(r): i for i, r in enumerate(runs, start=1)}
        designs = {f"original {_design(nominal)}": (x[:, 0], psi0)}
        gains = {f"original {_design(nominal)}": nominal["k"]}
        for concept, r in best.items():
            label = f"{concept} ({r['optimizer']}) {_design(r['params'])}"
            designs[label] = (x[:, index[id(r)]], float("nan") if r["psi"] is None else r["psi"])
            gains[label] = r["params"]["k"]
        plot_pendulum_concepts(t, designs, gains, out / "concepts.png",
                               f"Elastic pendulum: the best design of each concept against the original; {UNITS}")
        portraits = {label: xx for label, (xx, _) in designs.items() if label.startswith(("original", "global"))}
        plot_phase_portraits(portraits, out / "phase_portraits.png",
                             f"Elastic pendulum: phase portraits, original and global best; {UNITS}")
        plot_convergence(runs, out / "convergence.png")


#: units of (c, d, k), said once per figure
UNITS = "(c, d, k) in N/m, N s/m, m/(s rad$^2$)"


def _design(params: Mapping[str, float]) -> str:
    """``(c, d, k) = (..)`` for titles and legends (units: :data:`UNITS`)."""
    return f"(c, d, k) = ({params['c']:.4g}, {params['d']:.4g}, {params['k']:.4g})"
