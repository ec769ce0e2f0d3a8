"""Issue 4: run records, gathering, MLflow, launchers, checkpoint/resume, errors, divergence,
reproducibility. MLflow and submitit are exercised against the real packages."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_module
from hydra_config import strip_times
from killing import kill_when

import tsopt
from tsopt.config import register_configs
from tsopt.studies.run import run
from tsopt.studies.tracking.gather import gather, write_gathered

TINY = ["system.model.t_end=4", "progress=false", "figures=false"]
ROOT = Path(__file__).resolve().parents[1]


def _cfg(overrides):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        return compose("config", overrides=overrides)


# -- 1. run records -------------------------------------------------------------------------
def test_run_records(tmp_path):
    run(_cfg(["experiment=pendulum_benchmark", *TINY, "benchmark.optimizer_configs.lbfgsb.maxiter=2",
              "benchmark.optimizer_configs.cmaes.maxiter=2", "benchmark.optimizer_configs.cmaes.popsize=4"]),
        output_dir=tmp_path)
    for name in ("results.json", "results.md", "history.csv", "config.yaml", "provenance.json"):
        assert (tmp_path / name).exists(), name
    prov = json.loads((tmp_path / "provenance.json").read_text())
    for key in ("tsopt", "git", "torch", "numpy", "seeds", "device"):
        assert key in prov
    assert prov["seeds"] == {"cmaes": 1}
    assert "pendulum_benchmark" in (tmp_path / "config.yaml").read_text()
    rows = list(csv.DictReader((tmp_path / "history.csv").open()))
    record = json.loads((tmp_path / "results.json").read_text())
    assert len(rows) == sum(len(r["history"]) for r in record["runs"])
    assert {(r["concept"], r["optimizer"]) for r in rows} == {(r["concept"], r["optimizer"]) for r in record["runs"]}
    assert not list(tmp_path.glob(".*.tmp")), "atomic writes leave no temporary files"


# -- 2. gathering ---------------------------------------------------------------------------
def test_gather_lists_completed_failed_and_incomplete(tmp_path):
    sweep = tmp_path / "multirun"
    run(_cfg(["concept=controller", "optimizer=lbfgsb", "optimizer.maxiter=2", *TINY]), output_dir=sweep / "0")
    run(_cfg(["concept=structural", "optimizer=cmaes", "optimizer.maxiter=2", "optimizer.popsize=4", *TINY]),
        output_dir=sweep / "1")
    from hydra.errors import InstantiationException

    with pytest.raises(InstantiationException, match="m=-1"):
        run(_cfg(["system.model.m=-1", *TINY]), output_dir=sweep / "2")
    (sweep / "3").mkdir()
    (sweep / "3" / "provenance.json").write_text("{}")  # a job killed before it finished
    rows = gather(sweep)
    status = {Path(r["run_dir"]).name: r["status"] for r in rows}
    assert status == {"0": "completed", "1": "completed", "2": "failed", "3": "incomplete"}
    failed = next(r for r in rows if r["status"] == "failed")
    assert "m=-1" in failed["error"]
    done = [r for r in rows if r["status"] == "completed"]
    assert {r["concept"] for r in done} == {"controller", "structural"}
    assert all(r["psi"] > 0 and r["n_simulations"] > 0 and "param.c" in r for r in done)
    csv_path, md_path = write_gathered(rows, tmp_path)
    assert len(list(csv.DictReader(csv_path.open()))) == 4
    assert md_path.read_text().count("\n") == 2 + 4
    assert tsopt.gather is gather


def test_gather_cli_on_missing_dir(tmp_path):
    from tsopt.studies.tracking.gather import main

    assert main([str(tmp_path / "nope")]) == 2


# -- 3. MLflow against a real local store ----------------------------------------------------
def test_mlflow_tracking_reads_back(tmp_path):
    pytest.importorskip("mlflow")
    pytest.importorskip("sqlalchemy")
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "run"
    run(_cfg(["concept=global", "optimizer=lbfgsb", "optimizer.maxiter=3", "tracking=mlflow",
              f"tracking.uri={uri}", "tracking.experiment=test", "system.model.t_end=4", "progress=false",
              "plot_points=51"]), output_dir=out)
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("test")
    runs = client.search_runs([exp.experiment_id])
    parent = next(r for r in runs if "mlflow.parentRunId" not in r.data.tags)
    child = next(r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id)
    assert child.data.tags["concept"] == "global" and child.info.status == "FINISHED"
    record = json.loads((out / "results.json").read_text())
    assert child.data.metrics["psi"] == pytest.approx(record["runs"][0]["psi"], rel=1e-12)
    hist = client.get_metric_history(child.info.run_id, "psi_best")
    assert [m.step for m in hist] == [h["iteration"] for h in record["runs"][0]["history"]]
    assert child.data.params["opt.c"] == str(record["runs"][0]["params"]["c"])
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert {"results.json", "results.md", "convergence.png", "history.csv"} <= artifacts


# -- 4. launchers: submitit_local exercises the SLURM path on one machine --------------------
def test_submitit_local_sweep(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "tsopt.cli", "-m", "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep}",
           "concept=controller,structural", "optimizer=lbfgsb", "optimizer.maxiter=2", *TINY]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = gather(sweep)
    assert sorted((r["concept"], r["status"]) for r in rows) == [("controller", "completed"), ("structural", "completed")]
    assert {r["overrides"].split()[0] for r in rows} == {"concept=controller", "concept=structural"}


# -- 5. checkpoint and resume: a real signal kills a CMA-ES run part-way -------------------
def test_cmaes_resume_after_kill_equals_uninterrupted(tmp_path):
    args = ["concept=global", "optimizer=cmaes", "optimizer.popsize=6", "optimizer.maxiter=12",
            "optimizer.tolx=1e-12", "optimizer.tolfun=1e-14", "checkpoint_every=1", *TINY,
            "solver.backend=scipy"]  # the slower backend, so that the kill lands part-way
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tsopt.cli", f"hydra.run.dir={killed}", *args]

    def generations_done(data):
        states = next(iter(data["cma"].values()), None)
        return 0 if not states else len(states[0]["history"]) - 1

    generations = kill_when(cmd, tmp_path, killed / "checkpoint.json", generations_done, 4)
    assert not (killed / "results.json").exists() and generations >= 4
    rows = list(csv.DictReader((killed / "history.csv").open()))
    assert len(rows) >= generations  # a valid partial history survives the kill
    resumed = run(_cfg([*args, f"resume={killed}"]))
    fresh = run(_cfg(args), output_dir=tmp_path / "fresh")
    assert resumed["runs"][0]["stop_reason"].startswith("maxiter")
    assert strip_times(resumed) == strip_times(fresh)


def test_lbfgsb_resume_keeps_history(tmp_path):
    args = ["concept=global", "optimizer=lbfgsb", "optimizer.maxiter=3", *TINY]
    first = run(_cfg(args), output_dir=tmp_path)
    again = run(_cfg([*args, "resume=true"]), output_dir=tmp_path)  # finished: reused, not rerun
    assert strip_times(first) == strip_times(again)


# -- 6. bad input: one message naming key, value and what is allowed; no traceback ----------
ERROR_CASES = [
    (["system=foo"], "system/foo"),
    (["optimizer=foo"], "optimizer/foo"),
    (["concept=foo"], "concept/foo"),
    (["system.model.cc=3"], "cc"),
    (["system.model.c.lower=50"], "lower bound 50.0 must be < upper bound 40.0"),
    (["system.model.c.value=50"], "nominal value 50.0 lies outside its bounds"),
    (["system.model.m=0"], "m=0.0 must be a finite number > 0"),
    (["system.model.c.lower=0", "system.model.c.value=20"], "stiffness c must stay > 0"),
    (["solver.rtol=0"], "solver.rtol=0.0 must be a finite number > 0"),
    (["system.model.t_end=-1"], "t_end=-1.0 must be a finite number > 0"),
    (["solver.method=RK99"], "solver.method='RK99'"),
    (["optimizer=cmaes", "optimizer.sigma0=3"], "cmaes.sigma0=3.0 must be in (0, 1]"),
    (["experiment=pendulum_benchmark", "benchmark.concepts=[foo]"], "benchmark.concepts: 'foo' is unknown"),
    (["experiment=tss_stationkeeping", "system.n=0"], "tss: n=0 particles; need n >= 1"),
    (["resume=/nonexistent/run/dir"], "resume=/nonexistent/run/dir: no such run directory"),
    (["checkpoint_every=0"], "checkpoint_every=0 must be an integer >= 1"),
    (["threads=0"], "threads=0 must be an integer >= 1"),
    (["device=tpu"], "device='tpu' is unknown; allowed: cpu, cuda"),
    (["optimizer=cmaes", "optimizer.max_simulations=-1"], "cmaes.max_simulations=-1 must be an integer >= 1"),
    (["experiment=pendulum_benchmark", "benchmark.concepts=[]"], "benchmark.concepts is empty"),
    (["solver.max_steps=0"], "solver.max_steps=0 must be an integer >= 1"),
    (["experiment=tss_stationkeeping", "system.n=100000"], "system.n=100000: the linearization"),
    (["solver.max_wall_s=-1"], "solver.max_wall_s=-1.0 must be a number of seconds > 0, or null"),
    (["experiment=pendulum_benchmark", "benchmark.concepts=[global,global]"], "['global'] given more than once"),
]


@pytest.mark.parametrize("overrides,expected", ERROR_CASES, ids=[" ".join(c[0]) for c in ERROR_CASES])
def test_bad_input_clear_error(tmp_path, overrides, expected, monkeypatch, capsys):
    from tsopt import cli

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", ["tsopt", f"hydra.run.dir={tmp_path}", *TINY, *overrides])
    with pytest.raises(SystemExit) as exit_:
        cli.main()
    assert exit_.value.code not in (0, None)
    err = capsys.readouterr().err
    assert expected in err
    assert "Traceback" not in err
    assert not (tmp_path / "results.json").exists()


# -- 7. divergence is a result, not a crash -------------------------------------------------
def test_cmaes_over_full_bounds_with_failing_designs(monkeypatch):
    # r_min = 0.8 m makes every design with c in ~[12.5, 17.5] N/m fail at once (its compressed
    # start r0 < 0.8 m: r0(c) has its minimum 0.79 m near c = 15 under the literal W_ini), so a
    # wide population always mixes failing and healthy designs.
    system = tsopt.ElasticPendulum(t_end=4.0, r_min=0.8)
    criterion = tsopt.SquaredStateIntegral("theta")
    problem = tsopt.DesignProblem(system, criterion, tsopt.DesignSpace.for_concept(system, "global"), name="global")
    seen = []
    from tsopt.optim import population

    evaluate_many = population.evaluate_many

    def spy(problems, Us):  # what CMA-ES is told
        out = evaluate_many(problems, Us)
        seen.extend(out)
        return out

    monkeypatch.setattr(population, "evaluate_many", spy)
    res = tsopt.CMAES(sigma0=0.5, popsize=10, maxiter=6, seed=2).minimize(problem)
    values = np.concatenate(seen)
    assert np.isfinite(values).all(), "CMA-ES must never see NaN"
    assert res.n_failed > 0 and res.n_failed == int((values >= problem.failure_penalty).sum())
    assert res.failure_reasons == {system.invalid_reason: res.n_failed}
    assert res.feasible and res.psi < problem.failure_penalty


# -- 9. reproducibility ---------------------------------------------------------------------
def test_same_config_and_seed_bit_for_bit(tmp_path):
    args = ["experiment=pendulum_benchmark", *TINY, "benchmark.optimizer_configs.lbfgsb.maxiter=2",
            "benchmark.optimizer_configs.cmaes.maxiter=3", "benchmark.optimizer_configs.cmaes.popsize=4"]
    a = run(_cfg(args), output_dir=tmp_path / "a")
    b = run(_cfg(args), output_dir=tmp_path / "b")
    assert strip_times(a) == strip_times(b)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_writes_failed_json_and_a_resume_hint(tmp_path, sig):
    # what a cluster scheduler (SIGTERM) or Ctrl-C (SIGINT) does to a run: one line, no
    # traceback, exit 128 + N, failed.json saying how to resume, the checkpoint kept
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "tsopt.cli", f"hydra.run.dir={out}", "concept=global", "optimizer=cmaes",
           "optimizer.maxiter=500", "optimizer.tolx=1e-30", "optimizer.tolfun=1e-30", "checkpoint_every=1", *TINY]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not (out / "checkpoint.json").exists():
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before the signal; raise maxiter"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + int(sig)
    assert f"terminated by signal {int(sig)}" in err and f"resume={out}" in err
    assert "Traceback" not in err
    failed = json.loads((out / "failed.json").read_text())
    assert failed["status"] == "failed" and f"resume={out}" in failed["error"]
    assert (out / "checkpoint.json").exists() and not (out / "results.json").exists()
