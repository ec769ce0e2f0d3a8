"""Scripts under experiments/ run with tiny arguments, so that none can rot unnoticed."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra_config import compose_config

import tsopt

ROOT = Path(__file__).resolve().parents[1]


def load(relpath: str):
    spec = importlib.util.spec_from_file_location(Path(relpath).stem, ROOT / relpath)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pendulum_landscape_tiny(tmp_path, capsys):
    load("experiments/pendulum/landscape.py").main(["--n", "3", "--out", str(tmp_path), "--t-end", "5"])
    for name in ("landscape.png", "landscape_readings.png", "landscape.md", "landscape.npz"):
        assert (tmp_path / name).stat().st_size > 0, name
    md = (tmp_path / "landscape.md").read_text()
    assert md.count("## W_ini_reading") == 3 and "| structural | 25.08, 0.387, 1.0 |" in md
    data = np.load(tmp_path / "landscape.npz")
    assert data["literal_compressed_cd_k1"].shape == (3, 3) and len(data["ks"]) == 13
    # psi of the paper's structural design over 5 s, as a separate tight solve gives it
    system = tsopt.ElasticPendulum(t_end=5.0)
    params = {k: torch.tensor([v], dtype=torch.float64) for k, v in dict(c=25.08, d=0.387, k=1.0).items()}
    ref = tsopt.simulate(system, tsopt.SquaredStateIntegral("theta"), params, solver=tsopt.Solver(rtol=1e-11, atol=1e-13)).psi.item()
    assert f"| structural | 25.08, 0.387, 1.0 | {ref:.6g} |" in md


def test_pendulum_landscape_rejects_a_too_small_grid(tmp_path):
    with pytest.raises(SystemExit):
        load("experiments/pendulum/landscape.py").main(["--n", "2", "--out", str(tmp_path)])


def floats(text: str) -> list[float]:
    """The numbers in ``text`` (ints, decimals, exponents; ``nan``/``inf`` included)."""
    return [float(t) for t in re.findall(r"[-+]?(?:\d+\.?\d*(?:e[-+]?\d+)?|nan|inf)", text)]


def test_adjoint_probe_tiny(capsys):
    load("experiments/benchmarks/adjoint_probe.py").main(["--t-end", "0.5"])
    out = capsys.readouterr().out
    assert out.startswith("t_end=0.5 s, nominal design") and "grad err" in out
    rows = ("backprop", "adjoint, adjoint_grid=201 (tsopt default: steps on the grid)",
            "adjoint, adjoint_grid=201, interpolated (before issue 9)", "adjoint, adjoint_grid=21", "adjoint, adjoint_grid=2")
    lines = {line[:62].strip(): line[62:] for line in out.splitlines()}
    for name in rows:
        (err,) = floats(lines[name])
        # dopri8 at rtol 1e-8 vs the rtol 1e-12 reference: a wrong gradient would be off by O(1)
        assert np.isfinite(err) and err < 1e-3, (name, err)


def test_pendulum_accuracy_tiny(capsys):
    mod = load("experiments/benchmarks/pendulum_accuracy.py")
    mod.main(["--t-end", "0.5", "--repeats", "1"])
    out = capsys.readouterr().out
    assert out.startswith("elastic pendulum, t_end=0.5 s")
    assert "== reference: scipy DOP853 rtol=1e-12 atol=1e-14 ==" in out
    cands = list(mod.candidates())
    for design in mod.DESIGNS:
        section = out.split(f"== {design}: errors relative to the reference")[1].split("\n\n")[0]
        rows = {line[:32].strip(): floats(line[32:]) for line in section.splitlines()[3:]}
        assert list(rows) == cands, design
        for cname, nums in rows.items():
            psi_v, psi_f, grad, grad_n, nfev_v, nfev_f = nums[:6]
            assert all(np.isfinite(nums)), (design, cname, nums)
            assert max(psi_v, psi_f, grad_n) < 1e-3 and nfev_v > 0 and nfev_f > 0, (design, cname, nums)
        assert len(next(iter(rows.values()))) == (8 if design == next(iter(mod.DESIGNS)) else 6)
    assert "cheapest (wall time, values + fwd) at least as accurate as the yardstick: " in out
    assert "tsopt.simulate.Solver() default is" in out and "\nend: load average" in out


@pytest.mark.torch_compile  # its dry run of the GPU rows compiles dopri8's steps
def test_pendulum_speed_tiny(capsys):
    load("experiments/benchmarks/pendulum_speed.py").main(["--t-end", "0.5", "--repeats", "1", "--big", "8", "--loop-sample", "2",
                                                           "--device", "cpu", "--device-sizes", "4"])
    out = capsys.readouterr().out
    # the GPU rows' code, dry-run on the CPU: both dopri8 variants, every design solved
    for label in ("eager", "compiled steps"):
        assert re.search(rf"CPU \(dry run of the GPU rows\): dopri8 \({label}\) 4 designs .* psi on cpu, 0 failed", out), out
    assert out.startswith("load average at start") and "\nload average at end" in out
    rows = {line[:46].strip(): line for line in out.splitlines() if " target <= " in line}
    assert list(rows) == ["one forward (values)", "value + gradient (c, d, k), forward sens.",
                          "torchdiffeq dopri8 rtol 1e-8, one forward", "64 designs, values, per design",
                          "8 designs, forward sens., per design"]
    for line in rows.values():
        err_ts, err_ref = (float(v) for v in line.split(":")[1].split()[1:3])
        assert err_ts < 1e-5 and err_ref < 1e-5, line  # every row is as accurate as its reference
    assert "max |psi_batch - psi_solo| = 0.0e+00" in out
    adjoint = re.search(r"adjoint gradient error at rtol 1e-8: (\S+)", out)
    assert adjoint and float(adjoint[1]) < 1e-7

def test_new_constant_tiny(tmp_path):
    """A new mass ratio adds no kernel to the cache the same command filled.

    The cache is the test's own: in the suite's shared one a parallel worker's kernels would count
    as added by the new value (it happened in a full run of the suite under xdist)."""
    rec = load("experiments/benchmarks/new_constant.py").main(
        ["--repeats", "1", "--maxiter", "1", "--cache", str(tmp_path / "kernels"), "--json", str(tmp_path / "r.json")])
    assert rec["kernels_added_by_new_values"] == 0 and rec["new_value_s"] > 0, rec
    assert json.loads((tmp_path / "r.json").read_text())["command"].endswith("optimizer.maxiter=1")


def test_tss_speed_tiny(capsys):
    load("experiments/benchmarks/tss_speed.py").main(
        ["--ns", "3", "4", "--horizon", "10", "--repeats", "3", "--methods", "--deorbit-n", "3", "--deorbit-t-end", "5"])
    out = capsys.readouterr().out
    assert out.startswith("tolerances rtol=1e-08 atol=1e-06; stationkeeping eq. (26)")
    assert re.search(r"n=   3  rhs: tsopt/numpy +\d+ us  tsopt/torch +\d+ us  plain numpy +\d+ us", out)
    assert "rhs growth n=3->4:" in out
    orbit = re.findall(r"n= +(\d+) +10 s: tsopt .* nfev +(\d+) .* payload diff (\S+) m", out)
    assert [n for n, _, _ in orbit] == ["3", "4"], out
    for _, nfev, diff in orbit:  # tsopt's simulate and the plain reference integrate the same model
        assert int(nfev) > 0 and float(diff) < 1e-6, (nfev, diff)
    assert "\ndeorbit case, n = 3, 5 s (one evaluation of an optimization):" in out
    offsets = [float(m) for m in re.findall(r"payload offset vs first (\S+) m", out)]
    assert len(offsets) == 6 and offsets[0] == 0.0 and max(offsets) < 1e-3, offsets
    assert len(re.findall(r"scipy DOP853, batch of +(?:1|16) designs in one solve", out)) == 2


def test_tss_table1_tiny(tmp_path, capsys):
    committed = ROOT / "experiments/tss/table1.json"

    def stamp():  # a rewrite with the same numbers changes the mtime only
        return (committed.stat().st_mtime_ns, committed.read_bytes()) if committed.exists() else None

    before = stamp()
    load("experiments/tss/table1.py").main(["--out", str(tmp_path / "t1")])
    assert stamp() == before, "the committed table1.json was rewritten"
    data = json.loads((tmp_path / "t1" / "table1.json").read_text())
    assert set(data) == {"linearization", "analytic", "fft", "paper", "modi"}
    assert set(data["linearization"]) == {"10", "20", "50"}
    from tsopt.systems.tss import MODE_KEYS

    for n, row in data["linearization"].items():
        assert all(np.isfinite(row[k]) and row[k] > 0 for k in MODE_KEYS), n
        # in-plane libration sqrt(3) times the orbital rate (Table 1), within 2 % for the beaded tether
        assert abs(row["libration_in_plane"] / 3**0.5 - 1) < 0.02, (n, row["libration_in_plane"])
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| mode | Modi et al. | paper | analytic | lin. n=10 | lin. n=20 | lin. n=50 |")
    assert [line.split(" | ")[0] for line in out[2:]] == [f"| {k}" for k in MODE_KEYS]


def test_tss_engine_tiny(capsys):
    rec = load("experiments/benchmarks/tss_engine.py").main(
        ["--repeats", "1", "--n", "3", "--ns", "3", "--t-end", "20", "--batch", "2", "--implicit-t-end", "2"])
    out = capsys.readouterr().out
    single = rec["single"]
    # the compiled and the scipy backend integrate the same model: same psi, same depth to 1e-5 m
    assert abs(single["psi"]["compiled"] / single["psi"]["scipy"] - 1) < 1e-8, single["psi"]
    for backend, err in single["depth_err_vs_tight_m"].items():
        assert err < 1e-5, (backend, err)
    assert set(single["dpsi"]) == {"k1", "k2"} and all(np.isfinite(v) for v in single["dpsi"].values())
    assert [r["n"] for r in rec["scaling"]] == [3] and rec["scaling"][0]["nfev"] > 0
    assert [r["method"] for r in rec["implicit"]] == ["DOP853", "LSODA", "BDF", "Radau", "DOP853 (compiled rhs)",
                                                      "BDF (compiled rhs)", "Radau (compiled rhs)"]
    assert all(r["success"] for r in rec["implicit"])
    for r in rec["implicit"][4:]:  # the implicit methods on the compiled rhs integrate the same model
        assert r["depth_err_m"] < 1e-5, r
    assert rec["scaling"][0]["stiff"]["method"] == "Radau" and rec["scaling"][0]["stiff"]["nfev"] > 0
    assert set(single["value+gradient"]) == {"False", "True"}
    assert "value + gradient (k1, k2)" in out and "Jacobian sparsity" in out and "one thread per direction" in out


def test_tss_scaling_tiny(tmp_path, capsys):
    rec = load("experiments/benchmarks/tss_scaling.py").main(
        ["--ns", "3", "--t-end", "20", "--atols", "1e-4", "--sharp", "1e-11", "1e-12", "--out", str(tmp_path)])
    assert (tmp_path / "tss_scaling.png").stat().st_size > 0
    assert json.loads((tmp_path / "tss_scaling.json").read_text())["provenance"]["git"]["commit"]
    (row,) = rec["rows"]
    dop = row["DOP853"]
    assert row["n"] == 3 and dop["nfev"] > 0
    # no explicit step can pass DOP853's stability boundary on the negative real axis, where
    # |R(z)| = 1 for DOP853's tableau (tsopt's copy of scipy's, tested equal to it)
    from tsopt.integrate.backends.numba import tableau

    def stability(z):
        A, b = tableau.A[:12, :12], tableau.B
        return abs(1 + z * b @ np.linalg.solve(np.eye(12) - z * A, np.ones(12)))

    bound = load("experiments/benchmarks/tss_scaling.py").DOP853_BOUNDARY
    assert stability(-0.999 * bound) < 1 < stability(-1.002 * bound)
    assert 0 < dop["step_x_rate"] < 1.03 * bound, dop
    sp = row["spectrum"]
    assert sp["light_by_kind"]["transversal_in_plane"]["count"] == 3  # one string mode per particle and plane
    assert sp["max_decay_rate"] > 0 and sp["max_light_omega"] > 0
    for m in ("Radau", "BDF"):
        r = row[m]
        assert not r["failed"] and r["steps"] > 0 and r["njev"] > 0 and r["nlu"] > 0, r
        # the implicit methods integrate the same model: same psi and payload depth as DOP853
        assert abs(r["psi"] / dop["psi"] - 1) < 1e-6, (m, r["psi"], dop["psi"])
        assert r["depth_vs_tight_m"] < 1e-5, r
        assert row[f"{m} atol=0.0001"]["steps"] < r["steps"]  # the tolerance on small motions costs steps
    # the yardstick is sharp at n = 3, and the accurate implicit solve is far closer to it
    assert row["reference_spread_m"] < 1e-9 and dop["depth_vs_tight_m"] < 1e-6
    # at n = 3 the depth's response to a longer initial stretch is the model's: ~1:1 and linear in the kick
    moved = row["perturbed_start_change_m"]
    assert 0.5e-9 < moved["1e-09"] < 1e-7 and 300 < moved["1e-06"] / moved["1e-09"] < 3000, moved
    acc = row["Radau rtol=1e-10 atol=1e-08"]
    assert acc["depth_vs_tight_m"] < 0.1 * row["Radau"]["depth_vs_tight_m"] and acc["steps"] > row["Radau"]["steps"]
    sharp = row["sharp_radau"]  # at n = 3 tight Radau solves agree with the yardstick and each other
    assert max(sharp["vs_tight_m"].values()) < 1e-8 and sharp["between_m"]["1e-11 vs 1e-12"] < 1e-8, sharp
    j = row["jacobian"]  # the chain's Jacobian is banded after a reverse Cuthill-McKee ordering
    assert j["n_state"] == 48 and j["nnz"] < j["n_state"] ** 2 / 4 and j["rcm_band_below"] + j["rcm_band_above"] < j["n_state"]
    assert "step x max|Re lambda|" in capsys.readouterr().out
    (tmp_path / "tss_scaling.png").unlink()  # the figure again from the written record, without solving
    load("experiments/benchmarks/tss_scaling.py").main(["--replot", str(tmp_path / "tss_scaling.json"), "--out", str(tmp_path)])
    assert (tmp_path / "tss_scaling.png").stat().st_size > 0
    # the matched-error step count: steps ~ error^-1/2 between (1000, 1e-4) and (100, 1e-2)
    matched = load("experiments/benchmarks/tss_scaling.py").matched_steps
    synthetic = {"Radau": {"steps": 1000, "depth_vs_tight_m": 1e-4}, "Radau atol=0.01": {"steps": 100, "depth_vs_tight_m": 1e-2}}
    assert matched(synthetic, "Radau", 1e-3) == pytest.approx(1000 / 10**0.5, rel=1e-12)
    assert matched(synthetic, "Radau", 1e-6) is None  # not 100x outside the measured errors
    synthetic["Radau atol=0.01"]["depth_vs_tight_m"] = 1e-5  # a looser tolerance that got more accurate
    assert matched(synthetic, "Radau", 1e-4) is None and matched(synthetic, "BDF", 1e-4) is None


def test_tss_longitudinal_scan_tiny(tmp_path):
    rec = load("experiments/tss/longitudinal_scan.py").main(
        ["--out", str(tmp_path), "--n", "3", "--t-end", "20", "--grid", "3", "2", "--variants", "default", "rest"])
    for name in ("scan.json", "scan.md", "scan.png", "scan.pdf"):
        assert (tmp_path / name).stat().st_size > 0, name
    md = (tmp_path / "scan.md").read_text()
    assert md.count("\n| default | equilibrium | 40 | 5 |") == 1 and md.count("\n| rest | rest | 40 | 5 |") == 1
    from tsopt.systems.tss import TetheredSatelliteSystem, TSSEnergyCriterion

    for name, ref in (("default", "equilibrium"), ("rest", "rest")):
        v = rec["variants"][name]
        opt = v["optimum"]
        assert -0.5 <= opt["k1"] <= 10.0 and 0.0 <= opt["k2"] <= 1000.0
        # psi of Table 2's design, recomputed independently of the script
        s = TetheredSatelliteSystem(n=3, t_end=20.0, winch_reference=ref, in_plane_deg=40.0, longitudinal_m=5.0,
                                    **load("experiments/tss/longitudinal_scan.py").MODEL)
        psi = tsopt.simulate(s, TSSEnergyCriterion(), {"k1": torch.tensor(-0.275, dtype=torch.float64),
                                                       "k2": torch.tensor(101.08, dtype=torch.float64)},
                             solver=tsopt.Solver(rtol=1e-10, atol=1e-8)).psi.item()
        assert abs(v["psi_table2"] / psi - 1) < 1e-9
        # L-BFGS-B does at least as well as the best grid point (a 3 x 2 grid of a smooth criterion)
        assert opt["psi"] <= min(min(row) for row in v["psi_grid"]) * (1 + 1e-9)


def test_tss_psi_terms_tiny(tmp_path):
    """psi_terms.py on a tiny tss_longitudinal run: the two terms add up to the run's psi_tight."""
    from tsopt.studies.run import run

    cfg = compose_config(["experiment=tss_longitudinal", "system.n=3", "system.model.t_end=20",
                          "progress=false", "figures=false", "benchmark.optimizers=[lbfgsb]",
                          "benchmark.optimizer_configs.lbfgsb.maxiter=2"])
    record = run(cfg, output_dir=tmp_path)
    load("experiments/tss/psi_terms.py").main([str(tmp_path)])
    rows = [line for line in (tmp_path / "psi_terms.md").read_text().splitlines() if line.startswith("| controller/lbfgsb")]
    (row,) = rows
    kinetic, elastic, psi = floats(row.split("|")[-4])[0], floats(row.split("|")[-3])[0], floats(row.split("|")[-2])[0]
    # three separate solves (the integrand is in the error norm, so each takes its own steps)
    assert kinetic + elastic == pytest.approx(psi, rel=1e-6)
    assert psi == pytest.approx(record["runs"][0]["psi_tight"], rel=1e-6)


def test_solve_overhead_tiny(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the script reads tss_engine.py's model from the checkout it runs in
    rec = load("experiments/benchmarks/solve_overhead.py").main(["--calls", "3", "--split", "--ns", "3", "--json",
                                                                    str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert re.search(r": pendulum one forward \d+\.\d{3} ms \(kernel call \d+\.\d{3} ms, the rest -?\d+\.\d{3} ms\); "
                     r"tether n=3 \d+\.\d{4} s \(nfev \d+\)$", out.strip()), out
    assert 0 < rec["kernel_ms"] and rec["pendulum_ms"] > 0 and rec["tether"][0]["nfev"] > 100
    from tsopt.integrate.backends.numba import dop853
    assert dop853.solve_batch.__name__ == "solve_batch"  # the timing wrapper is gone again
    assert json.loads((tmp_path / "r.json").read_text())["tether"][0]["n"] == 3


@pytest.mark.slow  # compiles the Python error model's pendulum kernel (~10-15 s once per machine)
def test_error_model_tiny(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    script = load("experiments/benchmarks/error_model.py")
    rows = script.main(["--models", "pendulum", "--calls", "2", "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert re.fullmatch(r"pendulum: numpy's error model \d+\.\d{3} ms, Python's \d+\.\d{3} ms, ratio \d+\.\d{3} "
                        r"\(nfev \d+, outputs bit for bit equal\)", out.strip()), out
    assert rows[0]["bit_for_bit"] and rows[0]["nfev"] > 1000 and rows[0]["numpy_ms"] > 0
    assert json.loads((tmp_path / "r.json").read_text())[0]["model"] == "pendulum"
    with pytest.raises(SystemExit):
        script.main(["--models", "pendulumm"])


@pytest.mark.slow  # two fresh processes each compile the pendulum's kernel (~5-10 s each)
def test_compile_time_tiny(tmp_path, capsys):
    script = load("experiments/benchmarks/compile_time.py")
    rows = script.main(["--models", "pendulum", "--modes", "values", "--repeats", "1", "--against", "HEAD",
                        "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert re.fullmatch(r"pendulum values: current \d+\.\d\d s, HEAD \d+\.\d\d s, ratio \d+\.\d\d "
                        r"\(values solve bit for bit equal\)", out.strip()), out
    assert rows[0]["current_s"] > 0.1 and rows[0]["HEAD_s"] > 0.1  # a compilation, not a cache hit
    assert json.loads((tmp_path / "r.json").read_text())[0]["mode"] == "values"
    with pytest.raises(SystemExit):
        script.main(["--against", "no-such-revision", "--repeats", "1"])


def test_pendulum_exhaustive_tiny(tmp_path, capsys):
    script = load("experiments/pendulum/exhaustive.py")
    rows = script.main(["--n", "5", "5", "6", "--out", str(tmp_path)])
    assert [r["concept"] for r in rows] == ["controller", "structural", "global"]
    assert [r["designs"] for r in rows] == [6, 25, 150]
    # the controller and structural optima of this model (experiments/pendulum/README.md), from a 6-point
    # and a 25-point grid: one basin each
    assert rows[0]["psi_star"] == pytest.approx(1.204124, rel=1e-5)
    assert rows[0]["minima"][0]["params"]["k"] == pytest.approx(-1.347, abs=2e-3)
    assert rows[1]["psi_star"] == pytest.approx(0.838637, rel=1e-5)
    md = (tmp_path / "exhaustive.md").read_text()
    assert "--n 5 5 6" in md and "| global | 5 x 5 x 6 (c, d, k) | 150" in md
    assert json.loads((tmp_path / "exhaustive.json").read_text())[2]["grid"] == [5, 5, 6]
    # grid minima: a plateau of failed designs is no minimum; a bowl's lowest point is
    psi = np.array([[3.0, 2.0, 3.0], [2.0, 1.0, 2.0], [1e10, 1e10, 1e10], [1e10, 1e10, 1e10]])
    assert script.grid_minima(psi, 1e10).tolist() == [[1, 1]]
    with pytest.raises(SystemExit, match="at least 3"):
        script.main(["--n", "2", "5", "5", "--out", str(tmp_path)])


def test_multistart_defaults_tiny(capsys):
    rows = load("experiments/optimizers/multistart_defaults.py").main(
        ["--n-starts", "4", "--radii", "0", "0.5", "--seeds", "1", "--t-end", "5"])
    assert [(m["n_starts"], m["cluster_radius"]) for m in rows] == [(4, 0.0), (4, 0.5)]
    # with a radius as wide as the box, a start is dropped once another found a minimum: fewer solves
    assert rows[1]["simulations"][0] <= rows[0]["simulations"][0]
    out = capsys.readouterr().out
    assert re.search(r"^\| 4 \| 0\.5 \| [01]/1 \| \d+ \(\d+-\d+\) \|", out, flags=re.M), out
