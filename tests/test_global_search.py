"""The global searches of issue 23 on a function with known minima (tests/wells.py): CMA-ES with
IPOP / BIPOP restarts, the batched multi-start with basin clustering, the screen-then-polish search."""

from __future__ import annotations

import numpy as np
import pytest
import wells
from hydra.utils import instantiate
from hydra_config import compose_config
from test_optim import untimed

import tsopt
from tsopt.optim.population import CMAES, minimize_lockstep

# -- CMA-ES restarts --------------------------------------------------------------------------------

def test_ipop_doubles_the_population_at_each_restart():
    r = CMAES(restarts=3, maxiter=20, seed=3).minimize(wells.problem())
    # pycma's default population in 3-D is 4 + int(3 ln 3) = 7, then x incpopsize = 2 per restart
    assert [run["popsize"] for run in r.runs] == [7, 14, 28, 56]
    assert [run["kind"] for run in r.runs] == ["first", "ipop", "ipop", "ipop"]
    assert [run["run"] for run in r.runs] == [0, 1, 2, 3]
    # every run's evaluations are its generations x its population, and they add up to the record's
    assert all(run["evaluations"] == run["generations"] * run["popsize"] for run in r.runs)
    assert r.n_simulations == 1 + sum(run["evaluations"] for run in r.runs)
    assert r.history[-1]["iteration"] == sum(run["generations"] for run in r.runs)
    # restarts start from random points of the box (not the nominal design), drawn from the run's seed
    assert r.runs[0]["x0"] == [0.5, 0.5, 0.5] and len({tuple(run["x0"]) for run in r.runs}) == 4
    assert r.psi == pytest.approx(min(run["psi_best"] for run in r.runs))
    assert "4 CMA-ES runs (IPOP, restarts=3: 1 first, 3 ipop" in r.stop_reason
    # the same seed is the same run, restarts included
    again = CMAES(restarts=3, maxiter=20, seed=3).minimize(wells.problem())
    assert again.runs == r.runs and again.x == r.x


def test_incpopsize_and_restart_from_start():
    r = CMAES(restarts=2, maxiter=10, seed=1, incpopsize=3, popsize=4, restart_from="start").minimize(wells.problem())
    assert [run["popsize"] for run in r.runs] == [4, 12, 36]
    assert all(run["x0"] == [0.5, 0.5, 0.5] for run in r.runs)


def test_bipop_alternates_large_and_small_populations():
    opt = CMAES(restarts=3, bipop=True, maxiter=30, seed=2)
    r = opt.minimize(wells.problem())
    kinds = [run["kind"] for run in r.runs]
    assert kinds[:2] == ["first", "large"]  # no large run yet: the first restart is large
    large = [run for run in r.runs if run["kind"] == "large"]
    small = [run for run in r.runs if run["kind"] == "small"]
    # restarts counts the large ones (pycma): the population doubles along them
    assert [run["popsize"] for run in large] == [14, 28, 56]
    assert small, kinds
    for run in small:
        i = r.runs.index(run)
        n_large_before = sum(1 for q in r.runs[:i] if q["kind"] == "large")
        # population between popsize0 and popsize0 x 2**(large runs so far), sigma0 x 0.01**U
        assert 7 <= run["popsize"] <= 7 * 2**n_large_before
        assert 0.25 * 0.01 <= run["sigma0"] <= 0.25
        # a small run is started only while the small runs spent fewer evaluations than the large
        before = r.runs[:i]
        assert (sum(q["evaluations"] for q in before if q["kind"] in ("first", "small"))
                < sum(q["evaluations"] for q in before if q["kind"] == "large"))
        # and gets at most half the large runs' evaluations (its generations are capped)
        assert run["evaluations"] <= 0.5 * sum(q["evaluations"] for q in before if q["kind"] == "large") + run["popsize"]
    assert "BIPOP" in r.stop_reason


def test_a_resumed_restart_run_equals_the_uninterrupted_one():
    opt = CMAES(restarts=2, maxiter=15, seed=5, checkpoint_every=4)
    states = []
    full = opt.minimize(wells.problem(), checkpoint=states.append)
    # a checkpoint taken after the first restart began
    gens_first = full.runs[0]["generations"]
    state = next(s for s in states if len(s["fitness"]) > gens_first + 2)
    pr = wells.problem()
    resumed = opt.minimize(pr, resume=state)
    assert resumed.x == full.x and resumed.psi == full.psi
    assert resumed.runs == full.runs
    assert untimed(resumed.history) == untimed(full.history)
    assert resumed.n_simulations == full.n_simulations
    # a checkpoint of another seed is refused
    with pytest.raises(ValueError, match="seed"):
        CMAES(restarts=2, maxiter=15, seed=6).minimize(wells.problem(), resume=state)


def test_restart_runs_in_lockstep_equal_each_run_alone():
    opts = [CMAES(restarts=2, maxiter=12, seed=s) for s in (1, 2)]
    alone = [o.minimize(wells.problem()) for o in opts]
    together = minimize_lockstep([o.begin(wells.problem()) for o in opts])
    for a, b in zip(alone, together):
        assert a.x == b.x and a.runs == b.runs and untimed(a.history) == untimed(b.history)


@pytest.mark.parametrize("budget", [30, 200, 1000])
def test_restarts_honour_the_budget_exactly(budget):
    r = CMAES(restarts=9, maxiter=40, seed=1, max_simulations=budget).minimize(wells.problem())
    assert r.n_simulations <= budget
    # and use it: the next generation would not have fitted
    assert r.n_simulations + r.runs[-1]["popsize"] > budget
    assert "max_simulations" in r.stop_reason


@pytest.mark.parametrize("kw, match", [
    ({"restarts": -1}, "restarts"), ({"restarts": 1.5}, "restarts"), ({"incpopsize": 0.5}, "incpopsize"),
    ({"restart_from": "centre"}, "restart_from"),
])
def test_bad_restart_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        CMAES(**kw)


def test_restarts_compose_from_the_command_line():
    cfg = compose_config(["optimizer=cmaes", "optimizer.restarts=3", "optimizer.bipop=true",
                          "optimizer.max_simulations=5000"])
    opt = instantiate(cfg.optimizer)
    assert isinstance(opt, CMAES) and (opt.restarts, opt.bipop, opt.max_simulations) == (3, True, 5000)


def test_restarts_beyond_memory_are_refused_before_they_run():
    # 10 doublings of a 7-member population is 7168 members of an engine batch: fine; 40 is not
    with pytest.raises(ValueError, match="cmaes.restarts"):
        CMAES(restarts=40).begin(wells.problem())


def test_wells_minima_are_as_documented():
    m = wells.minima()
    psi = wells.w_of(m) ** 2 / 3
    assert np.argmin(psi) == 0 and psi[0] == pytest.approx(0.0833, abs=1e-3)
    assert len({tuple(np.round(x, 3)) for x in m}) == 4  # four distinct basins
    # the engine's psi is w**2 / 3 (RK4 integrates the constant right-hand side exactly)
    pr = wells.problem()
    assert pr.evaluate(m) == pytest.approx(psi, rel=1e-12)


# -- batched multi-start ------------------------------------------------------------------------------

def _known(x, tol=2e-3) -> int | None:
    """Which of the wells' minima ``x`` is (its index), or ``None``."""
    d = np.linalg.norm(wells.minima() - np.asarray(x), axis=1)
    return int(np.argmin(d)) if d.min() < tol else None


@pytest.mark.parametrize("sampler", ["lhs", "sobol", "random"])
def test_multistart_finds_every_basin(sampler):
    # 64 space-filling starts reach all four basins; uniform ones may miss the small (0.1, 0.1, 0.1) one
    n = 128 if sampler == "random" else 64
    r = tsopt.MultiStartLBFGSB(n_starts=n, sampler=sampler, seed=2, gtol=1e-9).minimize(wells.problem())
    found = {_known(s["x_best"]) for s in r.runs if s["status"] == "converged"}
    assert {0, 1, 2, 3} <= found, found
    assert _known(r.x) == 0 and r.psi == pytest.approx(wells.w_of(wells.minima()[0])[0] ** 2 / 3, rel=1e-9)
    assert len(r.runs) == n and r.runs[0]["x0"] == [0.5, 0.5, 0.5]
    assert "distinct minima" in r.stop_reason
    # every start's evaluations add up to the solves (one design per start and round)
    assert sum(s["evaluations"] for s in r.runs) == r.n_simulations == r.n_gradients


def test_samplers_differ_and_repeat():
    pr = wells.problem()
    starts = {s: tsopt.MultiStartLBFGSB(n_starts=9, sampler=s, seed=3).starts(pr) for s in ("lhs", "sobol", "random")}
    assert not np.allclose(starts["lhs"][1:], starts["sobol"][1:]) and not np.allclose(starts["sobol"][1:], starts["random"][1:])
    assert np.array_equal(starts["sobol"], tsopt.MultiStartLBFGSB(n_starts=9, sampler="sobol", seed=3).starts(pr))
    assert all(np.all((s >= 0) & (s <= 1)) for s in starts.values())


def test_clustering_drops_starts_in_found_basins_and_keeps_every_basin():
    # ftol 1e-14: the starts stop on L-BFGS-B's gradient test, which marks a found basin (a stop on
    # ftol, psi's relative decrease, does not: it can come short of the minimum)
    kw = {"n_starts": 128, "sampler": "sobol", "seed": 1, "gtol": 1e-7, "ftol": 1e-14}
    plain = tsopt.MultiStartLBFGSB(**kw).minimize(wells.problem())
    clustered = tsopt.MultiStartLBFGSB(cluster_radius=0.1, **kw).minimize(wells.problem())
    dropped = [s for s in clustered.runs if s["status"] == "dropped"]
    assert len(dropped) > 32, len(dropped)  # 4 basins: most of 128 starts are duplicates
    assert all("dropped: within 0.1 of start" in s["message"] and "'s minimum" in s["message"] for s in dropped)
    # a start is dropped only near the end of its descent (within 0.1 of a found minimum), and L-BFGS-B
    # is quick in a Gaussian well: the saving is small here (1218 of 1247 solves), larger on the
    # pendulum (experiments/optimizers/README.md)
    assert clustered.n_simulations < plain.n_simulations, (clustered.n_simulations, plain.n_simulations)
    found = {_known(s["x_best"]) for s in clustered.runs if s["status"] == "converged"}
    assert {0, 1, 2, 3} <= found, found
    assert clustered.psi == pytest.approx(plain.psi, rel=1e-9)


def test_a_start_in_a_found_basin_is_dropped():
    from tsopt.optim.batched import polish_batched

    pr = wells.problem()
    m = wells.minima()
    # start 0 at a minimum stops at once; start 1 walks down the same well and is dropped as it
    # comes within 0.05 of that minimum; start 2 is in the global well
    out = polish_batched(pr, np.array([m[1], m[1] + [0.15, 0.0, 0.0], [0.9, 0.1, 0.88]]), name="t",
                         cluster_radius=0.05, gtol=1e-7, ftol=1e-14)
    status = [s["status"] for s in out.starts]
    assert status == ["converged", "dropped", "converged"], [(s["status"], s["message"]) for s in out.starts]
    assert out.starts[0]["stationary"] and "start 0's minimum" in out.starts[1]["message"]
    assert [_known(q["x"]) for q in out.minima] == [0, 1]  # sorted by psi
    # a live start never drops another: two starts side by side both run to the end
    out = polish_batched(pr, np.array([m[1] + [0.15, 0, 0], m[1] + [0.16, 0, 0]]), name="t", cluster_radius=0.05,
                         gtol=1e-7, ftol=1e-14)
    assert "dropped" not in [s["status"] for s in out.starts]


def test_multistart_with_slsqp():
    r = tsopt.MultiStartLBFGSB(n_starts=16, sampler="sobol", method="SLSQP", seed=1).minimize(wells.problem())
    assert _known(r.x, tol=1e-2) is not None and any(s["status"] == "converged" for s in r.runs)


def test_multistart_honours_its_budget():
    r = tsopt.MultiStartLBFGSB(n_starts=32, sampler="sobol", max_simulations=100).minimize(wells.problem())
    assert r.n_simulations <= 100
    assert any(s["status"] == "budget" for s in r.runs)


@pytest.mark.parametrize("kw, match", [
    ({"sampler": "halton"}, "sampler"), ({"method": "BFGS"}, "method"), ({"cluster_radius": -0.1}, "cluster_radius"),
    ({"n_starts": 10, "max_simulations": 5}, "max_simulations"),
])
def test_bad_multistart_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        tsopt.MultiStartLBFGSB(**kw)


# -- screen then polish -------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [1, 2, 3])
def test_screen_finds_the_global_minimum(seed):
    r = tsopt.Screen(n_screen=512, n_polish=6, seed=seed).minimize(wells.problem())
    assert _known(r.x) == 0, r.x
    assert r.psi == pytest.approx(wells.w_of(wells.minima()[0])[0] ** 2 / 3, rel=1e-9)
    # the screen's solves, then the polish's
    assert r.history[0]["n_simulations"] == 513 and r.n_simulations == 513 + sum(s["evaluations"] for s in r.runs)
    assert len(r.runs) == 6
    picks = np.array([s["x0"] for s in r.runs])
    assert min(np.linalg.norm(a - b) for i, a in enumerate(picks) for b in picks[i + 1:]) >= 0.1
    assert [s["psi_screen"] for s in r.runs] == sorted(s["psi_screen"] for s in r.runs)


def test_screen_honours_its_budget():
    r = tsopt.Screen(n_screen=256, n_polish=4, max_simulations=300).minimize(wells.problem())
    assert 257 < r.n_simulations <= 300


@pytest.mark.parametrize("kw, match", [
    ({"n_screen": 256, "n_polish": 8, "max_simulations": 200}, "cannot hold the screen"),
    ({"n_screen": 0}, "n_screen"), ({"min_distance": 2.0}, "min_distance"), ({"method": "nelder"}, "method"),
])
def test_bad_screen_budgets_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        tsopt.Screen(**kw)


def test_screen_and_multistart_compose_from_the_command_line():
    cfg = compose_config(["optimizer=screen", "optimizer.n_screen=2048", "optimizer.max_simulations=4000"])
    opt = instantiate(cfg.optimizer)
    assert isinstance(opt, tsopt.Screen) and (opt.n_screen, opt.max_simulations) == (2048, 4000)
    cfg = compose_config(["optimizer=multistart", "optimizer.sampler=sobol", "optimizer.cluster_radius=0.05",
                          "optimizer.method=SLSQP"])
    opt = instantiate(cfg.optimizer)
    assert (opt.sampler, opt.cluster_radius, opt.method) == ("sobol", 0.05, "SLSQP")


def test_a_failing_solve_leaves_no_start_waiting():
    """An error in the coordinating thread (the solve, a callback) ends every start's thread and is raised."""
    import threading

    from tsopt.optim.batched import polish_batched

    pr = wells.problem()
    solve, calls = pr.evaluate_with_grad, []

    def failing(U):
        calls.append(len(U))
        if len(calls) == 3:
            raise RuntimeError("the solver broke")
        return solve(U)

    pr.evaluate_with_grad = failing
    with pytest.raises(RuntimeError, match="the solver broke"):
        polish_batched(pr, wells.minima() + 0.05, name="failing-polish", maxfun=50)
    assert len(calls) == 3
    assert not [t for t in threading.enumerate() if t.name.startswith("failing-polish")]
