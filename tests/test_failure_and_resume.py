"""A failed design is a result to the end, and a resume is honest about what it resumes.

- runs whose designs fail (a final condition that never fires or holds only at t = 0, a step budget no design meets)
  still end with results.json: the failed values are null with their reasons beside them, the
  stop reason says that every evaluation failed, and the command's exit status is 3;
- finite differences count every failed solve, the perturbed copies too;
- a resume compares the resolved config (an environment variable read by an interpolation
  counts) and the code version of the checkpoint; provenance.json keeps every resumption;
- an L-BFGS-B run killed by SIGKILL and resumed ends bit for bit where the uninterrupted run ends
  (the checkpoint's evaluation log is replayed).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
from hydra_config import compose_config, strip_times
from killing import kill_when

import tsopt
from tsopt.studies.run import run
from tsopt.studies.rundir import RunDirError
from tsopt.studies.tracking.records import write_json

TINY = ["system.model.t_end=4", "progress=false", "figures=false"]
NEVER = "system.final_condition={_target_: tsopt.ZeroCrossing, state: theta, count: 1000}"


def _cli(tmp_path, *overrides, env=None, timeout=240):
    cmd = [sys.executable, "-m", "tsopt.cli", *overrides]
    return subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


# -- failed designs are values with reasons ------------------------------------------------------
def test_a_condition_that_never_fires_ends_with_results_and_exit_status_3(tmp_path):
    # old code: _reference_psi stored NaN, write_json(allow_nan=False) raised at the last step: no
    # results.json, results.md beside failed.json, exit 1
    out = tmp_path / "run"
    proc = _cli(tmp_path, f"hydra.run.dir={out}", "system=pendulum", "concept=controller", "optimizer=lbfgsb",
                "optimizer.maxiter=2", NEVER, *TINY)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "every evaluation of controller/lbfgsb failed" in proc.stderr
    assert not (out / "failed.json").exists()
    record = json.loads((out / "results.json").read_text())
    r = record["runs"][0]
    assert record["every_evaluation_failed"] == ["controller/lbfgsb"] and r["every_evaluation_failed"]
    assert r["stop_reason"].startswith("every evaluation failed (1 of 1 simulations: 1x final condition not reached")
    assert r["psi"] is None and r["psi_initial"] is None and not r["feasible"]
    assert r["psi_tight"] is None and "no 1000th zero crossing of theta" in r["psi_tight_failure"]
    (ref,) = record["paper_table4"]  # the reference design fails too: null with its reason
    assert ref["psi"] is None and "final condition not reached" in ref["failure_reason"]
    table = (out / "results.md").read_text()
    assert "failed" in table and "every evaluation failed" in table


def test_a_condition_that_holds_at_t0_is_not_its_root():
    # theta_dot(0) = 0 and theta(0) = theta0 exactly: a zero of H at the start is not a root, so
    # theta_dot ends at its next zero (the first turning point of theta) and the threshold at theta0,
    # which the damped swing never reaches again, fails with its reason instead of ending at t = 0
    model = tsopt.ElasticPendulum(t_end=4.0)
    criterion = tsopt.SquaredStateIntegral("theta")
    turn = tsopt.ZeroCrossing("theta_dot")
    turn.bind(model)
    tr = tsopt.simulate(model, criterion, final_condition=turn)
    assert not tr.failed.any() and 1.0 < float(tr.t_end) < 2.0  # about half a swing (period ~3 s)
    assert abs(float(tr.x_end[0, model.state_index("theta_dot")])) < 1e-8
    assert 0 < float(tr.psi) < float(tsopt.simulate(model, criterion).psi)
    start = tsopt.StateThreshold("theta", math.radians(model.theta0_deg))
    start.bind(model)
    tr = tsopt.simulate(model, criterion, final_condition=start)
    assert tr.failed.all() and torch.isnan(tr.psi).all()
    assert tr.reasons[0].startswith("final condition not reached: no 1st crossing of theta = 0.523599")


def test_a_run_whose_condition_holds_at_t0_ends_with_results(tmp_path):
    # old code: a condition that fires at t = 0 gave NaN psi and lost results.json like NEVER
    record = run(compose_config(["system=pendulum", "concept=controller", "optimizer=lbfgsb", "optimizer.maxiter=1",
                                 "system.final_condition={_target_: tsopt.StateThreshold, state: theta, "
                                 "value: 0.5235987755982988}", *TINY]), output_dir=tmp_path)
    r = record["runs"][0]
    assert (tmp_path / "results.json").exists() and r["psi"] is None and r["every_evaluation_failed"]
    assert "no 1st crossing of theta = 0.523599" in r["stop_reason"]
    assert record["paper_table4"][0]["psi"] is None


@pytest.mark.parametrize("optimizer", ["lbfgsb", "cmaes"])
def test_a_run_whose_every_evaluation_failed_says_so(optimizer, tmp_path):
    # old code: psi 1e10 (the failure penalty) with "CONVERGENCE: NORM OF PROJECTED GRADIENT <= PGTOL",
    # CMA-ES "tolfun"; only feasible=False hinted at it
    extra = ["optimizer.maxiter=2", "optimizer.popsize=4"] if optimizer == "cmaes" else ["optimizer.maxiter=2"]
    record = run(compose_config(["system=tmd", "concept=structural", f"optimizer={optimizer}", *extra, "solver.max_steps=1",
                       "progress=false", "figures=false"]), output_dir=tmp_path)
    r = record["runs"][0]
    assert r["every_evaluation_failed"] and record["every_evaluation_failed"] == [f"structural/{optimizer}"]
    assert r["stop_reason"].startswith("every evaluation failed") and "solver.max_steps=1" in r["stop_reason"]
    assert r["psi"] is None and r["n_failed"] == r["n_simulations"] > 0
    # the tight re-evaluation has no step budget: the start's psi there is a number
    assert r["psi_initial_tight"] > 0 and r["psi_initial_tight_failure"] == ""


def test_a_run_with_a_successful_evaluation_is_not_marked(tmp_path):
    record = run(compose_config(["system=tmd", "concept=structural", "optimizer=lbfgsb", "optimizer.maxiter=1",
                       "progress=false", "figures=false"]), output_dir=tmp_path)
    assert record["every_evaluation_failed"] == [] and not record["runs"][0]["every_evaluation_failed"]
    assert record["runs"][0]["psi"] > 0 and record["runs"][0]["psi_tight_failure"] == ""


def test_finite_differences_count_every_failed_solve():
    # old code: 3 solves (the design and its two perturbed copies) counted, n_failed 1
    system = tsopt.ElasticPendulum(t_end=4.0)
    space = tsopt.DesignSpace.for_concept(system, "controller")
    problem = tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("theta"), space, sensitivity="fd",
                                  solver=tsopt.Solver(max_steps=1))
    psi, g = problem.value_and_grad(space.start())
    assert problem.n_simulations == 3 and problem.n_failed == 3
    assert sum(problem.failure_reasons.values()) == 3 and psi == problem.failure_penalty


def test_records_write_non_finite_numbers_as_null(tmp_path):
    # old code: ValueError "Out of range float values are not JSON compliant"
    write_json(tmp_path / "r.json", {"a": float("nan"), "b": [1.0, float("inf"), {"c": np.float64("-inf")}]})
    assert json.loads((tmp_path / "r.json").read_text()) == {"a": None, "b": [1.0, None, {"c": None}]}


# -- resume compares what ran ------------------------------------------------------------------
def test_resume_compares_the_resolved_config(tmp_path, monkeypatch):
    # old code: the hash of the unresolved config: ${oc.env:TEND,4} resumed with another TEND was accepted
    args = ["system=tmd", "concept=structural", "optimizer=lbfgsb", "optimizer.maxiter=1", "progress=false",
            "figures=false", "system.model.t_end=${oc.env:TSOPT_TEST_TEND,40}"]
    monkeypatch.setenv("TSOPT_TEST_TEND", "40")
    run(compose_config(args), output_dir=tmp_path)
    monkeypatch.setenv("TSOPT_TEST_TEND", "10")
    with pytest.raises(RunDirError, match=r"differing keys: system\.model\.t_end \(40.0 there, 10.0 here\)"):
        run(compose_config([*args, f"resume={tmp_path}"]))
    monkeypatch.setenv("TSOPT_TEST_TEND", "40")
    again = run(compose_config([*args, f"resume={tmp_path}"]))  # the same value: accepted, the finished run reused
    assert again["runs"][0]["n_simulations"] >= 1


def test_resume_of_other_code_is_refused_unless_asked_and_provenance_keeps_each_resumption(tmp_path):
    # old code: no code version in the checkpoint; provenance.json overwritten by every resume
    args = ["system=tmd", "concept=structural", "optimizer=lbfgsb", "optimizer.maxiter=1", "progress=false",
            "figures=false"]
    run(compose_config(args), output_dir=tmp_path)
    first = json.loads((tmp_path / "provenance.json").read_text())
    ckpt = json.loads((tmp_path / "checkpoint.json").read_text())
    assert ckpt["code"]["sources"] == first["sources"]
    ckpt["code"] = {**ckpt["code"], "sources": "0123456789ab", "commit": "f" * 40}  # as another commit wrote it
    (tmp_path / "checkpoint.json").write_text(json.dumps(ckpt))
    with pytest.raises(RunDirError, match="written by other code .*sources 0123456789ab.*resume_other_version=true"):
        run(compose_config([*args, f"resume={tmp_path}"]))
    run(compose_config([*args, f"resume={tmp_path}", "resume_other_version=true"]))
    run(compose_config([*args, f"resume={tmp_path}"]))  # the checkpoint now carries this code: no refusal
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["started"] == first["started"] and prov["git"] == first["git"]  # the first start's, kept
    assert [r["other_version"] for r in prov["resumptions"]] == [True, False]
    assert prov["resumptions"][0]["checkpoint_code"]["sources"] == "0123456789ab"


def test_a_temporary_file_of_a_killed_write_is_removed_on_resume(tmp_path):
    args = ["system=tmd", "concept=structural", "optimizer=lbfgsb", "optimizer.maxiter=1", "progress=false",
            "figures=false"]
    run(compose_config(args), output_dir=tmp_path)
    stale = tmp_path / ".checkpoint.json.0123456789abcdef.tmp"
    stale.write_text("{half")
    mine = tmp_path / ".notes.tmp"  # not a name write_atomic makes: left alone
    mine.write_text("keep")
    run(compose_config([*args, f"resume={tmp_path}"]))
    assert not stale.exists() and mine.exists()


# -- deterministic optimizers resume bit for bit ---------------------------------------------
def test_lbfgsb_resumed_after_sigkill_equals_the_uninterrupted_run(tmp_path):
    # old code: restarted from the best iterate without scipy's memory: 0.746139 against 0.734854
    args = ["concept=global", "optimizer=lbfgsb", "optimizer.maxiter=12", *TINY,
            "solver.backend=scipy"]  # the slower backend, so that the kill lands part-way
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tsopt.cli", f"hydra.run.dir={killed}", *args]

    def iterations_done(data):
        state = next(iter(data["lbfgs"].values()), None)
        return 0 if not state else state["it"]

    iterations = kill_when(cmd, tmp_path, killed / "checkpoint.json", iterations_done, 3)
    assert not (killed / "results.json").exists() and iterations >= 3
    resumed = run(compose_config([*args, f"resume={killed}"]))
    fresh = run(compose_config(args), output_dir=tmp_path / "fresh")
    assert resumed["runs"][0]["history"][-1]["iteration"] > iterations  # it went on after the replay
    assert strip_times(resumed) == strip_times(fresh)
    rows = (killed / "history.csv").read_text().splitlines()
    assert len(rows) == 1 + len(fresh["runs"][0]["history"])  # no replayed iteration written twice


@pytest.mark.parametrize("name", ["lbfgsb", "slsqp", "trust_constr", "newton"])
def test_deterministic_optimizers_resume_bit_for_bit_from_any_checkpoint(name):
    # the in-process form of the kill: every checkpoint the run wrote is resumed, each to the end
    system = tsopt.TunedMassDamper()
    space = tsopt.DesignSpace.for_concept(system, "structural")

    def problem():
        return tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("x1"), space, name="structural")

    opt = tsopt.get_optimizer(name, maxiter=6)
    states = []
    whole = opt.minimize(problem(), checkpoint=lambda s: states.append(json.loads(json.dumps(s))))
    assert len(states) >= 2
    for state in states[:-1]:
        res = opt.minimize(problem(), resume=state)
        assert res.x == whole.x and res.psi == whole.psi and res.n_simulations == whole.n_simulations
        assert res.n_hessp == whole.n_hessp and res.stop_reason == whole.stop_reason
        assert [h["psi_best"] for h in res.history] == [h["psi_best"] for h in whole.history]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the swallowed exception, on purpose
def test_a_signal_whose_exception_a_finalizer_swallowed_still_ends_the_run(tmp_path):
    # a SIGINT/SIGTERM that lands while a finalizer runs: CPython prints the handler's exception as
    # "Exception ignored in ..." and goes on; before, the run then finished with exit status 0
    # (the likely cause of a failure of test_signal_writes_failed_json_and_a_resume_hint[SIGINT] seen once)
    from tsopt.studies.termination import Terminated, raise_terminated, reset

    class Finalizer:
        def __del__(self):
            raise_terminated(signal.SIGTERM, str(tmp_path))

    Finalizer()  # collected at once: the handler's exception is swallowed, as in a real finalizer
    try:
        with pytest.raises(Terminated):
            run(compose_config(["system=tmd", "concept=structural", "optimizer=lbfgsb", "optimizer.maxiter=3",
                                "progress=false", "figures=false"]), output_dir=tmp_path)
        failed = json.loads((tmp_path / "failed.json").read_text())
        assert failed["error"].startswith("Terminated: terminated by signal 15 (SIGTERM)")
        assert not (tmp_path / "results.json").exists()
    finally:
        reset()
