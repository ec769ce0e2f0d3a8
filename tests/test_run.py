"""run(cfg): smoke runs of the benchmark and single runs with tiny budgets; the full one is slow."""

from __future__ import annotations

import json

import pytest
import torch
from hydra import compose, initialize_config_module
from readme_promises import assert_readme_outputs

import tsopt
from tsopt.config import register_configs
from tsopt.studies.run import run

TINY = [
    "system.model.t_end=4",
    "benchmark.optimizer_configs.lbfgsb.maxiter=2",
    "benchmark.optimizer_configs.cmaes.maxiter=2",
    "benchmark.optimizer_configs.cmaes.popsize=4",
    "plot_points=101",
    "progress=false",
]
RUN_KEYS = {"concept", "optimizer", "params", "psi", "psi_initial", "n_simulations", "n_gradients", "wall_s",
            "stop_reason", "feasible", "history"}


def _cfg(overrides):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        return compose("config", overrides=overrides)


def test_benchmark_smoke(tmp_path):
    record = run(_cfg(["experiment=pendulum_benchmark", *TINY]), output_dir=tmp_path)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(record))
    assert on_disk["experiment"] == "pendulum_benchmark"
    runs = on_disk["runs"]
    assert [(r["concept"], r["optimizer"]) for r in runs] == [
        (c, o) for c in ("controller", "structural", "global") for o in ("lbfgsb", "cmaes")
    ]
    for r in runs:
        assert RUN_KEYS <= set(r)
        assert set(r["params"]) == {"c", "d", "k"}
        assert r["feasible"] is True
        assert r["n_simulations"] > 0 and r["history"]
        if r["concept"] == "controller":  # frozen parameters stay at Table 3's values
            assert (r["params"]["c"], r["params"]["d"]) == (20.0, 1.0)
        if r["concept"] == "structural":
            assert r["params"]["k"] == 1.0
        if r["optimizer"] == "lbfgsb":
            assert r["n_gradients"] > 0
    # the reported psi belongs to the reported design: a fresh solo solve of each run's params
    # (not the study's own batched re-evaluation) at rtol 1e-10; 1e-5 leaves margin for
    # optimizations run at looser tolerances
    system = tsopt.ElasticPendulum(t_end=4.0)
    for r in runs:
        params = {k: torch.tensor([v], dtype=torch.float64) for k, v in r["params"].items()}
        fresh = tsopt.simulate(system, tsopt.SquaredStateIntegral("theta"), params, solver=tsopt.Solver(rtol=1e-10, atol=1e-12))
        assert fresh.psi.item() == pytest.approx(r["psi"], rel=1e-5), (r["concept"], r["optimizer"])
        assert r["psi_tight"] == pytest.approx(fresh.psi.item(), rel=1e-8)
    # section 4.3's question: the best structural (c, d) with the best controller k, re-simulated
    comb = on_disk["separate_optima_combined"]
    best = {c: min((r for r in runs if r["concept"] == c), key=lambda r: r["psi_tight"]) for c in ("controller", "structural")}
    assert comb["params"] == {"c": best["structural"]["params"]["c"], "d": best["structural"]["params"]["d"],
                              "k": best["controller"]["params"]["k"]}
    params = {k: torch.tensor([v], dtype=torch.float64) for k, v in comb["params"].items()}
    fresh = tsopt.simulate(system, tsopt.SquaredStateIntegral("theta"), params, solver=tsopt.Solver(rtol=1e-10, atol=1e-12))
    assert comb["failed"] is bool(fresh.failed[0])
    if not comb["failed"]:
        assert comb["psi"] == pytest.approx(fresh.psi.item(), rel=1e-8)
    table = (tmp_path / "results.md").read_text()
    assert "separate optima applied together" in table
    assert "Paper, Table 4" in table and table.count("| global |") == 3
    for name in ("fig7_original.png", "fig8_optimized.png", "concepts.png", "phase_portraits.png", "convergence.png",
                 "fig8_optimized.pdf", "trajectories.npz"):
        assert (tmp_path / name).stat().st_size > 0
    assert_readme_outputs("pendulum_benchmark", tmp_path)


def test_benchmark_narrowed(tmp_path):
    record = run(_cfg(["experiment=pendulum_benchmark", *TINY, "benchmark.concepts=[global]",
                       "benchmark.optimizers=[lbfgsb]", "figures=false"]), output_dir=tmp_path)
    assert [(r["concept"], r["optimizer"]) for r in record["runs"]] == [("global", "lbfgsb")]


def test_single_run(tmp_path):
    record = run(_cfg(["system=pendulum", "concept=structural", "optimizer=cmaes", "optimizer.maxiter=2",
                       "optimizer.popsize=4", "system.model.t_end=4", "figures=false", "progress=false"]),
                 output_dir=tmp_path)
    (r,) = record["runs"]
    assert (r["concept"], r["optimizer"]) == ("structural", "cmaes")
    assert (tmp_path / "results.md").exists()


def test_unknown_benchmark_concept_names_it(tmp_path):
    with pytest.raises(ValueError, match="foo"):
        run(_cfg(["experiment=pendulum_benchmark", *TINY, "benchmark.concepts=[foo]"]), output_dir=tmp_path)


def test_adjoint_needs_torchdiffeq_solver(tmp_path):
    with pytest.raises(ValueError, match="dopri8"):
        run(_cfg(["sensitivity=adjoint", "system.model.t_end=4"]), output_dir=tmp_path)


def test_readme_api_example_runs():
    # The README's Python API example with shrunken budgets and horizon.
    system = tsopt.ElasticPendulum(t_end=4.0)
    criterion = tsopt.SquaredStateIntegral("theta")
    for concept in ["controller", "structural", "global"]:
        space = tsopt.DesignSpace.for_concept(system, concept)
        problem = tsopt.DesignProblem(system, criterion, space, sensitivity="forward", name=concept)
        for optimizer in [tsopt.LBFGSB(maxiter=2), tsopt.CMAES(seed=1, maxiter=2, popsize=4)]:
            result = optimizer.minimize(problem)
            assert problem.psi_at(result.x, tsopt.Solver(rtol=1e-10, atol=1e-12)) == pytest.approx(result.psi, rel=1e-5)
            assert result.concept == concept and result.optimizer == optimizer.name


@pytest.mark.slow
def test_full_benchmark(tmp_path):
    # the reproduction claim of experiments/pendulum/README.md: from Table 3's start, L-BFGS-B
    # lands on Table 4's structural and global designs to the printed digits
    record = run(_cfg(["experiment=pendulum_benchmark", "progress=false", "figures=false"]), output_dir=tmp_path)
    rows = {(r["concept"], r["optimizer"]): r for r in record["runs"]}
    for r in record["runs"]:
        assert r["feasible"]
        assert r["psi_tight"] < r["psi_initial_tight"]
    s = rows["structural", "lbfgsb"]["params"]
    assert s["c"] == pytest.approx(25.08, abs=0.01) and s["d"] == pytest.approx(0.387, abs=0.001)
    g = rows["global", "lbfgsb"]["params"]
    assert g["c"] == 40.0 and g["k"] == 4.0 and g["d"] == pytest.approx(0.135, abs=0.0015)
    # the controller optimum: -1.347 (the paper prints -0.134, see the README)
    assert rows["controller", "lbfgsb"]["params"]["k"] == pytest.approx(-1.347, abs=0.001)
    assert rows["controller", "cmaes"]["params"]["k"] == pytest.approx(-1.347, abs=0.001)


def test_tmd_benchmark_smoke(tmp_path):
    # the third system through the same generic runner: its own columns, its closed-form reference
    record = run(_cfg(["experiment=tmd_benchmark", "benchmark.optimizer_configs.lbfgsb.maxiter=2",
                       "benchmark.optimizer_configs.cmaes.maxiter=2", "benchmark.optimizer_configs.cmaes.popsize=4",
                       "plot_points=101", "progress=false"]), output_dir=tmp_path)
    assert {r["concept"] for r in record["runs"]} == {"controller", "structural", "global"}
    assert all(set(r["params"]) == {"k_a", "c_a", "g"} for r in record["runs"])
    (ref,) = record["reference_designs"]
    assert ref["concept"] == "structural" and ref["psi"] == pytest.approx(4.4454364, rel=1e-6)  # Lyapunov value
    table = (tmp_path / "results.md").read_text()
    assert "| k_a (N/m) | c_a (N s/m) | g (N s/m) |" in table and "Closed form (Warburton 1982)" in table
    assert "theta" not in table
    for name in ("trajectories.png", "convergence.png", "trajectories.npz"):
        assert (tmp_path / name).stat().st_size > 0
    assert_readme_outputs("tmd_benchmark", tmp_path)


def test_convergence_figure_axes(tmp_path):
    """Issue 13: a linear psi axis where the range is narrow (a log axis over 1.38-1.49 gives
    labels like 1.48x10^0), log where it spans decades; a wall-time panel; a PDF beside the PNG."""
    from tsopt.studies.plots import plot_convergence, psi_scale

    assert psi_scale([1.49, 1.42, 1.38]) == "linear"
    assert psi_scale([1.27, 0.28, 0.05]) == "log"
    runs = [{"concept": "global", "optimizer": o, "n_gradients": g,
             "history": [{"n_simulations": n, "psi_best": p, "elapsed_s": 0.1 * n} for n, p in ((1, 1.49), (5, 1.40), (9, 1.38))]}
            for o, g in (("lbfgsb", 9), ("cmaes", 0))]
    plot_convergence(runs, tmp_path / "convergence.png")
    assert (tmp_path / "convergence.png").stat().st_size > 0 and (tmp_path / "convergence.pdf").stat().st_size > 0


@pytest.mark.parametrize("optimizer", ["de", "dual_annealing"])
def test_scipy_global_optimizers_from_the_command_line_config(tmp_path, optimizer):
    record = run(_cfg([f"optimizer={optimizer}", "optimizer.maxiter=3", "optimizer.max_simulations=120",
                       "concept=global", "system.model.t_end=4", "figures=false", "progress=false"]), output_dir=tmp_path)
    (r,) = record["runs"]
    assert r["optimizer"] == optimizer and r["n_simulations"] >= 3
    system = tsopt.ElasticPendulum(t_end=4.0)
    fresh = tsopt.simulate(system, tsopt.SquaredStateIntegral("theta"),
                           {k: torch.tensor([v], dtype=torch.float64) for k, v in r["params"].items()},
                           solver=tsopt.Solver(rtol=1e-11, atol=1e-13))
    assert fresh.psi.item() == pytest.approx(r["psi_tight"], rel=1e-9)
