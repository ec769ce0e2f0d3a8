"""Multi-criteria optimization (issue 12, item 2; paper section 2.1): every scalarization on a
two-criteria problem with a known answer, the smooth surrogate against the true criterion, the
hierarchical method, config selection and the pendulum's Pareto script.

The toy problem: one design variable ``p`` in [0, 1] and states frozen in time (``x' = 0``):
``e1 = p - a``, ``e2 = p - b`` and a constant 1, so over the horizon ``T``

    psi_1 = T ((p - a)^2 + c1),  psi_2 = T ((p - b)^2 + c2)

exactly (integrals of constants), and every scalarization's optimum has a closed form (below,
next to each test).
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from hydra_config import compose_config

import tsopt
from tsopt.dynamics.base import AbstractSystem
from tsopt.params import make_parameter

A, B, C1, C2, T = 0.2, 0.8, 0.1, 0.05, 2.0
ROOT = Path(__file__).resolve().parents[1]


class Offsets(AbstractSystem):
    """The toy problem of the module docstring (design parameter ``p``, group structural)."""

    state_names = ("e1", "e2", "one")
    t_end = T

    def __init__(self) -> None:
        super().__init__()
        self.p = make_parameter(0.5, {"value": 0.5, "lower": 0.0, "upper": 1.0}, name="p")

    def initial_state(self, p):
        v = p["p"].reshape(-1)
        return torch.stack([v - A, v - B, torch.ones_like(v)], dim=-1)

    def rhs(self, t, x, p):
        # A Python branch on the time: the compiled backend's tracer refuses it, so backend
        # "auto" (a study's tight re-evaluation) solves this toy with scipy and no numba kernel
        # is compiled for the tests.
        if t < 0:
            raise ValueError("time runs forward")
        return 0.0 * x


def psi(i: int) -> tsopt.WeightedSum:
    """``psi_i = T ((p - a_i)^2 + c_i)`` as a criterion of the standard form."""
    return tsopt.WeightedSum([tsopt.SquaredStateIntegral(f"e{i}"), tsopt.SquaredStateIntegral("one")], [1.0, (C1, C2)[i - 1]])


def exact(p: float) -> np.ndarray:
    return np.array([T * ((p - A) ** 2 + C1), T * ((p - B) ** 2 + C2)])


SOLVER = tsopt.Solver(backend="scipy", rtol=1e-10, atol=1e-12)
SYSTEM = Offsets()


def problem(criterion) -> tsopt.DesignProblem:
    return tsopt.DesignProblem(SYSTEM, criterion, tsopt.DesignSpace(SYSTEM, ["structural"]), SOLVER, name="structural")


def values(criterion, ps) -> np.ndarray:
    return tsopt.simulate(SYSTEM, criterion, {"p": torch.tensor(ps, dtype=torch.float64)}, solver=SOLVER).psi.numpy()


def test_the_toy_runs_on_scipy_under_auto():
    path = tsopt.simulate(SYSTEM, tsopt.WeightedSum([psi(1), psi(2)])).path
    assert path.backend == "scipy" and "does not trace" in path.note


def test_the_criteria_vector_comes_from_one_solve():
    crit = tsopt.MinMax([psi(1), psi(2)])
    ps = [0.0, 0.35, 0.9]
    tr = tsopt.simulate(SYSTEM, crit, {"p": torch.tensor(ps, dtype=torch.float64)}, solver=SOLVER)
    assert tr.integrals.shape[-1] == 4  # both members' integrands in the one solve
    V = crit.vector(T, tr.x[-1], tr.integrals[-1], tr.params).numpy()
    # integrals of constants: exact up to the solver's rounding
    np.testing.assert_allclose(V, np.stack([exact(p) for p in ps]), rtol=1e-12)
    np.testing.assert_allclose(tsopt.criteria_at(problem(crit), np.array(ps)[:, None]), V, rtol=1e-12)
    assert crit.names() == [psi(1).describe(), psi(2).describe()]


@pytest.mark.parametrize("weights", [(1.0, 1.0), (1.0, 3.0), (4.0, 1.0)])
def test_weighted_sum_optimum_is_the_weighted_mean(weights):
    # d/dp sum_i w_i T (p - a_i)^2 = 0  ->  p* = (w1 a + w2 b) / (w1 + w2)
    r = tsopt.LBFGSB().minimize(problem(tsopt.WeightedSum([psi(1), psi(2)], weights)))
    p = (weights[0] * A + weights[1] * B) / sum(weights)
    assert r.params["p"] == pytest.approx(p, abs=1e-6)
    assert r.psi == pytest.approx(float(np.dot(weights, exact(p))), rel=1e-9)


# normalized min-max with the utopia point as reference: f_i = w_i T (p - a_i)^2 / s_i, equal at
# sqrt(w1 / s1) (p - a) = sqrt(w2 / s2) (b - p)
MINMAX = dict(weights=[1.0, 2.0], reference=[T * C1, T * C2], scale=[0.5, 0.25])
SQ = (math.sqrt(1.0 / 0.5), math.sqrt(2.0 / 0.25))
P_MINMAX = (SQ[0] * A + SQ[1] * B) / (SQ[0] + SQ[1])
F_MINMAX = 2.0 * T * (P_MINMAX - A) ** 2


def test_min_max_true_criterion_by_cmaes_and_surrogate_by_lbfgsb():
    crit = tsopt.MinMax([psi(1), psi(2)], rho=200.0, **MINMAX)
    assert values(crit, [P_MINMAX])[0] == pytest.approx(F_MINMAX, rel=1e-10)
    # CMA-ES minimizes the max itself (values only), to its own tolerance
    r = tsopt.CMAES(seed=2, tolx=1e-9).minimize(problem(crit))
    assert r.objective == "" and r.params["p"] == pytest.approx(P_MINMAX, abs=1e-6)
    assert r.psi == pytest.approx(F_MINMAX, rel=1e-5)
    # L-BFGS-B minimizes the Kreisselmeier-Steinhauser surrogate; on the true criterion its
    # optimum is within the surrogate's bound ln(n) / rho of the true optimum
    pr = problem(crit)
    r = tsopt.LBFGSB().minimize(pr)
    assert r.objective.startswith("KS_200 smooth max[") and pr.gradient_criterion is not crit
    true = float(pr.evaluate(np.array([r.x]))[0])
    assert F_MINMAX <= true <= F_MINMAX + math.log(2) / 200
    assert r.psi >= true  # KS is never below the max


def test_goal_attainment_optimum_in_closed_form():
    # equal weights w: (psi_1 - g1) / w = (psi_2 - g2) / w is linear in p:
    # p* = (a + b) / 2 + D / (2 T (b - a)), D = (T c2 - g2) - (T c1 - g1)
    goals, w = [0.3, 0.25], 0.4
    D = (T * C2 - goals[1]) - (T * C1 - goals[0])
    p = (A + B) / 2 + D / (2 * T * (B - A))
    gamma = (exact(p)[0] - goals[0]) / w
    crit = tsopt.GoalAttainment([psi(1), psi(2)], goals=goals, weights=[w, w], rho=500.0)
    assert values(crit, [p])[0] == pytest.approx(gamma, rel=1e-10)
    r = tsopt.CMAES(seed=1, tolx=1e-9).minimize(problem(crit))
    assert r.params["p"] == pytest.approx(p, abs=1e-6) and r.psi == pytest.approx(gamma, abs=1e-8)
    pr = problem(crit)
    r = tsopt.LBFGSB().minimize(pr)
    assert gamma <= float(pr.evaluate(np.array([r.x]))[0]) <= gamma + math.log(2) / 500
    # default weights |g_i|: gamma is the relative under-attainment
    rel = tsopt.GoalAttainment([psi(1), psi(2)], goals=goals)
    assert values(rel, [0.5])[0] == pytest.approx(max((exact(0.5) - goals) / goals), rel=1e-10)


def test_surrogate_at_the_switching_point_and_subgradient_of_the_true_max():
    crit = tsopt.MinMax([psi(1), psi(2)], rho=50.0, **MINMAX)
    smooth = crit.surrogate()
    space = tsopt.DesignSpace(SYSTEM, ["structural"])
    u = np.array([P_MINMAX])  # bounds [0, 1]: scaled = physical
    ks = tsopt.value_and_grad(SYSTEM, smooth, space, u, SOLVER)
    # where both terms are equal, KS = f + ln(2) / rho exactly and its gradient is their mean
    assert ks.psi[0] == pytest.approx(F_MINMAX + math.log(2) / 50, rel=1e-10)
    g1 = 2.0 * T * 2.0 * (P_MINMAX - A)  # d f_1 / dp, f_1 = (1 / 0.5) T (p - a)^2
    g2 = (2.0 / 0.25) * T * 2.0 * (P_MINMAX - B)
    assert ks.grad[0, 0] == pytest.approx((g1 + g2) / 2, rel=1e-7)
    fd = tsopt.value_and_grad(SYSTEM, smooth, space, u, SOLVER, method="fd", fd_step=1e-6)
    assert fd.grad[0, 0] == pytest.approx(ks.grad[0, 0], rel=1e-5, abs=1e-6)
    # off the switch the true max differentiates as its active term (here f_2, left of p*)
    left = tsopt.value_and_grad(SYSTEM, crit, space, np.array([0.5]), SOLVER)
    assert left.grad[0, 0] == pytest.approx((2.0 / 0.25) * T * 2.0 * (0.5 - B), rel=1e-9)


@pytest.mark.parametrize(("lex", "p"), [
    # psi_1 first: p = a, psi_1* = T c1; then min psi_2 s.t. T ((p - a)^2 + c1) <= 1.5 T c1
    (dict(slack=0.5), A + math.sqrt(0.5 * C1)),
    # psi_2 first: p = b, psi_2* = T c2; then min psi_1 s.t. psi_2 <= T c2 + 0.01
    (dict(order=[1, 0], slack=0.0, tolerance=0.01), B - math.sqrt(0.01 / T)),
])
@pytest.mark.parametrize(("stage", "tol"), [(tsopt.SLSQP(), 1e-6), (tsopt.TrustConstr(maxiter=200, maxfun=300), 1e-3)])
def test_lexicographic_stages_reach_the_closed_form(lex, p, stage, tol):
    pr = problem(tsopt.WeightedSum([psi(1), psi(2)], [1.0, 1.0]))
    entries = []
    pr.callbacks = [lambda _c, opt, e: entries.append((opt, e))]
    r = tsopt.Lexicographic(stage=stage, **lex).minimize(pr)
    assert r.params["p"] == pytest.approx(p, abs=tol)
    assert r.psi == pytest.approx(exact(p).sum(), rel=10 * tol)  # the problem's own criterion at the optimum
    assert r.feasible and r.optimizer == "lexicographic" and r.objective.startswith("lexicographic: ")
    assert r.stop_reason.startswith("stage 1: min ") and "stage 2: min " in r.stop_reason
    stages = [e["stage"] for e in r.history]
    assert stages[0] == 1 and stages[-1] == 2 and stages == sorted(stages)
    assert [e for _, e in entries] == r.history and {o for o, _ in entries} == {"lexicographic"}
    # every simulation is counted: both stages' objectives and the bound of stage 2, plus the final pair
    assert r.n_simulations >= r.history[-1]["n_simulations"] + 2


def test_lexicographic_with_cmaes_stages_uses_pycmas_augmented_lagrangian():
    pr = problem(tsopt.WeightedSum([psi(1), psi(2)]))
    r = tsopt.Lexicographic(slack=0.5, stage=tsopt.CMAES(seed=1, tolx=1e-5, maxiter=40)).minimize(pr)
    # pycma's augmented Lagrangian approaches the active bound from inside within its budget
    assert r.params["p"] == pytest.approx(A + math.sqrt(0.5 * C1), abs=5e-3) and r.feasible


def test_epsilon_constraint_lands_on_the_bound():
    # min psi_1 s.t. T ((p - b)^2 + c2) <= eps  ->  p = b - sqrt(eps / T - c2)
    pr = problem(tsopt.WeightedSum([psi(1), psi(2)]))
    for eps in (0.3, 0.5):
        r = tsopt.epsilon_constraint(pr, objective=0, bounds={1: eps})
        p = B - math.sqrt(eps / T - C2)
        assert r.params["p"] == pytest.approx(p, abs=1e-6) and r.psi == pytest.approx(exact(p)[0], rel=1e-6)
        assert r.feasible and r.max_violation <= 1e-6
    # a bounded problem is a problem: its constraint set holds the bound with its exact gradient
    bp = tsopt.BoundedProblem(pr, psi(1), [(psi(2), 0.3)])
    u = np.array([0.4])
    assert bp.constraints.values(u)[0] == pytest.approx(0.3 - exact(0.4)[1], rel=1e-10)
    assert bp.constraints.jacobian(u)[0, 0] == pytest.approx(-2 * T * (0.4 - B), rel=1e-8)
    assert bp.n_simulations == 1  # values and Jacobian at one design: one solve with sensitivities


def test_errors_name_the_key_and_the_fix():
    with pytest.raises(ValueError, match=r"weights\[1\]=0.0 must be a finite number > 0"):
        tsopt.MinMax([psi(1), psi(2)], weights=[1.0, 0.0])
    with pytest.raises(ValueError, match="goals=.*contain 0.*give weights"):
        tsopt.GoalAttainment([psi(1), psi(2)], goals=[0.0, 1.0])
    with pytest.raises(ValueError, match="scalarization='pareto' is unknown; allowed: .*optimizer=lexicographic"):
        tsopt.multi_criteria([psi(1), psi(2)], "pareto")
    with pytest.raises(ValueError, match=r"scalarization=weighted_sum does not take \['goals'\]"):
        tsopt.multi_criteria([psi(1), psi(2)], "weighted_sum", goals=[1.0, 1.0])
    with pytest.raises(ValueError, match="PeakValue, computed from a sampled trajectory.*surrogate"):
        tsopt.MinMax([psi(1), tsopt.PeakValue("e1")])
    with pytest.raises(ValueError, match="needs a problem whose criterion is a vector of criteria"):
        tsopt.Lexicographic().minimize(problem(tsopt.SquaredStateIntegral("e1")))
    with pytest.raises(ValueError, match="LBFGSB cannot take the criterion bounds"):
        tsopt.Lexicographic(stage=tsopt.LBFGSB())
    with pytest.raises(ValueError, match=r"order=\[0, 2\]: indices \[2\] are not in 0..1"):
        tsopt.Lexicographic(order=[0, 2]).minimize(problem(tsopt.WeightedSum([psi(1), psi(2)])))


def test_config_selects_each_scalarization_and_the_hierarchical_optimizer():
    short = ["system=pendulum_effort", "system.model.t_end=2"]
    system = tsopt.ElasticPendulum(t_end=2.0)
    theta, effort = tsopt.SquaredStateIntegral("theta"), tsopt.SlidingModeEffort()
    v = tsopt.simulate(system, tsopt.WeightedSum([theta, effort]), solver=SOLVER)
    v = tsopt.WeightedSum([theta, effort]).vector(2.0, v.x[-1], v.integrals[-1], v.params)[0].numpy()
    cases = {
        "weighted_sum": (["system.criterion.weights=[1,3]"], tsopt.WeightedSum, v[0] + 3 * v[1]),
        "min_max": (["system.criterion.weights=[1,2]", "system.criterion.scale=[0.5,0.1]"], tsopt.MinMax,
                    max(v[0] / 0.5, 2 * v[1] / 0.1)),
        "goal_attainment": (["system.criterion.weights=null", "system.criterion.goals=[0.1,0.2]"], tsopt.GoalAttainment,
                            max((v[0] - 0.1) / 0.1, (v[1] - 0.2) / 0.2)),
    }
    for name, (extra, cls, expected) in cases.items():
        cfg = compose_config(short + [f"system.criterion.scalarization={name}"] + extra)
        crit = instantiate(cfg.system.criterion)
        assert type(crit) is cls
        assert tsopt.simulate(instantiate(cfg.system.model), crit, solver=SOLVER).psi.item() == pytest.approx(expected, rel=1e-8)
    cfg = compose_config(["system=pendulum_effort", "optimizer=lexicographic", "optimizer.order=[1,0]",
                          "optimizer.stage._target_=tsopt.TrustConstr", "optimizer.tolerance=1e-6"])
    opt = instantiate(cfg.optimizer)
    assert isinstance(opt, tsopt.Lexicographic) and isinstance(opt.stage, tsopt.TrustConstr) and opt.order == [1, 0]
    with pytest.raises(Exception, match="wieghts"):
        compose_config(["system=pendulum_effort", "system.criterion.wieghts=[1,2]"])


def test_study_runs_the_hierarchical_method_and_reports_every_criterion(tmp_path):
    from tsopt.studies.run import run

    cfg = compose_config([
        "system=pendulum_effort", "optimizer=lexicographic", "optimizer.slack=0.5", "concept=structural",
        "solver.backend=scipy", "progress=false", "figures=false",
        "system.model=null", "++system.model={_target_: test_multicriteria.Offsets}",
        "system.criterion.criteria=[{_target_: test_multicriteria.psi, i: 1}, {_target_: test_multicriteria.psi, i: 2}]"])
    rec = run(cfg, output_dir=tmp_path)
    (r,) = rec["runs"]
    p = A + math.sqrt(0.5 * C1)
    assert r["params"]["p"] == pytest.approx(p, abs=1e-6) and r["optimizer"] == "lexicographic"
    assert r["psi_components"]["criteria"] == [psi(1).describe(), psi(2).describe()]
    np.testing.assert_allclose(r["psi_components"]["values"], exact(r["params"]["p"]), rtol=1e-10)
    assert r["psi_tight"] == pytest.approx(exact(p).sum(), rel=1e-6)
    assert (tmp_path / "history.csv").read_text().count("\n") == len(r["history"]) + 1


def test_pareto_script_tiny(tmp_path):
    spec = importlib.util.spec_from_file_location("pareto", ROOT / "experiments/pendulum/pareto.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--concepts", "controller", "--points", "1", "--samples", "5", "--starts", "1", "--t-end", "2",
                 "--maxiter", "8", "--backend", "scipy", "--out", str(tmp_path)])
    for name in ("pareto.json", "pareto.png", "pareto.pdf", "results.md"):
        assert (tmp_path / name).stat().st_size > 0, name
    data = json.loads((tmp_path / "pareto.json").read_text())["concepts"]["controller"]
    assert data["free"] == ["k"] and data["samples"]["n"] == 5
    z, n = np.array(data["utopia"]), np.array(data["nadir"])
    assert data["ends"]["psi_2_first"]["params"]["k"] == pytest.approx(0.0, abs=1e-3)  # no effort: no gain
    assert z[1] == pytest.approx(0.0, abs=1e-6) and np.all(z <= n)
    (eps,) = data["methods"]["epsilon_constraint"]
    # the bound holds to the feasibility tolerance (tsopt.optim.constraints.VIOLATION_TOL, absolute)
    assert eps["feasible"] and eps["psi"][0] <= eps["eps"] + 1e-6
    (ga,) = data["methods"]["goal_attainment"]
    assert ga["gamma"] == pytest.approx(max((np.array(ga["psi"]) - ga["goals"]) / np.array(ga["weights"])), rel=1e-12)
    for m in module.METHODS:
        (point,) = data["methods"][m]
        assert np.isfinite(point["psi"]).all() and point["n_starts"] == 2  # the previous point and one sample
    assert "| epsilon constraint | eps = " in (tmp_path / "results.md").read_text()
