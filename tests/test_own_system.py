"""README, "Your own system": a model, a criterion and a config outside the package
(experiments/own_system/), run by the README's own commands, on the compiled path."""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import tsopt
from tsopt.dynamics.base import namespace
from tsopt.integrate.backends.numba import kernels

ROOT = Path(__file__).resolve().parents[1]
OWN = ROOT / "experiments" / "own_system"
SECTION = (ROOT / "README.md").read_text().split("\n## Your own system\n")[1].split("\n## ")[0]
TINY = ["optimizer.maxiter=2", "system.model.t_end=5", "figures=false", "progress=false"]


def _tsopt() -> list[str]:
    script = Path(sys.executable).with_name("tsopt")
    return [str(script)] if script.exists() else [sys.executable, "-m", "tsopt.cli"]


def _readme_command() -> tuple[dict[str, str], list[str]]:
    """The README's command line: its environment assignments and its arguments after ``tsopt``."""
    (line,) = re.findall(r"^PYTHONPATH=\S+ tsopt .*$", SECTION, flags=re.M)
    words = shlex.split(line)
    env = dict(w.split("=", 1) for w in words[: words.index("tsopt")])
    return env, words[words.index("tsopt") + 1:]


def _run_cli(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([*_tsopt(), *args], capture_output=True, text=True, timeout=600, cwd=ROOT,
                          env={**os.environ, **env, "HYDRA_FULL_ERROR": "0"})


@pytest.fixture(scope="module")
def my_system():
    sys.path.insert(0, str(OWN))
    try:
        import my_system

        yield my_system
    finally:
        sys.path.remove(str(OWN))


def test_the_readme_command_line_runs_on_the_compiled_path(tmp_path):
    env, args = _readme_command()
    assert env == {"PYTHONPATH": "experiments/own_system"}
    assert "hydra.searchpath=[file://experiments/own_system/conf]" in args and "system=duffing" in args
    proc = _run_cli([*args, *TINY, f"hydra.run.dir={tmp_path}"], env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads((tmp_path / "results.json").read_text())
    (run,) = record["runs"]
    assert run["concept"] == "global" and run["optimizer"] == "lbfgsb" and set(run["params"]) == {"c", "g"}
    assert run["psi"] < run["psi_initial"] and run["n_failed"] == 0
    assert run["paths"], "no path recorded"
    for path in run["paths"]:  # every solve of the run: the compiled DOP853 kernel, forward tangents generated
        assert (path["backend"], path["kernel"], path["gradient"], path["note"]) == ("numba", "dop853", "forward", ""), path
        assert path["tangents"] and path["solves"] >= 1, path
    assert sum(p["solves"] for p in run["paths"]) == run["n_simulations"]
    config = (tmp_path / "config.yaml").read_text()
    assert "_target_: my_system.DuffingOscillator" in config and "t_end: 5" in config


def test_a_misspelled_key_is_refused_without_a_schema(tmp_path):
    env, args = _readme_command()
    proc = _run_cli([*args, "system.model.cc=3", f"hydra.run.dir={tmp_path}"], env)
    assert proc.returncode != 0 and "Key 'cc' is not in struct" in proc.stderr, proc.stderr[-2000:]
    proc = _run_cli([*args, "+system.model.cc=3", f"hydra.run.dir={tmp_path}"], env)
    assert proc.returncode == 1 and "got an unexpected keyword argument 'cc'" in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "results.json").exists()


def test_the_readme_python_example_is_optimize_py_and_runs():
    code = (OWN / "optimize.py").read_text()
    assert f"```python\n{code}```" in SECTION, "README's Python block differs from experiments/own_system/optimize.py"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # found without it: the script's own directory
    proc = subprocess.run([sys.executable, str(OWN / "optimize.py")], capture_output=True, text=True, timeout=600,
                          cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("SolvePath(backend='numba'") and "note=''" in lines[0], lines[0]
    psi = {}
    for line in lines[1:]:
        m = re.match(r"(\w+) \{.*\} psi ([\d.]+) -> ([\d.]+) numba$", line)
        assert m, line
        psi[m[1]] = float(m[3])
        assert float(m[3]) < float(m[2])
    assert list(psi) == ["controller", "structural", "global"]
    assert psi["global"] < psi["structural"] < psi["controller"]  # the paper's ordering of the concepts


def test_python_api_with_tiny_budgets_on_the_compiled_path(my_system):
    system = my_system.DuffingOscillator(t_end=5.0)
    criterion = my_system.VibrationAndEffort(weight=0.1)
    space = tsopt.DesignSpace.for_concept(system, "global")
    assert space.names == ["c", "g"]
    assert {n: p.group for n, p in space.all.items()} == {"c": "structural", "g": "control"}
    problem = tsopt.DesignProblem(system, criterion, space, name="global")
    result = tsopt.LBFGSB(maxiter=2).minimize(problem)
    assert result.psi < result.psi_initial
    assert result.paths and all(p["backend"] == "numba" and p["kernel"] == "dop853" for p in result.paths), result.paths
    tr = tsopt.simulate(system, criterion, sensitivity="forward")
    assert tr.path.backend == "numba" and tr.path.note == ""
    # the forward sensitivities of the compiled path against central differences of plain solves
    h = 1e-5
    for name in ("c", "g"):
        v = getattr(system, name).item()
        up, down = (tsopt.simulate(system, criterion, {name: torch.tensor(v + s, dtype=torch.float64)}).psi.item() for s in (h, -h))
        assert tr.dpsi[name].item() == pytest.approx((up - down) / (2 * h), rel=1e-5), name


def test_constants_are_run_time_inputs_and_attributes_compile(my_system):
    """A new value of a constant (a new model, or one per design) loads no new kernel; the
    criterion's weight, an attribute, is baked into its kernel. Counted, not timed."""
    criterion = my_system.VibrationAndEffort(weight=0.1)
    base = tsopt.simulate(my_system.DuffingOscillator(t_end=5.0), criterion)
    before = set(kernels.loaded())
    other = tsopt.simulate(my_system.DuffingOscillator(t_end=5.0, alpha=2.0, k=1.5, m=0.8, x0=0.7), criterion)
    batch = tsopt.simulate(my_system.DuffingOscillator(t_end=5.0), criterion, {"alpha": torch.tensor([0.5, 2.0], dtype=torch.float64)})
    assert set(kernels.loaded()) == before and other.path.backend == batch.path.backend == "numba"
    assert other.psi.item() != base.psi.item()
    assert batch.psi[0].item() == base.psi.item()  # the member with the model's own alpha: bit for bit
    tsopt.simulate(my_system.DuffingOscillator(t_end=5.0), my_system.VibrationAndEffort(weight=0.2))
    assert len(set(kernels.loaded()) - before) == 1


def test_a_division_by_zero_in_the_compiled_model_fails_that_member_not_the_batch(my_system):
    """``m = 0`` divides by zero in the Duffing's acceleration: on the compiled path that member
    fails as non-finite with its reason (numpy's error model), the others run; before, numba's
    Python error model raised ZeroDivisionError out of the whole batch. The complex-step tangents
    (numba's complex division raises under any error model) fail that member too."""
    system = my_system.DuffingOscillator(t_end=5.0)
    criterion = my_system.VibrationAndEffort(weight=0.1)  # the kernel of the tests above: nothing new compiles
    tr = tsopt.simulate(system, criterion, {"m": torch.tensor([1.0, 0.0, 0.8], dtype=torch.float64)})
    assert tr.path.backend == "numba"
    assert tr.failed.tolist() == [False, True, False]
    assert "non-finite" in tr.reasons[1] and tr.reasons[0] == tr.reasons[2] == ""
    assert math.isnan(tr.psi[1].item())
    assert tr.psi[0].item() == tsopt.simulate(system, criterion).psi.item()  # the healthy members as solo
    m = {"m": torch.tensor([1.0, 0.0, 0.8], dtype=torch.float64)}
    # numba's complex division raises under any error model: the complex-step tangents solve the
    # members again one by one, and only the one that raised fails (before: ZeroDivisionError)
    jvp, cstep = (tsopt.simulate(system, criterion, m, sensitivity="forward", solver=tsopt.Solver(tangents=tangents))
                  for tangents in ("symbolic", "complex"))
    assert cstep.path.tangents == "complex" and cstep.failed.tolist() == jvp.failed.tolist() == [False, True, False]
    assert "division by zero" in cstep.reasons[1] and cstep.reasons[0] == cstep.reasons[2] == ""
    for name in ("c", "g"):
        healthy = cstep.dpsi[name][[0, 2]]
        assert torch.allclose(healthy, jvp.dpsi[name][[0, 2]], rtol=1e-8, atol=0.0), name
    scipy = tsopt.simulate(system, criterion, m, solver=tsopt.Solver(backend="scipy", rtol=1e-6, atol=1e-8))
    assert scipy.failed.tolist() == [False, True, False], scipy.reasons  # members solved alone there too
    # torchdiffeq integrates the batch as one system: its steps fail for every member, each with the reason
    torch_path = tsopt.simulate(system, criterion, m, solver=tsopt.Solver(backend="torchdiffeq", method="dopri5"))
    assert torch_path.failed.all() and all("torchdiffeq dopri5 failed" in r for r in torch_path.reasons)


def test_a_model_that_breaks_a_rule_runs_on_scipy_and_says_why(my_system):
    class Branchy(my_system.DuffingOscillator):
        def rhs(self, t, x, p):
            if (x[..., 0] > 10.0).any():  # a Python `if` on a state value
                raise RuntimeError("far away")
            return super().rhs(t, x, p)

    class Absolute(my_system.DuffingOscillator):
        def rhs(self, t, x, p):
            return namespace(x).stack([x[..., 1], -abs(x[..., 0]) * x[..., 0]], axis=-1)

    criterion = my_system.VibrationAndEffort()
    compiled = tsopt.simulate(my_system.DuffingOscillator(t_end=5.0), criterion)
    tr = tsopt.simulate(Branchy(t_end=5.0), criterion)
    assert tr.path.backend == "scipy" and "branches in Python on a state or parameter value" in tr.path.note
    assert np.isclose(tr.psi.item(), compiled.psi.item(), rtol=1e-8)  # the same model, on the other backend
    tr = tsopt.simulate(Absolute(t_end=5.0), criterion)
    assert tr.path.backend == "scipy" and "abs() is not complex-analytic" in tr.path.note
