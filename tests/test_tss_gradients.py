"""experiments/benchmarks/tss_gradients.py with tiny arguments: every method's gradient of the
tether's longitudinal criterion agrees with finite differences, and the table has every row."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments/benchmarks/tss_gradients.py"
METHODS = ("forward", "forward-free", "forward-complex", "fd", "adjoint", "backprop")
#: n = 3 beads over 10 s at rtol 1e-10: the exact methods agree with the yardsticks to 1e-9..3e-7
#: (measured: forward 7e-8, adjoint 7e-8, backprop 2.3e-7 against the fd reference); the library's
#: fd (fd_step 1e-6 scaled, 1.05e-5 in k1) to 1.5e-6. A wrong gradient is off by far more.
TOL = {"forward": 1e-6, "forward-free": 1e-6, "forward-complex": 1e-6, "adjoint": 1e-6, "backprop": 1e-6, "fd": 1e-5}


def load():
    spec = importlib.util.spec_from_file_location("tss_gradients", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_script(tmp_path, args: list[str]) -> tuple[dict, str]:
    """The script in a fresh interpreter: it forks a child per measurement, and forking a process
    that has run numba's parallel kernels (as the test session has) is not safe."""
    out_json = tmp_path / "table.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(SCRIPT), *args, "--json", str(out_json)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(out_json.read_text()), proc.stdout


def test_tss_gradients_tiny(tmp_path):
    data, out = run_script(tmp_path, ["--n", "3", "--horizons", "10", "--short", "1", "2", "--adjoint-study", "0.5",
                                      "--repeats", "1"])
    rows = {(r["method"], r["backend"]): r for r in data["rows"]}
    expected = [("values", "compiled"), ("values", "torchdiffeq"), ("forward", "compiled"), ("forward-free", "compiled"),
                ("forward-complex", "compiled"), ("fd", "compiled"), ("adjoint", "torchdiffeq"), ("backprop", "torchdiffeq")]
    assert list(rows) == expected and len(data["rows"]) == len(expected)
    for key, r in rows.items():
        assert r["status"] == "ok" and r["horizon_s"] == 10.0, (key, r["status"])
        assert r["time_s"] > 0 and r["mem_mb"] is not None, key
    # the yardsticks agree with each other; the fd reference's own error estimate is small
    ref = data["references"]["10"]
    assert max(ref["fd_ref"]["err_est"]) < 1e-6, ref["fd_ref"]
    assert load().rel_err(ref["forward_tight"]["grad"], ref["fd_ref"]["grad"]) < 1e-6
    for method in METHODS:
        r = next(r for r in data["rows"] if r["method"] == method)
        assert r["err_fd"] < TOL[method] and r["err_fwd"] < TOL[method], (method, r["err_fd"], r["err_fwd"])
        assert r["ratio"] > 0
    # d psi / d k1 < 0 and d psi / d k2 < 0 at the start design over 10 s (both methods' sign agrees)
    assert all(g < 0 for g in ref["forward_tight"]["grad"])
    # backprop keeps the graph of every evaluation: memory grows with the evaluations
    growth = data["backprop_growth"]
    assert growth["rhs_calls"][1] > growth["rhs_calls"][0] and growth["mb_per_eval"] > 0
    # the adjoint on the grid it steps on is accurate; read off the dense output it is not
    stepped, interpolated = data["adjoint_study"]
    assert stepped["status"] == interpolated["status"] == "ok"
    assert stepped["err_fwd"] < 1e-6 < interpolated["err_fwd"], (stepped["err_fwd"], interpolated["err_fwd"])
    # the printed markdown table has a line per row, in order
    lines = [line for line in out.splitlines() if line.startswith("| 10 |")]
    assert [tuple(c.strip() for c in line.split("|")[2:4]) for line in lines] == expected


def test_tss_gradients_memory_guard_refuses(tmp_path):
    result, out = run_script(tmp_path, ["--n", "3", "--horizons", "10", "--methods", "backprop", "--short", "1", "2",
                                        "--max-memory-gb", "1e-4", "--repeats", "1"])
    (row,) = [r for r in result["rows"] if r["method"] == "backprop"]
    assert row["status"].startswith("not run (memory guard): extrapolated peak") and row["extrapolated"]
    assert "grad" not in row and row["mem_mb"] > 0
    assert result["backprop_growth"] is None and "backprop growth run at 1 s refused" in out
    assert "| 10 | backprop | torchdiffeq | - | - |" in out
