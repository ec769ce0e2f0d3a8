"""Issue 13: the tether studies (tsopt experiment=tss_stationkeeping|tss_swing|tss_deorbit) write
results.md beside results.json, every figure as PNG and PDF, and log their phases.

Each experiment runs through ``tsopt.studies.run.run(cfg)`` with n = 2 particles and a 40 s horizon
(the stationkeeping horizon is far too short for its spectrum: the FFT cells read ``-``).
"""

from __future__ import annotations

import json
import logging

import pytest
from hydra import compose, initialize_config_module
from readme_promises import assert_readme_outputs

from tsopt.config import register_configs
from tsopt.studies.run import run

#: results.json keys each study wrote before issue 13 (none may go)
KEYS_BASE = {"experiment", "n", "omega_orbit", "solver", "t_end", "wall_s", "nfev", "failed", "n_failed", "reasons",
             "params", "slack", "convergence"}
KEYS = {
    "tss_stationkeeping": KEYS_BASE | {
        "omega_kepler_R0", "frequencies", "frequencies_fft", "transversal_response_near_longitudinal_fft", "analytic",
        "paper_table1", "modi_table1", "equilibrium_residual_max", "modes_low", "payload_depth_m"},
    "tss_swing": KEYS_BASE | {
        "payload_tilt_max_deg", "payload_overturned", "first_overturn_s", "payload_gamma_turns_max", "u_P_range_m",
        "w_P_range_m", "r_P_range_m"},
    "tss_deorbit": KEYS_BASE | {
        "psi", "psi_integrand_final", "u_P_range_m", "r_P_range_m", "payload_tilt_max_deg"},
}
FIGURES = {"tss_stationkeeping": "fig3_stationkeeping", "tss_swing": "fig4_swing", "tss_deorbit": "fig_deorbit"}
HEADINGS = {
    "tss_stationkeeping": "# Tethered satellite system: stationkeeping (paper section 3.3.1, eq. 26), n = 2",
    "tss_swing": "# Tethered satellite system: three-dimensional swing (paper section 3.3.2, eq. 28), n = 2",
    "tss_deorbit": "# Tethered satellite system: deorbit back-swing until the cut-off (paper sections 3.1, 3.4), n = 2",
}
#: the rows of a summary table, each with its unit cell
SUMMARY_ROWS = [
    ("depth r_P of the payload below the station (radial, towards the Earth)", "km"),
    ("in-plane transversal u_P of the payload (along-track)", "km"),
    ("out-of-plane transversal w_P of the payload (orbit normal)", "km"),
    ("largest tilt of the payload (its attachment axis from the local vertical)", "deg"),
    ("payload upside down (tilt > 90 deg)", "-"),
    ("turns of the payload: largest rotation of gamma_P from its start", "turns"),
    ("wall time: main simulation / whole study", "s"),
]


def _cfg(experiment: str, *extra: str):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        # a 20 s convergence window keeps the phase (and its record) in the test at ~no cost
        return compose("config", overrides=[f"experiment={experiment}", "system.n=2", "system.model.t_end=40",
                                            "analysis.convergence_horizon=20", "progress=true", *extra])


def _rows(markdown: str) -> dict[str, list[str]]:
    """The cells of every table row of ``markdown``, keyed by the first cell."""
    rows = {}
    for line in markdown.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


@pytest.mark.parametrize("experiment", ["tss_stationkeeping", "tss_swing", "tss_deorbit"])
def test_tether_study_writes_results_md_figures_and_logs_its_phases(experiment, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="tsopt")
    # a 10 s attitude zoom: the panel is drawn in a 40 s run
    record = run(_cfg(experiment, *([] if experiment == "tss_stationkeeping" else ["analysis.zoom_s=10"])), tmp_path)
    assert_readme_outputs(experiment, tmp_path)
    saved = json.loads((tmp_path / "results.json").read_text())
    missing = KEYS[experiment] - set(saved)
    assert not missing, f"results.json lost keys {sorted(missing)}"
    assert saved["n"] == 2 and not saved["failed"] and saved["wall_total_s"] >= saved["wall_s"]
    assert set(record) == set(saved)
    # every figure as a 150 dpi PNG and a PDF beside it
    for ext in ("png", "pdf"):
        path = tmp_path / f"{FIGURES[experiment]}.{ext}"
        assert path.exists() and path.stat().st_size > 1000, path
    md = (tmp_path / "results.md").read_text()
    assert md.splitlines()[0] == HEADINGS[experiment]
    assert f"Experiment `{experiment}`" in md and "EA = " in md and " N s" in md
    rows = _rows(md)
    assert rows["solver"][0].startswith("auto DOP853, rtol 1e-08")
    assert rows["convergence: max change of " + ("r_P" if experiment == "tss_stationkeeping" else "u_P")
                + " with rtol, atol halved, over 0..20 s"][1] == "m"
    if experiment == "tss_stationkeeping":
        assert "## Table 1: eigenfrequencies normalized by the orbit rate (eq. 27)" in md
        assert "omega / Omega (dimensionless)" in md
        header = next(line for line in md.splitlines() if line.startswith("| mode |"))
        assert header == ("| mode | Modi et al. | paper | analytic (a) | lin. n=2 | FFT n=2 | lin. vs paper | "
                          "omega (rad/s) | period (s) |")
        lib = rows["libration_in_plane"]
        assert lib[:2] == ["1.732", "1.758"] and float(lib[3]) == pytest.approx(record["frequencies"]["libration_in_plane"],
                                                                                 rel=1e-3)
        assert float(lib[6]) == pytest.approx(record["frequencies"]["libration_in_plane"] * record["omega_orbit"], rel=1e-3)
        assert float(lib[7]) == pytest.approx(2 * 3.14159265 / float(lib[6]), rel=1e-3)
        assert lib[5].endswith(" %")  # the difference to the paper's value, stated
        assert rows["longitudinal_1"][:2] == ["54.3", "55.7"]
        assert rows["depth r_P of the payload below the station (radial, towards the Earth)"][1] == "km"
        assert rows["orbit rate of the equilibrium Omega (orbital period)"][1] == "rad/s"
    else:
        assert "## Summary" in md
        for name, unit in SUMMARY_ROWS:
            assert rows[name][1] == unit, name
        lo, hi = (float(v) for v in rows["depth r_P of the payload below the station (radial, towards the Earth)"][0].split(" .. "))
        assert lo == pytest.approx(saved["r_P_range_m"][0] / 1e3, rel=1e-3)
        assert hi == pytest.approx(saved["r_P_range_m"][1] / 1e3, rel=1e-3)
        assert float(rows["largest tilt of the payload (its attachment axis from the local vertical)"][0]) == pytest.approx(
            saved["payload_tilt_max_deg"], abs=0.05)
        if experiment == "tss_deorbit":
            assert rows["psi, energy criterion (30)"][1] == "J s"
            assert float(rows["psi, energy criterion (30)"][0]) == pytest.approx(saved["psi"], rel=1e-5)
    # the phases, named in the log, in order
    text = [r.getMessage() for r in caplog.records if r.name == "tsopt"]
    study = experiment.removeprefix("tss_")
    phases = ["model built: n = 2 particles", "main simulation over 0..40 s", "main simulation done",
              "convergence check: re-running 0..20 s", "convergence run, halved tolerances over 0..20 s",
              "drawing figures", "writing results.md and results.json", "results written to"]
    if experiment == "tss_stationkeeping":
        phases[1:1] = ["linearization about the solved equilibrium"]
        phases[4:4] = ["spectral analysis"]
    at = 0
    for phase in phases:
        hits = [i for i, m in enumerate(text) if m.startswith(f"{study}: ") and phase in m and i >= at]
        assert hits, f"no log line '{study}: ...{phase}...' after line {at} of {text}"
        at = hits[0]


def test_output_step_and_zoom_are_config_keys(tmp_path):
    """analysis.dt sets the output grid (and with it the attitude panels'); zoom_s=0 drops the zoom."""
    record = run(_cfg("tss_swing", "analysis.dt=0.5", "analysis.zoom_s=0", "analysis.convergence_horizon=0",
                      "progress=false"), tmp_path)
    assert record["output_dt_s"] == 0.5 and "convergence" not in record
    assert (tmp_path / "fig4_swing.png").exists() and (tmp_path / "fig4_swing.pdf").exists()
    assert "convergence check | not run (analysis.convergence_horizon = 0)" in (tmp_path / "results.md").read_text()
