"""Issue 10: runs that cannot lie or be hijacked. A resume checks the config it continues,
checkpoints are data (a planted pickle never runs), a run directory has one owner and one
verdict, the history is cut back to the checkpoint, tracking is an observer.

Concurrency cases use real processes."""

from __future__ import annotations

import csv
import json
import os
import pickle
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_module

import tsopt
from tsopt.config import register_configs
from tsopt.optim import population
from tsopt.studies.run import run
from tsopt.studies.rundir import RunDirError

TINY = ["system.model.t_end=4", "progress=false", "figures=false"]
LBFGS = ["concept=global", "optimizer=lbfgsb", "optimizer.maxiter=2", *TINY]
CMA = ["concept=global", "optimizer=cmaes", "optimizer.popsize=4", "optimizer.maxiter=8", "checkpoint_every=2", *TINY]
BENCH = ["experiment=pendulum_benchmark", "benchmark.concepts=[controller]", "benchmark.optimizers=[lbfgsb]",
         "benchmark.optimizer_configs.lbfgsb.maxiter=2", *TINY]


def _cfg(overrides):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        return compose("config", overrides=overrides)


def _cli(monkeypatch, capsys, args) -> tuple[int, str]:
    """``tsopt <args>`` in this process: (exit status, stderr)."""
    from tsopt import cli

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", ["tsopt", *args])
    with pytest.raises(SystemExit) as exit_:
        cli.main()
    return exit_.value.code, capsys.readouterr().err


def _snapshot(d: Path) -> dict[str, bytes]:
    """The run's files (not Hydra's own: .hydra/, the job log it opens before tsopt starts)."""
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())
            if p.is_file() and p.name != ".lock" and p.suffix != ".log"}


def _history(d: Path) -> list[dict]:
    return list(csv.DictReader((d / "history.csv").open()))


# -- 1. resume checks the config it continues --------------------------------------------------
def test_resume_with_another_config_is_refused_naming_the_keys(tmp_path, monkeypatch, capsys):
    run(_cfg(LBFGS), output_dir=tmp_path)
    before = _snapshot(tmp_path)
    code, err = _cli(monkeypatch, capsys, [f"hydra.run.dir={tmp_path}", *LBFGS, "system.model.m=2",
                                           "optimizer.maxiter=3", f"resume={tmp_path}"])
    assert code == 1 and "Traceback" not in err
    line = next(x for x in err.splitlines() if x.startswith("tsopt: error"))
    assert "another config" in line and "system.model.m (1.0 there, 2.0 here)" in line
    assert "optimizer.maxiter (2 there, 3 here)" in line
    assert _snapshot(tmp_path) == before, "a refused resume leaves the directory as it was"
    # what may differ: how the run reports, not what it computes
    run(_cfg([*LBFGS, "resume=true", "progress=true", "checkpoint_every=3"]), output_dir=tmp_path)


def test_benchmark_and_single_run_cannot_resume_each_other(tmp_path):
    bench, single = tmp_path / "bench", tmp_path / "single"
    run(_cfg(BENCH), output_dir=bench)
    run(_cfg(["concept=controller", *LBFGS[1:]]), output_dir=single)
    kept = {d: (d / "results.json").read_bytes() for d in (bench, single)}
    with pytest.raises(RunDirError, match=r"benchmark \(\{\.\.\.\} there, null here\)"):
        run(_cfg(["concept=controller", *LBFGS[1:], f"resume={bench}"]))
    with pytest.raises(RunDirError, match=r"benchmark \(null there, \{\.\.\.\} here\)"):
        run(_cfg([*BENCH, f"resume={single}"]))
    assert {d: (d / "results.json").read_bytes() for d in (bench, single)} == kept
    assert len(json.loads(kept[bench])["runs"]) == 1 and not (bench / "failed.json").exists()


# -- 2. checkpoints are data: loading one runs no code ----------------------------------------
class _Planted:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_planted_pickle_checkpoint_is_never_unpickled(tmp_path, monkeypatch, capsys):
    marker = tmp_path / "pwned"
    victim = tmp_path / "run"
    victim.mkdir()
    (victim / "checkpoint.pkl").write_bytes(pickle.dumps(_Planted(marker)))
    code, err = _cli(monkeypatch, capsys, [f"hydra.run.dir={victim}", *LBFGS, f"resume={victim}"])
    assert not marker.exists(), "the pickle in the run directory was executed"
    assert code == 1 and "Traceback" not in err
    assert "checkpoint.pkl is a pickle and is not loaded" in err
    assert not (victim / "results.json").exists()


@pytest.mark.parametrize("content", [b"\x80\x04\x95garbage", b'{"format": "tsopt-checkpoint", "version": 1}',
                                     b"null", b'{"format": "tsopt-checkpoint", "ver'],
                         ids=["pickle-bytes", "missing-keys", "null", "truncated"])
def test_a_bad_json_checkpoint_is_refused(tmp_path, content):
    (tmp_path / "checkpoint.json").write_bytes(content)
    with pytest.raises(RunDirError, match="is not a tsopt checkpoint"):
        run(_cfg([*LBFGS, f"resume={tmp_path}"]))
    assert (tmp_path / "checkpoint.json").read_bytes() == content


def test_cmaes_state_is_json_and_replays_bit_for_bit():
    system = tsopt.ElasticPendulum(t_end=4.0)
    problem = tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("theta"),
                                  tsopt.DesignSpace.for_concept(system, "global"), name="global")
    opt = tsopt.CMAES(popsize=4, maxiter=7, seed=3, checkpoint_every=3)
    states = []
    whole = opt.minimize(problem, checkpoint=lambda s: states.append(json.dumps(s)))
    state = json.loads(states[0])  # after generation 3, through JSON text
    assert "es" not in state and len(state["fitness"]) == 3
    resumed = opt.minimize(problem, resume=state)
    a, b = whole.to_dict(), resumed.to_dict()
    for r in (a, b):
        r.pop("wall_s")
        for h in r["history"]:
            h.pop("elapsed_s")
    assert a == b
    state["fitness"][0][0] += 1.0  # a state that is not what pycma was told
    with pytest.raises(ValueError, match="does not replay"):
        opt.minimize(problem, resume=state)


# -- 3. one owner, one verdict, an honest history ---------------------------------------------
def test_a_second_run_into_a_busy_directory_is_refused(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    # another process runs into out (slowly: the scipy backend, a 100 s horizon)
    first = subprocess.Popen([sys.executable, "-m", "tsopt.cli", f"hydra.run.dir={out}", "concept=global",
                              "optimizer=cmaes", "optimizer.maxiter=500", "optimizer.tolx=1e-30",
                              "optimizer.tolfun=1e-30", "checkpoint_every=1", "progress=false", "figures=false",
                              "solver.backend=scipy"],
                             cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and first.poll() is None and not (out / "history.csv").exists():
            time.sleep(0.05)  # history.csv: written once the first run owns the directory
        assert first.poll() is None, "the first run ended early; raise its maxiter"
        code, err = _cli(monkeypatch, capsys, [f"hydra.run.dir={out}", *LBFGS])  # this process: the second run
        assert first.poll() is None, "the first run must still be running"
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    assert code == 1 and "Traceback" not in err
    assert f"run directory {out} is in use by another tsopt process (pid {first.pid})" in err
    assert not (out / "results.json").exists() and not (out / "failed.json").exists()
    assert {r["optimizer"] for r in _history(out)} <= {"cmaes"}, "the second run wrote no history rows"


def test_a_completed_directory_is_refused_unless_overwrite(tmp_path, monkeypatch, capsys):
    run(_cfg(LBFGS), output_dir=tmp_path)
    before = _snapshot(tmp_path)
    code, err = _cli(monkeypatch, capsys, [f"hydra.run.dir={tmp_path}", *LBFGS, "optimizer.maxiter=3"])
    assert code == 1 and "already holds a completed run (results.json); pass overwrite=true" in err
    assert _snapshot(tmp_path) == before
    record = run(_cfg([*LBFGS, "optimizer.maxiter=3", "overwrite=true"]), output_dir=tmp_path)
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(json.dumps(record))
    assert len(_history(tmp_path)) == len(record["runs"][0]["history"])


def test_a_failed_rerun_never_leaves_results_beside_failed(tmp_path):
    from hydra.errors import InstantiationException

    from tsopt.studies.tracking.gather import gather

    run(_cfg(LBFGS), output_dir=tmp_path)
    with pytest.raises(RunDirError, match="overwrite=true"):  # refused: nothing changes
        run(_cfg([*LBFGS, "system.model.m=-1"]), output_dir=tmp_path)
    assert (tmp_path / "results.json").exists() and not (tmp_path / "failed.json").exists()
    with pytest.raises(InstantiationException, match="m=-1"):  # replaced, then failed
        run(_cfg([*LBFGS, "system.model.m=-1", "overwrite=true"]), output_dir=tmp_path)
    assert (tmp_path / "failed.json").exists() and not (tmp_path / "results.json").exists()
    assert [r["status"] for r in gather(tmp_path)] == ["failed"]


class _Killed(BaseException):
    pass


def _interrupted_cma_run(out: Path, monkeypatch, at: int = 5) -> None:
    """A CMA-ES run (checkpoint every 2 generations) that dies after generation ``at``."""
    tell = population.CMAESRun.tell

    def dying(self, X, psi):
        tell(self, X, psi)
        if self.es.countiter == at:
            raise _Killed()

    with monkeypatch.context() as m:
        m.setattr(population.CMAESRun, "tell", dying)
        with pytest.raises(_Killed):
            run(_cfg(CMA), output_dir=out)
    assert len(_history(out)) == at + 1  # generations 0..at; the checkpoint holds 0..4


def test_resume_cuts_the_history_back_to_the_checkpoint(tmp_path, monkeypatch):
    _interrupted_cma_run(tmp_path / "a", monkeypatch)
    resumed = run(_cfg([*CMA, "resume=true"]), output_dir=tmp_path / "a")
    fresh = run(_cfg(CMA), output_dir=tmp_path / "b")

    def rows(d):
        return [{k: v for k, v in r.items() if k != "elapsed_s"} for r in _history(d)]

    iterations = [int(r["iteration"]) for r in _history(tmp_path / "a")]
    assert iterations == list(range(len(iterations))), "no generation twice"
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    assert len(iterations) == len(resumed["runs"][0]["history"])
    assert resumed["runs"][0]["psi"] == fresh["runs"][0]["psi"]


def test_a_corrupted_history_is_refused_not_appended_to(tmp_path, monkeypatch):
    _interrupted_cma_run(tmp_path, monkeypatch)
    lines = (tmp_path / "history.csv").read_text().splitlines(keepends=True)
    lines.insert(2, 'global,cmaes,"1,4\n')  # an open quote: what followed would land inside one field
    corrupted = "".join(lines)
    (tmp_path / "history.csv").write_text(corrupted)
    with pytest.raises(RunDirError, match="history.csv is corrupted"):
        run(_cfg([*CMA, "resume=true"]), output_dir=tmp_path)
    assert (tmp_path / "history.csv").read_text() == corrupted
    (tmp_path / "history.csv").unlink()  # what the message says to do: rebuilt from the checkpoint
    resumed = run(_cfg([*CMA, "resume=true"]), output_dir=tmp_path)
    assert len(_history(tmp_path)) == len(resumed["runs"][0]["history"])


# -- 5. tracking is an observer ------------------------------------------------------------
def _mlflow():
    pytest.importorskip("mlflow")
    pytest.importorskip("sqlalchemy")


def test_an_unreachable_tracking_server_costs_seconds_not_the_run(tmp_path, caplog):
    _mlflow()

    def hung(signum, frame):
        raise TimeoutError("the run waited 60 s for an unreachable tracking server")

    out = tmp_path / "run"
    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        t0 = time.time()
        run(_cfg([*LBFGS, "tracking=mlflow", "tracking.uri=http://127.0.0.1:9"]), output_dir=out)
        assert time.time() - t0 < 30
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert "tracking.uri=http://127.0.0.1:9 is unreachable" in caplog.text
    assert (out / "results.json").exists() and (out / "history.csv").exists()


_JOB = """
import sys
import mlflow.tracking  # imported before the start signal, as a job would have by then
from tsopt.studies.tracking.mlflow import MLflowTracker
print("ready", flush=True)
sys.stdin.readline()  # the start signal: both jobs create the schema at the same moment
t = MLflowTracker(uri=sys.argv[1], experiment="sweep")
t.start_study("job", {"a": 1}, ".")
t.end_study(".", "FINISHED")
"""


def test_parallel_jobs_on_a_fresh_store_all_track(tmp_path):
    _mlflow()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    jobs = [subprocess.Popen([sys.executable, "-c", _JOB, uri], cwd=tmp_path, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for job in jobs:  # both imported
        assert job.stdout.readline() == "ready\n", job.communicate(timeout=120)[1][-800:]
    for job in jobs:
        job.stdin.write("go\n")
        job.stdin.flush()
    errors = [job.communicate(timeout=120)[1] for job in jobs]
    assert [job.returncode for job in jobs] == [0, 0], "\n".join(e[-800:] for e in errors)
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("sweep").experiment_id])
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FINISHED"}


_HOLD = """
import sqlite3, sys, time
con = sqlite3.connect(sys.argv[1], isolation_level=None)
con.execute("BEGIN EXCLUSIVE")
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
con.execute("COMMIT")
"""


@pytest.mark.slow  # MLflow itself waits 20 s (PRAGMA busy_timeout) before "database is locked"
def test_a_locked_store_is_waited_for(tmp_path):
    _mlflow()
    from mlflow.tracking import MlflowClient

    from tsopt.studies.tracking.mlflow import MLflowTracker

    db = tmp_path / "mlflow.db"
    uri = f"sqlite:///{db}"
    MLflowTracker(uri=uri, experiment="locked")  # the store exists; now another process holds it
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(db), "24"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        out = tmp_path / "run"
        run(_cfg([*LBFGS, "tracking=mlflow", f"tracking.uri={uri}", "tracking.experiment=locked"]), output_dir=out)
    finally:
        holder.wait(timeout=60)
    assert (out / "results.json").exists()
    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("locked").experiment_id])
    assert sorted(r.info.status for r in runs) == ["FINISHED", "FINISHED"]  # the study and its run
    assert sqlite3.connect(db).execute("select count(*) from metrics").fetchone()[0] > 0
    assert np.isfinite(json.loads((out / "results.json").read_text())["runs"][0]["psi"])


def test_locked_store_calls_are_retried_with_backoff():
    from tsopt.studies.tracking.mlflow import _Retrying

    class Flaky:
        calls = 0

        def log_metric(self, *args):
            Flaky.calls += 1
            if Flaky.calls < 4:
                raise RuntimeError("(sqlite3.OperationalError) database is locked")
            return "logged"

        def get_run(self, *args):
            raise RuntimeError("no such run")

    client = _Retrying(Flaky(), budget_s=5.0)
    assert client.log_metric("r", "psi", 1.0) == "logged" and Flaky.calls == 4
    with pytest.raises(RuntimeError, match="no such run"):  # other errors are not retried
        client.get_run("r")
    with pytest.raises(RuntimeError, match="database is locked"):  # nor past the budget
        Flaky.calls = -1000
        _Retrying(Flaky(), budget_s=0.2).log_metric("r", "psi", 1.0)


def test_a_tracker_that_breaks_mid_run_is_a_warning(tmp_path, caplog):
    from tsopt.studies.tracking.records import AbstractTracker, ObservedTracker

    class Broken(AbstractTracker):
        def start_study(self, name, config, output_dir):
            pass

        def start_run(self, concept, optimizer, params):
            pass

        def log_iteration(self, concept, optimizer, entry):
            raise RuntimeError("database is locked")

        def end_run(self, concept, optimizer, result):
            raise AssertionError("tracking must stop after its first failure")

        def end_study(self, output_dir, status):
            raise AssertionError("tracking must stop after its first failure")

    tracker = ObservedTracker(Broken)
    tracker.start_study("s", {}, tmp_path)
    tracker.log_iteration("global", "lbfgsb", {"iteration": 0})
    tracker.end_run("global", "lbfgsb", {})
    tracker.end_study(tmp_path, "FINISHED")
    assert "log_iteration failed (RuntimeError: database is locked)" in caplog.text
    assert ObservedTracker(lambda: 1 / 0).inner is None  # failing to build is a warning too
