"""Design problems and optimizers on a short pendulum with small budgets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import tsopt
from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver
from tsopt.optim import (
    CMAES,
    DEFAULT_FAILURE_PENALTY,
    LBFGSB,
    SLSQP,
    DesignProblem,
    evaluate_many,
    get_optimizer,
    minimize_lockstep,
    psi_at_many,
)
from tsopt.optim.registry import OPTIMIZERS
from tsopt.params import DesignSpace
from tsopt.systems.pendulum import ElasticPendulum

CONCEPTS = ("controller", "structural", "global")
NOMINAL = {"c": 20.0, "d": 1.0, "k": 1.0}
FREE = {"controller": {"k"}, "structural": {"c", "d"}, "global": {"c", "d", "k"}}
TIGHT = Solver(rtol=1e-12, atol=1e-14)  # tighter than the default (rtol 1e-10)
#: r collapses to r_min at t ~ 6 s (the controller pumps energy in, almost no damping)
COLLAPSING = {"c": 40.0, "d": 0.1, "k": -4.0}


#: one criterion object: evaluate_many and lockstep batch only problems sharing it (by identity)
CRITERION = SquaredStateIntegral("theta")


def problem(system, concept, **kwargs):
    return DesignProblem(system, CRITERION, DesignSpace.for_concept(system, concept), name=concept, **kwargs)


def check_result(res, concept, optimizer, pr, may_fail=False):
    """Fields every OptimizationResult must have, whatever the optimizer, and the one claim
    about psi that bookkeeping cannot guarantee: a fresh tight re-simulation of the reported
    design ``x`` gives the reported ``psi`` (and of the start, ``psi_initial``).

    ``may_fail``: CMA-ES samples the whole box and may hit the collapsing corner (k < 0, small
    d), L-BFGS-B from the nominal design does not.
    """
    assert res.concept == concept and res.optimizer == optimizer
    assert set(res.params) == {"c", "d", "k"}
    for name in set(NOMINAL) - FREE[concept]:
        assert res.params[name] == NOMINAL[name], name  # frozen at nominal, exactly
    assert len(res.x) == len(FREE[concept])
    assert all(0.0 <= v <= 1.0 for v in res.x)
    assert res.feasible is True
    assert math.isfinite(res.psi) and math.isfinite(res.psi_initial)
    # psi comes from the optimization's solves at the default tolerance (forward-sensitivity
    # solves for L-BFGS-B, batched value solves for CMA-ES); a separate tighter solve agrees to
    # the tolerance; 1e-5 leaves margin and still catches a psi paired with the wrong x
    assert pr.psi_at(res.x, TIGHT) == pytest.approx(res.psi, rel=1e-5)
    assert pr.psi_at(pr.space.start(), TIGHT) == pytest.approx(res.psi_initial, rel=1e-5)
    assert res.n_simulations > 0
    assert res.n_failed == sum(res.failure_reasons.values())
    if not may_fail:
        assert res.n_failed == 0
    assert res.wall_s >= 0.0 and res.stop_reason
    assert res.history, "history must not be empty"
    for entry in res.history:
        assert {"iteration", "n_simulations", "psi_best"} <= set(entry)
    its = [h["iteration"] for h in res.history]
    sims = [h["n_simulations"] for h in res.history]
    best = [h["psi_best"] for h in res.history]
    assert its == sorted(its) and its[0] == 0
    assert sims == sorted(sims) and sims[-1] <= res.n_simulations
    assert best[0] == pytest.approx(res.psi_initial, rel=1e-12)
    assert best[-1] == pytest.approx(res.psi, rel=1e-12)
    json.dumps(res.to_dict())  # serializable (non-finite floats become None)


def untimed(history):
    """History without wall-clock fields (e.g. ``elapsed_s``), which legitimately differ."""
    return [{k: h[k] for k in ("iteration", "n_simulations", "psi_best")} for h in history]


@pytest.fixture(scope="module")
def system():
    return ElasticPendulum(t_end=10.0)


# -- L-BFGS-B -------------------------------------------------------------------------------


@pytest.mark.parametrize("concept", CONCEPTS)
def test_lbfgsb_small_budget(system, concept):
    pr = problem(system, concept)
    res = LBFGSB(maxiter=5).minimize(pr)
    check_result(res, concept, "lbfgsb", pr)
    assert res.n_gradients > 0 and res.n_gradients == res.n_simulations  # forward: 1 solve each
    assert res.psi < 0.95 * res.psi_initial  # improves Table 3's design (measured 0.93, 0.71, 0.65)
    assert res.psi_initial == pytest.approx(0.5190340, rel=1e-6)  # psi of Table 3's design (independent scipy script: 0.51903403)
    # the reported optimum reproduces its psi: the optimization's psi comes from the forward
    # sensitivity solve at the default tolerance; a separate tighter solve agrees to the
    # tolerance; 1e-5 leaves margin
    assert pr.psi_at(res.x, TIGHT) == pytest.approx(res.psi, rel=1e-5)
    assert res.params == pytest.approx(pr.space.physical(res.x), rel=1e-15)


@pytest.fixture(scope="module")
def system20():
    """t_end = 20 s: the controller concept then has an interior optimum (k ~ 1.7, scanned)."""
    return ElasticPendulum(t_end=20.0)


def _central_fd(pr, u, h=1e-4):
    """d psi / d u by central differences of tight solves, independent of the optimizer's path."""
    g = np.zeros(len(u))
    for i in range(len(u)):
        e = np.zeros(len(u))
        e[i] = h
        g[i] = (pr.psi_at(u + e, TIGHT) - pr.psi_at(u - e, TIGHT)) / (2 * h)
    return g


def test_lbfgsb_stops_at_an_interior_optimum_with_a_small_gradient(system20):
    pr = problem(system20, "controller")
    res = LBFGSB().minimize(pr)
    assert "PROJECTED GRADIENT" in res.stop_reason.replace("_", " ")  # scipy < 1.12 writes NORM_OF_PROJECTED_GRADIENT
    assert 0.05 < res.x[0] < 0.95  # interior: the projected gradient is the gradient
    g = _central_fd(pr, np.asarray(res.x))
    g_start = _central_fd(pr, pr.space.start())
    # measured |g| = 3e-10 at the optimum (k = 1.84) against 0.048 at the start: a stop at a
    # non-stationary point (a wrong gradient, a line search fooled by solver noise) shows up
    # as |g| >~ 1e-3
    assert abs(g[0]) < 1e-5 and abs(g_start[0]) > 1e-2


def test_lbfgsb_optimum_is_not_worse_than_a_grid_scan(system20):
    # 65 gains in one batched tight solve; the optimum must beat the best grid point (or tie it
    # to the solver's accuracy): a local optimizer stuck on a slope, or one that reports a psi
    # for the wrong x, fails this
    pr = problem(system20, "controller")
    res = LBFGSB().minimize(pr)
    U = np.linspace(0.0, 1.0, 65)[:, None]
    grid = np.array(psi_at_many([pr] * len(U), list(U), TIGHT))  # one batched solve
    assert pr.psi_at(res.x, TIGHT) <= grid.min() * (1 + 1e-8)
    assert abs(res.x[0] - U[grid.argmin(), 0]) <= 1.0 / 64  # and in the grid minimum's cell


def test_slsqp_small_budget(system):
    pr = problem(system, "structural")
    res = SLSQP(maxiter=3).minimize(pr)
    check_result(res, "structural", "slsqp", pr)
    assert res.n_gradients > 0


def test_lbfgsb_from_a_given_start(system):
    pr = problem(system, "global")
    x0 = np.array([0.5, 0.5, 0.5])
    res = LBFGSB(maxiter=2).minimize(pr, x0=x0)
    start = pr.psi_at(x0, Solver())
    # psi_initial is psi at x0 (forward-mode solve vs values-only solve: measured 9e-9 apart)
    assert res.psi_initial == pytest.approx(start, rel=1e-5)
    assert pr.psi_at(res.x, TIGHT) == pytest.approx(res.psi, rel=1e-5)


# -- CMA-ES ---------------------------------------------------------------------------------


@pytest.mark.parametrize("concept", ["structural", "global"])
def test_cmaes_small_budget(system, concept):
    pr = problem(system, concept)
    res = CMAES(maxiter=3, popsize=4, seed=1).minimize(pr)
    check_result(res, concept, "cmaes", pr, may_fail=True)
    assert res.n_gradients == 0
    assert res.n_simulations == 1 + 3 * 4  # the start, then 3 generations of 4
    assert [h["iteration"] for h in res.history] == [0, 1, 2, 3]
    assert res.seed == 1
    assert "maxiter" in res.stop_reason


def test_cmaes_controller_concept(system):
    # the 1-D concept: pycma's std clipping in 1-D needed a workaround (maxstd = inf)
    pr = problem(system, "controller")
    res = CMAES(maxiter=3, popsize=4, seed=1).minimize(pr)
    check_result(res, "controller", "cmaes", pr, may_fail=True)
    assert res.n_simulations == 13
    assert res.x[0] > 0.9  # at t_end = 10 s the best gain lies at the upper bound k = 4


def test_cmaes_controller_concept_with_the_widest_sigma0(system):
    pr = problem(system, "controller")
    res = CMAES(maxiter=3, popsize=4, seed=1, sigma0=1.0).minimize(pr)
    check_result(res, "controller", "cmaes", pr, may_fail=True)


def test_cmaes_same_seed_same_run(system):
    a = CMAES(maxiter=3, popsize=4, seed=1).minimize(problem(system, "global"))
    b = CMAES(maxiter=3, popsize=4, seed=1).minimize(problem(system, "global"))
    # same seed, same batched solves: bit-identical
    assert a.x == b.x and a.psi == b.psi and untimed(a.history) == untimed(b.history)
    c = CMAES(maxiter=3, popsize=4, seed=2).minimize(problem(system, "global"))
    assert c.x != a.x  # and the seed matters


def test_lockstep_equals_each_run_alone(system):
    opt = CMAES(maxiter=3, popsize=4, seed=1)
    alone = {c: opt.minimize(problem(system, c)) for c in CONCEPTS}
    together = minimize_lockstep([opt.begin(problem(system, c)) for c in CONCEPTS])
    for res in together:
        ref = alone[res.concept]
        assert res.n_simulations == ref.n_simulations
        # same seed -> same samples, and every member of the lockstep batch is solved alone
        # (compiled backend): the results are identical, not merely close (scipy's one-system
        # batch differed by ~4e-8 relative)
        np.testing.assert_array_equal(res.x, ref.x)
        assert res.psi == ref.psi


def test_lockstep_keeps_each_concepts_frozen_parameters(system):
    # a merged batch of
    # different concepts, each member with its own frozen values, counted per problem
    runs = [CMAES(maxiter=2, popsize=4, seed=1).begin(problem(system, c)) for c in CONCEPTS]
    results = minimize_lockstep(runs)
    for res, concept in zip(results, CONCEPTS):
        assert res.concept == concept
        for name in set(NOMINAL) - FREE[concept]:
            assert res.params[name] == NOMINAL[name]
        assert res.n_simulations == 1 + 2 * 4
    # all started from Table 3's design, in one batched solve: the same psi_initial up to the
    # rounding of the unit-box round trip of the free parameters (c = 10 + (1/3) * 30)
    assert results[1].psi_initial == pytest.approx(results[0].psi_initial, rel=1e-12)
    assert results[2].psi_initial == pytest.approx(results[0].psi_initial, rel=1e-12)


# -- evaluate / evaluate_many ----------------------------------------------------------------


def test_evaluate_many_equals_evaluate_alone(system):
    probs = [problem(system, c, solver=TIGHT) for c in CONCEPTS]
    Us = [np.array([[0.2], [0.9]]), np.array([[0.1, 0.2], [0.5, 0.5], [0.9, 0.1]]), np.array([0.3, 0.6, 0.2])]
    many = evaluate_many(probs, Us)
    assert [m.shape for m in many] == [(2,), (3,), (1,)]
    assert [p.n_simulations for p in probs] == [2, 3, 1]
    for pr, U, m in zip(probs, Us, many):
        solo = pr.evaluate(U)
        # one merged solve vs one per problem: different steps; measured 1e-11 at rtol 1e-10
        np.testing.assert_allclose(m, solo, rtol=1e-8)
    # the concepts' frozen values differ, so equal psi across problems would be suspicious
    assert abs(many[0][0] - many[1][0]) > 1e-3


def test_evaluate_many_needs_shared_system_criterion_and_solver(system):
    other_system = ElasticPendulum(t_end=10.0)
    a = problem(system, "global")
    with pytest.raises(ValueError, match="share"):
        evaluate_many([a, problem(other_system, "global")], [[0.5] * 3, [0.5] * 3])
    b = DesignProblem(system, SquaredStateIntegral("theta"), DesignSpace.for_concept(system, "global"))
    with pytest.raises(ValueError, match="share"):
        evaluate_many([a, b], [[0.5] * 3, [0.5] * 3])  # another criterion object
    c = DesignProblem(system, a.criterion, DesignSpace.for_concept(system, "global"), solver=TIGHT)
    with pytest.raises(ValueError, match="share"):
        evaluate_many([a, c], [[0.5] * 3, [0.5] * 3])
    # an equal (not identical) Solver is shared
    d = DesignProblem(system, a.criterion, DesignSpace.for_concept(system, "global"), solver=Solver())
    assert len(evaluate_many([a, d], [[0.5] * 3, [0.5] * 3])) == 2


def test_failed_design_gets_the_penalty_and_is_counted(system):
    pr = problem(system, "global")
    U = np.stack([pr.space.start(), pr.space.to_unit(COLLAPSING), [0.3, 0.6, 0.2]])
    psi = pr.evaluate(U)
    assert psi[1] == DEFAULT_FAILURE_PENALTY == 1e10
    assert np.all(psi[[0, 2]] < 10.0)
    assert pr.n_simulations == 3 and pr.n_failed == 1
    assert pr.failure_reasons == {system.invalid_reason: 1}
    # the other members are unaffected: each equals its solo value exactly (each member of a
    # batch is a solo solve on the compiled backend)
    solo = pr.evaluate(U[[0, 2]])
    np.testing.assert_array_equal(psi[[0, 2]], solo)
    assert pr.n_failed == 1 and pr.n_simulations == 5


def test_failed_design_custom_penalty_and_gradient(system):
    pr = problem(system, "global", failure_penalty=123.0)
    u = pr.space.to_unit(COLLAPSING)
    psi, grad = pr.value_and_grad(u)
    assert psi == 123.0
    np.testing.assert_array_equal(grad, np.zeros(3))
    assert pr.n_failed == 1 and pr.n_gradients == 1 and pr.n_simulations == 1
    pr.reset_counters()
    assert (pr.n_failed, pr.n_gradients, pr.n_simulations, pr.failure_reasons) == (0, 0, 0, {})


def test_failed_designs_are_ranked_last_by_cmaes(system):
    # a start in the collapsing corner: CMA-ES must move away, never report a failed design
    pr = problem(system, "global")
    res = CMAES(maxiter=3, popsize=6, seed=3).minimize(pr, x0=pr.space.to_unit(COLLAPSING))
    assert res.psi_initial == DEFAULT_FAILURE_PENALTY
    assert res.n_failed >= 1
    assert res.psi < 10.0 and res.feasible


# -- settings -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make",
    [
        lambda: LBFGSB(maxiter=0),
        lambda: LBFGSB(maxfun=2.5),
        lambda: CMAES(sigma0=0.0),
        lambda: CMAES(sigma0=1.5),
        lambda: CMAES(popsize=0),
        lambda: CMAES(seed=0),
        lambda: CMAES(maxiter=-1),
    ],
)
def test_invalid_optimizer_settings_raise(make):
    with pytest.raises(ValueError):
        make()


def test_problem_and_registry_errors(system):
    with pytest.raises(ValueError, match="newton"):
        DesignProblem(system, SquaredStateIntegral(), DesignSpace.for_concept(system, "global"), sensitivity="newton")
    with pytest.raises(KeyError, match="nelder"):
        get_optimizer("nelder")
    assert isinstance(get_optimizer("cmaes", seed=4), CMAES)


# -- every registered optimizer: inside the bounds, within its budget ------------------------------
def _budgeted(name: str):
    """(optimizer with a small budget, the budget it must honour, the overshoot its check allows)."""
    if name in ("cmaes", "de", "dual_annealing", "newton"):
        kw = {"max_simulations": 25}
        if name == "de":
            kw.update(popsize=3)  # 6 members per generation
        opt = tsopt.get_optimizer(name, **kw)
        # DE checks the budget between generations: at most one generation over; CMA-ES does not
        # ask a generation that would exceed it
        over = {"de": 5}.get(name, 0)
        return opt, ("n_simulations", 25, over)
    if name == "screen":  # its budget is in solves: the screen and the polish together
        return tsopt.get_optimizer(name, n_screen=16, n_polish=2, max_simulations=25), ("n_simulations", 25, 0)
    opt = tsopt.get_optimizer(name, maxfun=4, **({"n_starts": 2} if name == "multistart" else {}))
    return opt, ("n_gradients", 4 * (2 if name == "multistart" else 1), 0)  # multistart: per start


#: registered drivers of other optimizers rather than optimizers of one problem: lexicographic runs its
#: stage optimizer on bounded problems of a multi-criterion (tested in tests/test_multicriteria.py)
DRIVERS = ("lexicographic",)


@pytest.mark.parametrize("name", [n for n in sorted(OPTIMIZERS) if n not in DRIVERS])
def test_every_optimizer_stays_in_bounds_and_honours_its_budget(name):
    """The issue's promise for every optimizer behind the config group (the DRIVERS aside)."""
    from test_constraints import SOLVER, TwoDecays

    system = TwoDecays()
    space = tsopt.DesignSpace(system, ["structural"])
    crit = tsopt.WeightedSum([tsopt.SquaredStateIntegral("x1"), tsopt.SquaredStateIntegral("x2")], [1.0, 1.0])
    problem = tsopt.DesignProblem(system, crit, space, SOLVER, name="structural")
    opt, (counter, budget, over) = _budgeted(name)
    r = opt.minimize(problem)
    x = np.asarray(r.x)
    assert np.all((x >= 0) & (x <= 1)), x
    for k, (lo, hi) in zip(space.names, space.bounds()):
        assert lo <= r.params[k] <= hi
    assert getattr(r, counter) <= budget + over, (counter, getattr(r, counter), budget)
    assert r.feasible
