"""Issue 22, items 6 and 8 and the launchers: bad input is refused with one line naming the key and
what is allowed, before the work (or the allocation) it would spoil; parallel jobs share the cores.

Each test failed on the code before these checks; what it gave then is noted in its docstring."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.optim import DesignProblem
from tsopt.optim.population import CMAES, DifferentialEvolution
from tsopt.params import DesignSpace
from tsopt.studies.tracking.gather import gather
from tsopt.systems import TunedMassDamper

TMD = ["system=tmd", "concept=structural", "optimizer=lbfgsb", "optimizer.maxiter=1", "progress=false", "figures=false"]
F64 = dict(dtype=torch.float64)


def _cli(monkeypatch, capsys, args) -> tuple[int, str]:
    """``tsopt <args>`` in this process: (exit status, stderr)."""
    from tsopt import cli

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", ["tsopt", *args])
    try:
        cli.main()
    except SystemExit as exit_:
        return exit_.code, capsys.readouterr().err
    return 0, capsys.readouterr().err


def _one_line_error(code: int, err: str, expected: str) -> str:
    """The one ``tsopt: error: ...`` line of a refused run (Hydra's own log lines aside)."""
    assert code == 1, err
    assert "Traceback" not in err and "HYDRA_FULL_ERROR=1 for a complete stack trace" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("tsopt: error:")]
    assert len(lines) == 1, err
    assert expected in lines[0], err
    return lines[0]


def _rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def _tmd_problem() -> DesignProblem:
    system = TunedMassDamper(t_end=4.0)
    return DesignProblem(system, SquaredStateIntegral("x1"), DesignSpace.for_concept(system, "structural"))


# -- item 6: allocations checked against memory, before anything is allocated -------------------------
@pytest.mark.skipif(not Path("/proc/meminfo").exists(), reason="the memory check reads /proc/meminfo")
@pytest.mark.parametrize("case", ["cmaes", "de", "simulate"])
def test_a_population_or_batch_too_big_for_memory_is_refused_before_allocating(case):
    """Before: CMA-ES handed the population to pycma (popsize 1e8: 4 GB RSS after 44 s, no
    generation); here pycma's MemoryError, DE's and simulate's a torch allocation error, none naming
    the key. 10^10 designs need terabytes on any machine: the refusal takes well under a second and
    allocates nothing (a stride-0 tensor stands for simulate's batch)."""
    problem = _tmd_problem()
    t0, rss0 = time.perf_counter(), _rss()
    if case == "simulate":
        batch = {"k_a": torch.tensor([0.05], **F64).expand(10**10)}
        with pytest.raises(ValueError, match=r"simulate: a batch of 10000000000 designs \(params\) needs about .* GiB") as err:
            simulate(problem.system, problem.criterion, batch)
    else:
        opt = CMAES(popsize=10**10, maxiter=1) if case == "cmaes" else DifferentialEvolution(popsize=10**10, maxiter=1)
        with pytest.raises(ValueError, match=rf"{opt.name}\.popsize=10000000000: .* needs about .* GiB") as err:
            opt.minimize(problem)
    assert time.perf_counter() - t0 < 1.0
    assert _rss() - rss0 < 50 * 2**20
    message = str(err.value)
    assert "\n" not in message and "MemAvailable" in message and "allowed" in message


def test_memory_estimate_is_what_a_batched_solve_holds():
    """The estimate grows with the batch, the saved points and the tangent columns (no check
    before: there was no estimate)."""
    from tsopt.integrate.simulation import solve_memory

    system, criterion = TunedMassDamper(), SquaredStateIntegral("x1")
    one = solve_memory(system, criterion, 1000)
    assert solve_memory(system, criterion, 2000) == 2 * one
    assert solve_memory(system, criterion, 1000, t_eval=torch.linspace(0, 1, 200)) > 30 * one
    assert solve_memory(system, criterion, 1000, directions=2) > 2 * one


@pytest.mark.parametrize("args,expected", [
    (["solver.rtol=1"], "solver.rtol=1.0 must be < 0.1"),
    (["solver.rtol=1e300"], "solver.rtol=1e+300 must be < 0.1"),
    (["tight.rtol=0"], "tight.rtol=0.0 must be a finite number > 0"),
    (["tight.rtol=0.5"], "tight.rtol=0.5 must be < 0.1"),
    (["tight.atol=-1"], "tight.atol=-1.0 must be a finite number > 0"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_tolerances_outside_a_sane_range_name_the_key_given(tmp_path, monkeypatch, capsys, args, expected):
    """Before: ``solver.rtol=1`` and ``1e300`` ran and "converged"; ``tight.rtol=0`` was refused as
    ``solver.rtol=0.0`` (build() made the tight settings a Solver)."""
    code, err = _cli(monkeypatch, capsys, [*TMD, f"hydra.run.dir={tmp_path}", *args])
    line = _one_line_error(code, err, expected)
    if args[0].startswith("tight."):
        assert "solver.rtol" not in line
    assert not (tmp_path / "results.json").exists()


def test_the_solver_names_the_key_its_caller_gives():
    with pytest.raises(ValueError, match=r"^tight\.rtol=0\.2 must be < 0\.1"):
        Solver(rtol=0.2, key="tight")
    assert Solver(rtol=1e-8, key="tight") == Solver(rtol=1e-8)  # the key only names it


# -- item 8: one line naming the key, before the work --------------------------------------------------
def test_popsize_one_names_the_key(tmp_path, monkeypatch, capsys):
    """Before: pycma's ``number of weights must be >=2, was 1``, no key."""
    code, err = _cli(monkeypatch, capsys, [*TMD, "optimizer=cmaes", "optimizer.popsize=1", f"hydra.run.dir={tmp_path}"])
    _one_line_error(code, err, "cmaes.popsize=1 must be an integer >= 2")
    with pytest.raises(ValueError, match=r"cmaes\.popsize=1 must be an integer >= 2"):
        CMAES(popsize=1)
    assert CMAES(popsize=2).popsize == 2


def test_plot_points_zero_is_refused_before_the_optimization(tmp_path, monkeypatch, capsys):
    """Before: ``t_eval must be an increasing 1-d sequence of at least 2 times``, after the whole
    optimization had run (history.csv written)."""
    code, err = _cli(monkeypatch, capsys, [*TMD, "figures=true", "plot_points=0", f"hydra.run.dir={tmp_path}"])
    _one_line_error(code, err, "plot_points=0 must be an integer >= 2")
    assert not (tmp_path / "history.csv").exists() and not (tmp_path / "results.json").exists()


def test_batch_sizes_that_differ_name_the_parameters_and_lists_are_taken():
    """Before: torch's ``Attempting to broadcast a dimension of length 2`` (RuntimeError) for 3 vs 2
    values, ``'list' object has no attribute 'shape'`` for a list, ``'float' object ...`` for a
    number, and a dtype error with ``sensitivity="forward"`` for a float32 tensor."""
    system, criterion = TunedMassDamper(t_end=4.0), SquaredStateIntegral("x1")
    with pytest.raises(ValueError, match=r"different batch sizes: k_a has 3 values, c_a has 2 values"):
        simulate(system, criterion, {"k_a": torch.tensor([0.04, 0.05, 0.06], **F64), "c_a": torch.tensor([0.01, 0.02], **F64)})
    with pytest.raises(ValueError, match=r"params\['k_a'\] has batch shape \(2, 2\)"):
        simulate(system, criterion, {"k_a": torch.full((2, 2), 0.05, **F64)})
    with pytest.raises(ValueError, match=r"params\['k_a'\]='soft' is not a number"):
        simulate(system, criterion, {"k_a": "soft"})
    ref = simulate(system, criterion, {"k_a": torch.tensor([0.04, 0.05], **F64)}, sensitivity="forward", wrt=["k_a"])
    for given in ([0.04, 0.05], (0.04, 0.05)):
        tr = simulate(system, criterion, {"k_a": given}, sensitivity="forward", wrt=["k_a"])
        assert torch.equal(tr.psi, ref.psi) and torch.equal(tr.dpsi["k_a"], ref.dpsi["k_a"])
    single = torch.tensor([0.04, 0.05], dtype=torch.float32)  # the values it holds, in float64
    tr = simulate(system, criterion, {"k_a": single}, sensitivity="forward", wrt=["k_a"])
    same = simulate(system, criterion, {"k_a": single.double()}, sensitivity="forward", wrt=["k_a"])
    assert torch.equal(tr.psi, same.psi) and torch.equal(tr.dpsi["k_a"], same.dpsi["k_a"])
    number = simulate(system, criterion, {"k_a": 0.05})
    assert torch.equal(number.psi, simulate(system, criterion, {"k_a": torch.tensor(0.05, **F64)}).psi)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@pytest.mark.parametrize("args", [["device=cuda"], ["device=cuda:0", "experiment=tss_stationkeeping"],
                                  ["device=cuda", "experiment=tss_stationkeeping"]], ids=" ".join)
def test_cuda_without_cuda_is_one_line(tmp_path, monkeypatch, capsys, args):
    """Before: an analysis (``experiment=tss_stationkeeping``) ignored the device and ran on the
    CPU with exit status 0; only optimization runs reached build()'s check."""
    base = ["progress=false", "figures=false"] + ([] if "experiment=tss_stationkeeping" in args else TMD)
    code, err = _cli(monkeypatch, capsys, [*base, f"hydra.run.dir={tmp_path}", *args])
    device = args[0].split("=")[1]
    _one_line_error(code, err, f"device={device} but torch sees no CUDA device; use device=cpu")
    assert not (tmp_path / "results.json").exists()


def _unwritable(tmp_path: Path) -> Path:
    """A directory this process cannot write into: mode 0o500, or for root (which writes anyway)
    the immutable attribute; skip where neither holds."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        (d / "probe").mkdir()
    except OSError:
        return d
    (d / "probe").rmdir()
    d.chmod(0o700)
    if shutil.which("chattr") and subprocess.run(["chattr", "+i", str(d)], capture_output=True).returncode == 0:
        return d
    pytest.skip("cannot make a directory unwritable for this user (root without chattr +i)")


def _writable_again(d: Path) -> None:
    if shutil.which("chattr"):
        subprocess.run(["chattr", "-i", str(d)], capture_output=True)
    d.chmod(0o700)


@pytest.mark.parametrize("where", ["read-only directory", "below a read-only directory", "a regular file",
                                   "below a regular file", "sweep dir a regular file"])
def test_an_unusable_run_directory_is_one_line(tmp_path, monkeypatch, capsys, where):
    """Before: Hydra's traceback (``ValueError: Unable to configure handler 'file'``,
    ``PermissionError``, ``FileExistsError``, ``NotADirectoryError``) while it created the directory
    before calling tsopt."""
    ro = _unwritable(tmp_path) if "read-only" in where else None
    (tmp_path / "file").write_text("")
    key = "hydra.sweep.dir" if "sweep" in where else "hydra.run.dir"
    target = {"read-only directory": ro, "below a read-only directory": (ro or tmp_path) / "run",
              "a regular file": tmp_path / "file", "below a regular file": tmp_path / "file" / "run",
              "sweep dir a regular file": tmp_path / "file"}[where]
    try:
        code, err = _cli(monkeypatch, capsys, [*(["-m"] if "sweep" in where else []), *TMD, f"{key}={target}"])
    finally:
        if ro is not None:
            _writable_again(ro)
    _one_line_error(code, err, f"{key}={target}")
    assert "give a directory" in err
    assert (tmp_path / "file").read_text() == "" and not (tmp_path / "file").is_dir()


def test_resume_dir_writes_into_that_dir_only(tmp_path, monkeypatch, capsys):
    """Before: ``resume=<dir>`` left Hydra's ``outputs/<date>/<time>/`` (``.hydra/`` and a log)
    below the working directory, which tsopt-gather listed as an ``incomplete`` job."""
    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "sweep" / "0"
    code, err = _cli(monkeypatch, capsys, [*TMD, f"hydra.run.dir={run_dir}"])
    assert code == 0, err
    overrides = (run_dir / ".hydra" / "overrides.yaml").read_text()
    code, err = _cli(monkeypatch, capsys, [*TMD, f"resume={run_dir}"])
    assert code == 0, err
    assert not (tmp_path / "outputs").exists()
    assert sorted(p.name for p in (tmp_path / "sweep").iterdir()) == ["0"]
    assert (run_dir / ".hydra" / "overrides.yaml").read_text() == overrides  # the run's own overrides stay
    assert [r["status"] for r in gather(tmp_path / "sweep")] == ["completed"]


# -- launchers: parallel jobs share the cores -----------------------------------------------------------
def test_joblib_sweep_caps_each_jobs_threads(tmp_path):
    """Two jobs on ``n_jobs=2`` workers, each capped at max(1, cores // 2) threads for numba (the
    compiled backend's batches) and torch, whatever the environment says (here: all cores).
    Before: no test of the joblib launcher, and no record of the threads a solve ran on."""
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cap = max(1, cores // 2)
    sweep = tmp_path / "sweep"
    env = {**os.environ, "NUMBA_NUM_THREADS": str(cores), "OMP_NUM_THREADS": str(cores)}
    cmd = [sys.executable, "-m", "tsopt.cli", "-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
           f"hydra.sweep.dir={sweep}", *TMD, "start.kind=random", "start.seed=1,2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = gather(sweep)
    assert sorted((r["overrides"].split()[-1], r["status"]) for r in rows) == [
        ("start.seed=1", "completed"), ("start.seed=2", "completed")]
    for job in ("0", "1"):
        record = json.loads((sweep / job / "results.json").read_text())
        paths = record["runs"][0]["paths"]
        assert paths and {p["backend"] for p in paths} == {"numba"}
        assert {p["threads"] for p in paths} == {cap}, paths
        assert json.loads((sweep / job / "provenance.json").read_text())["torch_threads"] == cap
