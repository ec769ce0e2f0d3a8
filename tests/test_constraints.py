"""Constraints on the design variables (issue 12, item 1): a problem with a known constrained optimum.

Two decoupled decays ``x_i' = -a_i x_i`` from ``x_i(0) = 1`` with ``psi = int x1^2 + x2^2 dt =
1/(2 a) + 1/(2 b)`` (the horizon makes ``exp(-2 a T)`` negligible). psi falls as the rates grow, so
without constraints the optimum is the upper bounds; a "damping budget" ``a + b <= 2`` makes it
``a = b = 1``, psi = 1 (Lagrange: ``1/(2 a^2) = 1/(2 b^2)``); the equality ``a = 2 b`` with
``a + b <= 3`` makes it ``a = 2, b = 1``, psi = 3/4.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra_config import compose_config

import tsopt
from tsopt.dynamics.base import AbstractSystem, namespace, stack_last
from tsopt.optim.constraints import Constraint, ConstraintSet
from tsopt.params import make_parameter


class TwoDecays(AbstractSystem):
    state_names = ("x1", "x2")
    t_end = 30.0

    def __init__(self) -> None:
        super().__init__()
        self.a = make_parameter(0.5, {"value": 0.5, "lower": 0.2, "upper": 5.0}, name="a", unit="1/s")
        self.b = make_parameter(3.0, {"value": 3.0, "lower": 0.2, "upper": 5.0}, name="b", unit="1/s")

    def initial_state(self, p):
        B = torch.broadcast_shapes(p["a"].shape, p["b"].shape)
        return torch.ones((B[0] if B else 1), 2, dtype=torch.float64)

    def rhs(self, t, x, p):
        return stack_last(namespace(x), [-p["a"] * x[..., 0], -p["b"] * x[..., 1]])


CRITERION = tsopt.WeightedSum([tsopt.SquaredStateIntegral("x1"), tsopt.SquaredStateIntegral("x2")], [1.0, 1.0])
SOLVER = tsopt.Solver(backend="scipy", rtol=1e-10, atol=1e-12)
BUDGET = [Constraint("2 - a - b", name="budget")]
EQUAL = [Constraint("a - 2 * b", kind="eq"), Constraint("3 - a - b")]


def problem(constraints):
    system = TwoDecays()
    space = tsopt.DesignSpace(system, ["structural"])
    return tsopt.DesignProblem(system, CRITERION, space, SOLVER, sensitivity="forward", name="structural",
                               constraints=constraints)


# SLSQP lands on an active constraint; trust-constr's interior-point method stops inside it, at a
# distance set by its barrier parameter when its optimality test passes (measured ~3e-4 here)
@pytest.mark.parametrize(("optimizer", "tol"), [(tsopt.SLSQP(), 1e-6), (tsopt.TrustConstr(maxiter=200, maxfun=300), 1e-3)])
@pytest.mark.parametrize(("constraints", "expected", "psi"), [(BUDGET, (1.0, 1.0), 1.0), (EQUAL, (2.0, 1.0), 0.75)])
def test_gradient_optimizers_reach_the_constrained_optimum(optimizer, tol, constraints, expected, psi):
    r = optimizer.minimize(problem(constraints))  # from a = 0.5, b = 3: outside the budget
    assert r.params["a"] == pytest.approx(expected[0], abs=tol) and r.params["b"] == pytest.approx(expected[1], abs=tol)
    assert r.psi == pytest.approx(psi, rel=tol)
    assert r.feasible and r.max_violation <= 1e-6


@pytest.mark.parametrize(("constraints", "expected"), [(BUDGET, (1.0, 1.0)), (EQUAL, (2.0, 1.0))])
def test_cmaes_with_pycmas_augmented_lagrangian(constraints, expected, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = tsopt.CMAES(seed=3, maxiter=200, tolx=1e-8).minimize(problem(constraints))
    assert not (tmp_path / "outcmaes").exists(), "pycma's augmented Lagrangian wrote log files into the working directory"
    assert r.params["a"] == pytest.approx(expected[0], abs=2e-2) and r.params["b"] == pytest.approx(expected[1], abs=2e-2)
    assert r.feasible and r.max_violation <= 1e-6


def test_bounds_only_optimizers_refuse_constraints():
    for opt in (tsopt.LBFGSB(), tsopt.DifferentialEvolution(), tsopt.DualAnnealing()):
        with pytest.raises(ValueError, match="handles bounds only.*use slsqp, trust_constr or cmaes"):
            opt.minimize(problem(BUDGET))


def test_constraint_values_jacobian_and_errors():
    pr = problem(EQUAL)
    cs: ConstraintSet = pr.constraints
    u = pr.space.to_unit({"a": 1.0, "b": 1.5})
    assert cs.values(u).tolist() == pytest.approx([1.0 - 3.0, 3.0 - 2.5])
    # d/du = d/dp * (upper - lower) = 4.8 per unit
    np.testing.assert_allclose(cs.jacobian(u), [[4.8, -9.6], [-4.8, -4.8]], rtol=1e-12)
    assert cs.violation(u) == pytest.approx(2.0)
    with pytest.raises(ValueError, match=r"uses \['c'\]: not design parameters \['a', 'b'\]"):
        problem([Constraint("c - a")])
    with pytest.raises(ValueError, match="kind='le' is unknown"):
        Constraint("a", kind="le")
    with pytest.raises(ValueError, match="exactly one of expr"):
        Constraint()
    with pytest.raises(ValueError, match="not a valid expression"):
        Constraint("a +")


def test_constraints_from_the_config_through_run(tmp_path):
    """tsopt system=tmd concept=structural optimizer=slsqp constraints=[...]: the record reports
    the violation, and the active constraint holds at the optimum."""
    from tsopt.studies.run import run

    cfg = compose_config(["system=tmd", "concept=structural", "optimizer=slsqp", "progress=false",
                          "figures=false", "system.model.t_end=60",
                          "constraints=[{expr: 'c_a - 0.02', name: damper}]"])
    rec = run(cfg, output_dir=tmp_path)
    (r,) = rec["runs"]
    assert r["max_violation"] <= 1e-6 and r["feasible"]
    # Warburton's unconstrained optimum has c_a = 2 zeta m2 omega_a ~ 0.012 N s/m: c_a >= 0.02 is active
    assert r["params"]["c_a"] == pytest.approx(0.02, abs=1e-6)


def test_multistart_lbfgsb_batches_its_starts_and_lands_on_the_known_optimum():
    """Multi-start L-BFGS-B on the tuned mass damper's structural concept (Warburton's closed-form
    H2 optimum): every start converges there, and the starts' evaluations share batched solves."""
    system = tsopt.TunedMassDamper(mass_ratio=0.05)
    space = tsopt.DesignSpace.for_concept(system, "structural")
    pr = tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("x1"), space, name="structural")
    opt = tsopt.MultiStartLBFGSB(n_starts=4, seed=2)
    starts = opt.starts(pr)
    assert starts.shape == (4, 2) and np.allclose(starts[0], space.start()) and len({tuple(x) for x in starts}) == 4
    r = opt.minimize(pr)
    best = system.h2_optimum()
    assert r.params["k_a"] == pytest.approx(best["k_a"], rel=2e-3) and r.params["c_a"] == pytest.approx(best["c_a"], rel=2e-3)
    assert r.stop_reason.startswith("4 starts in ") and "(4 converged)" in r.stop_reason
    assert [s["status"] for s in r.runs] == ["converged"] * 4
    rounds = int(r.stop_reason.split(" in ")[1].split()[0])
    assert rounds == len(r.history) and rounds < r.n_gradients  # several starts per batched solve
    assert r.n_gradients == r.n_simulations  # forward sensitivities: one solve per evaluation
    # the same start alone, with the same L-BFGS-B settings, takes the same path
    alone = tsopt.LBFGSB().minimize(pr, x0=starts[0])
    assert alone.psi >= r.psi * (1 - 1e-12)
