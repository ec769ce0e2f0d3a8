"""The pendulum benchmark's report: Table 4 beside the results, Figures 7 and 8."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from tsopt.plots import plot_convergence, plot_pendulum, plot_pendulum_designs
from tsopt.report import StudyReport
from tsopt.systems.pendulum.model import TABLE4


class PendulumReport(StudyReport):
    """:class:`~tsopt.report.StudyReport` with the paper's Table 4 and Figures 7-8."""

    reference_label = "Paper, Table 4"
    reference_key = "paper_table4"

    def reference_designs(self, system) -> dict[str, dict[str, float]]:
        return {concept: dict(design) for concept, design in TABLE4.items()}

    def figures(self, out: Path, system, t: np.ndarray, x: np.ndarray, labels: Sequence[str], runs: Sequence[Mapping]) -> None:
        plot_pendulum(t, x[:, 0], "Original design (cf. paper Figure 7)", out / "fig7_original.png")
        curves: dict[str, dict[str, np.ndarray]] = {}
        for i, r in enumerate(runs, start=1):
            curves.setdefault(r["concept"], {"original": x[:, 0]})[f"{r['optimizer']} psi={r['psi']:.4g}"] = x[:, i]
        plot_pendulum_designs(t, curves, out / "fig8_optimized.png", "Optimized designs (cf. paper Figure 8)")
        plot_convergence(runs, out / "convergence.png")
