"""The tuned mass damper's report: the closed-form H2 optimum beside the structural results."""

from __future__ import annotations

from tsopt.studies.report import StudyReport


class TMDReport(StudyReport):
    """:class:`~tsopt.studies.report.StudyReport` with Warburton's (1982) optimum as the structural
    concept's reference design (the gain at its nominal value, no active control)."""

    reference_label = "Closed form (Warburton 1982)"

    def reference_designs(self, system) -> dict[str, dict[str, float]]:
        nominal = {k: p.nominal.item() for k, p in system.named_parameters()}
        return {"structural": {**nominal, **system.h2_optimum()}}
