"""The optimizer study (issue 12, item 7): random starts, the sweep config, and its analysis."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra_config import compose_config
from readme_promises import assert_readme_outputs

import tsopt
from tsopt.params import DesignSpace
from tsopt.studies.run import run

ROOT = Path(__file__).resolve().parents[1]


def _analyze():
    spec = importlib.util.spec_from_file_location("analyze", ROOT / "experiments/optimizers/analyze.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_random_starts_are_seeded_inside_the_box_and_shared_between_concepts():
    model = tsopt.ElasticPendulum()
    glob, struct, ctrl = (DesignSpace.for_concept(model, c) for c in ("global", "structural", "controller"))
    u = glob.random_start(3)
    assert u.shape == (3,) and np.all((u >= 0) & (u <= 1))
    np.testing.assert_array_equal(u, glob.random_start(3))
    assert not np.allclose(u, glob.random_start(4))
    # the concepts of one seed start from the same values of the parameters they share
    np.testing.assert_array_equal(struct.random_start(3), u[[glob.names.index(k) for k in struct.names]])
    np.testing.assert_array_equal(ctrl.random_start(3), u[[glob.names.index(k) for k in ctrl.names]])


def test_a_run_starts_where_start_says_and_records_it(tmp_path):
    tiny = ["system=tmd", "system.model.t_end=4", "progress=false", "figures=false", "optimizer.maxiter=2"]
    nominal = run(compose_config([*tiny]), output_dir=tmp_path / "nominal")
    rand = run(compose_config([*tiny, "start.kind=random", "start.seed=5"]), output_dir=tmp_path / "random")
    assert nominal["start"] == {"kind": "nominal", "seed": None}
    assert rand["start"] == {"kind": "random", "seed": 5}
    space = DesignSpace.for_concept(tsopt.TunedMassDamper(t_end=4.0), "global")
    np.testing.assert_allclose(rand["runs"][0]["x_start"], space.random_start(5))
    np.testing.assert_allclose(nominal["runs"][0]["x_start"], space.start())
    # psi_initial is psi at that start, not at the nominal design
    assert abs(rand["runs"][0]["psi_initial_tight"] - nominal["runs"][0]["psi_initial_tight"]) > 1e-6


def test_an_unknown_start_kind_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"start.kind='lhs' is unknown; allowed: \['nominal', 'random'\]"):
        run(compose_config(["system=tmd", "system.model.t_end=4", "progress=false", "figures=false",
                            "start.kind=lhs"]), output_dir=tmp_path)


def _record(system, concept, optimizer, seed, psi_tight, history, x=(0.5,), x_start=(0.1,)):
    return {"system": system, "concept": concept, "optimizer": optimizer, "start_seed": seed, "psi_tight": psi_tight,
            "psi_initial_tight": 2.0, "feasible": True, "x": list(x), "x_start": list(x_start), "wall_s": 1.0,
            "n_simulations": history[-1][0], "stop_reason": "",
            "history": [{"n_simulations": n, "psi_best": p, "elapsed_s": 0.1 * n} for n, p in history]}


def test_success_and_cost_to_success_are_read_from_the_histories():
    an = _analyze()
    runs = [
        # psi* = 1.0 (this run's tight optimum); within 1e-3 from its 3rd entry (sims 30)
        _record("s", "global", "lbfgsb", 1, 1.0, [(1, 5.0), (10, 1.2), (30, 1.0005), (40, 1.0)]),
        # ends at 1.01: outside the band, a failure
        _record("s", "global", "lbfgsb", 2, 1.01, [(1, 5.0), (20, 1.01)]),
        # within the band from its 2nd entry (sims 100)
        _record("s", "global", "cmaes", 1, 1.0009, [(1, 5.0), (100, 1.0009), (200, 1.0009)]),
        # never moved from its start: stalled, and a failure
        _record("s", "global", "slsqp", 1, 5.0, [(1, 5.0)], x=(0.1,)),
    ]
    summary = an.summarize(runs, 1e-3)
    assert summary["psi_star"] == {"s/global": 1.0}
    rows = {r["optimizer"]: r for r in summary["rows"]}
    assert [r["optimizer"] for r in summary["rows"]] == ["lbfgsb", "slsqp", "cmaes"]  # deterministic first
    assert rows["lbfgsb"]["n_success"] == 1 and rows["lbfgsb"]["success_rate"] == 0.5
    assert rows["lbfgsb"]["simulations_to_success"]["median"] == 30
    assert rows["lbfgsb"]["wall_s_to_success"]["median"] == pytest.approx(3.0)
    assert rows["cmaes"]["simulations_to_success"]["median"] == 100
    assert rows["slsqp"]["n_success"] == 0 and rows["slsqp"]["n_stalled"] == 1
    assert rows["lbfgsb"]["n_stalled"] == 0


def test_the_recommended_default_is_the_most_reliable_then_the_fastest():
    an = _analyze()
    runs = []
    for concept in ("structural", "global"):
        for seed in (1, 2):
            runs.append(_record("s", concept, "lbfgsb", seed, 1.0 if concept == "structural" or seed == 1 else 2.0, [(5, 1.0)]))
            for opt, wall in (("screen", 3.0), ("multistart_clustered", 9.0)):
                r = _record("s", concept, opt, seed, 1.0, [(50, 1.0)])
                r["wall_s"] = wall
                runs.append(r)
    runs.append(_record("s", "global", "cmaes", 1, 1.0, [(9, 1.0)]))  # not run on every concept: not a candidate
    summary = an.summarize(runs, 1e-3)
    rec = an.recommend(summary)
    # lbfgsb fails one global run (1/2): screen and multistart are 2/2 everywhere; screen's slowest is faster
    assert rec == {"optimizer": "screen", "lowest_success": "2/2", "where": "s/structural", "slowest_median_wall_s": 3.0}
    assert "`screen`, lowest success 2/2" in an.markdown(summary, {})
    for r in runs:
        if r["optimizer"] == "screen" and r["concept"] == "global" and r["start_seed"] == 2:
            r["psi_tight"] = 3.0  # one miss: the more reliable multistart wins despite its time
    assert an.recommend(an.summarize(runs, 1e-3))["optimizer"] == "multistart_clustered"


def test_the_sweep_runs_and_its_analysis_reads_it(tmp_path):
    """`tsopt -m experiment=optimizer_study`, narrowed to 2 optimizers x 2 seeds on one concept
    of the tuned mass damper, then experiments/optimizers/analyze.py on its sweep directory."""
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "tsopt.cli", "-m", "experiment=optimizer_study", f"hydra.sweep.dir={sweep}",
           "system=tmd", "system.model.t_end=4", "benchmark.concepts=[structural]",
           "benchmark.optimizers=[lbfgsb],[cmaes]", "start.seed=1,2",
           "benchmark.optimizer_configs.lbfgsb.maxiter=3", "benchmark.optimizer_configs.cmaes.maxiter=3"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    jobs = sorted(sweep.glob("tmd/*/seed*/results.json"))
    assert [p.relative_to(sweep).parent.as_posix() for p in jobs] == [
        "tmd/cmaes/seed1", "tmd/cmaes/seed2", "tmd/lbfgsb/seed1", "tmd/lbfgsb/seed2"]
    assert_readme_outputs("optimizer_study", jobs[0].parent)
    recs = {p.relative_to(sweep).parent.as_posix(): json.loads(p.read_text()) for p in jobs}
    # both optimizers of a seed start from the same design; the seeds differ; CMA-ES draws from that seed
    for seed in (1, 2):
        a, b = recs[f"tmd/cmaes/seed{seed}"]["runs"][0], recs[f"tmd/lbfgsb/seed{seed}"]["runs"][0]
        np.testing.assert_array_equal(a["x_start"], b["x_start"])
        assert a["seed"] == seed
    assert recs["tmd/lbfgsb/seed1"]["runs"][0]["x_start"] != recs["tmd/lbfgsb/seed2"]["runs"][0]["x_start"]

    out = tmp_path / "analysis"
    summary = _analyze().main([str(sweep), "--out", str(out)])
    best = min(r["runs"][0]["psi_tight"] for r in recs.values())
    assert summary["psi_star"] == {"tmd/structural": best}
    assert {(r["optimizer"], r["n_runs"]) for r in summary["rows"]} == {("lbfgsb", 2), ("cmaes", 2)}
    for name in ("study.json", "results.md", "convergence.png", "convergence.pdf"):
        assert (out / name).is_file(), name
    text = (out / "results.md").read_text()
    assert text.startswith("# Optimizer study") and "| tmd | structural | lbfgsb |" in text
    assert "Reference designs of `tmd`" in text  # the closed-form optimum beside psi*


def test_the_analysis_names_a_directory_without_runs(tmp_path):
    with pytest.raises(SystemExit, match="no results.json"):
        _analyze().main([str(tmp_path), "--out", str(tmp_path / "out")])


def test_the_readme_table_is_what_the_analysis_of_the_stored_sweep_gives():
    """experiments/optimizers/README.md shows the table analyze.py computes from study/ and
    global_study/ today."""
    an = _analyze()
    runs, references = an.load_runs([ROOT / "experiments/optimizers/study", ROOT / "experiments/optimizers/global_study"])
    # systems x optimizers x seeds x concepts: the first study's 8 x 10, issue 23's 3 x 20
    assert len(runs) == 2 * 8 * 10 * 3 + 2 * 3 * 20 * 3
    body = an.markdown(an.summarize(runs, 1e-3), references).split("\n", 2)[2]
    readme = (ROOT / "experiments/optimizers/README.md").read_text()
    assert body in readme
    assert body in (ROOT / "experiments/optimizers/results.md").read_text()


def test_slsqp_stopping_at_its_start_under_a_huge_gradient_says_so():
    """SLSQP gives up at its start under a very large gradient and reports a success or an
    "incompatible" subproblem after one evaluation; the record's stop reason must say it did not
    move. Whether the study's seed-1 global start (psi 2746, gradient ~4e5 in scaled units) stalls
    depends on scipy and the BLAS: the stored study (scipy 1.17.1) stalled there, and so did the
    whole sweep rerun with 1.17.1 on an AMD EPYC and scipy 1.15.3 there, while single runs with
    1.17.1 on that machine moved (17 simulations with OPENBLAS_NUM_THREADS=1, 74 with 2). The same
    start with psi scaled by 1e6 (gradient ~4e11) stalls on both versions and both thread counts.
    (The scaling is a weighted sum, applied after the solve: the unscaled criterion's kernel, which
    other tests compile too, not one of its own.)"""
    model = tsopt.ElasticPendulum()
    space = DesignSpace.for_concept(model, "global")
    huge = tsopt.DesignProblem(model, tsopt.WeightedSum([tsopt.SquaredStateIntegral("theta")], [1e6]), space)
    stalled = tsopt.SLSQP(maxiter=20).minimize(huge, space.random_start(1))
    assert stalled.n_simulations == 1 and np.allclose(stalled.x, space.random_start(1))
    assert "did not move from its start" in stalled.stop_reason and "not a minimum" in stalled.stop_reason
    problem = tsopt.DesignProblem(model, tsopt.SquaredStateIntegral("theta"), space)
    moved = tsopt.SLSQP(maxiter=3).minimize(problem, space.random_start(2))
    assert moved.n_simulations > 1 and "did not move" not in moved.stop_reason
