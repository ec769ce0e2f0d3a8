"""Hessian-vector products of psi (tsopt.optim.hessian) and the trust-region Newton optimizer (issue 12, item 6).

Fast by construction: the scipy backend (the numpy form of the second-order right-hand side, no
kernel to compile) and short horizons; the compiled second-order kernel is checked in one slow
test (it compiles a kernel, ~30 s on an empty cache).
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hydra_config import compose_config

import tsopt
from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver
from tsopt.optim import LBFGSB, DesignProblem, TrustNewton, get_optimizer
from tsopt.optim.gradients import value_and_grad
from tsopt.optim.hessian import METHODS, central_hessian, hessian, hessian_vector_product, resolve
from tsopt.params import DesignSpace
from tsopt.systems.pendulum import ElasticPendulum
from tsopt.systems.tmd import TunedMassDamper

ROOT = Path(__file__).resolve().parents[1]
SCIPY = Solver(backend="scipy")
TIGHT = Solver(backend="scipy", rtol=1e-12, atol=1e-14)
DOPRI8 = Solver(backend="torchdiffeq", method="dopri8", rtol=1e-10, atol=1e-12)


def _script():
    path = ROOT / "experiments/benchmarks/newton_vs_lbfgsb.py"
    spec = importlib.util.spec_from_file_location("newton_vs_lbfgsb", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BENCH = _script()


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def pendulum():
    system = ElasticPendulum(t_end=1.5)
    return system, SquaredStateIntegral("theta"), DesignSpace.for_concept(system, "global")


@pytest.fixture(scope="module")
def tmd():
    system = TunedMassDamper(t_end=20.0)
    return system, SquaredStateIntegral("x1"), DesignSpace.for_concept(system, "global")


# -- Hessian-vector products -------------------------------------------------------------------


def test_second_order_products_match_central_differences_of_gradients(pendulum):
    """H v by second-order sensitivities against Richardson-extrapolated central differences of
    tight forward gradients (steps 2.5e-4, 1.25e-4: truncation below 1e-10 here), at a design
    away from the nominal one, for two directions in one solve; the start depends on c (r(0))
    and the right-hand side is nonlinear in every state, so every term of the product counts."""
    system, crit, space = pendulum
    u = np.array([0.6, 0.3, 0.7])
    V = np.array([[1.0, -0.5, 0.25], [0.0, 1.0, 0.0]])
    out = hessian_vector_product(system, crit, space, u, V, SCIPY)
    H_fd = central_hessian(system, crit, space, u, TIGHT)
    assert not out.failed.any() and out.n_simulations == 2
    # measured 5.7e-12 and 3.5e-12 (rtol 1e-10): 1e-7 leaves room for the reference's truncation and noise
    for k in range(2):
        assert rel(out.hv[k], H_fd @ V[k]) < 1e-7
    # the same solve gives psi and the gradient, equal to the forward sensitivities' to the solver tolerance
    ev = value_and_grad(system, crit, space, u, SCIPY, "forward")
    assert out.psi == pytest.approx(ev.psi[0], rel=1e-9)
    assert rel(out.grad[0], ev.grad[0]) < 1e-8


class _EndAndIntegral(tsopt.AbstractCriterion):
    """A criterion with every kind of dependence: a terminal part on the final state and the
    design, an integrand on the state and the design."""

    n_integrands = 1

    def integrand(self, t, x, xdot, p):
        return (p["c"] * x[..., 0] * x[..., 0])[..., None]

    def terminal(self, t_end, x_end, p):
        return p["c"] * x_end[..., 1] * x_end[..., 1] + p["k"] * x_end[..., 2] + p["d"] * p["d"]


def test_second_order_products_with_a_terminal_part_and_design_dependent_integrand(pendulum):
    system, _, space = pendulum
    crit = _EndAndIntegral()
    u = np.array([0.6, 0.3, 0.7])
    H = hessian(system, crit, space, u, SCIPY)
    H_fd = central_hessian(system, crit, space, u, TIGHT)
    assert rel(H, H_fd) < 1e-7  # measured 6.8e-12


def test_second_order_matches_reverse_over_reverse(pendulum):
    """Two independent exact methods: directional second-order forward sensitivities (scipy
    DOP853) and a double backward through torchdiffeq's dopri8 agree to their tolerances."""
    system, crit, space = pendulum
    u = space.start()
    H_so = hessian(system, crit, space, u, SCIPY)
    H_rev = hessian(system, crit, space, u, DOPRI8, "reverse")
    assert rel(H_rev, H_so) < 1e-7  # measured 1.4e-10


def test_second_order_matches_the_tuned_mass_dampers_closed_form(tmd):
    """Against the exact Hessian of the tuned mass damper's psi_finite (Lyapunov + matrix
    exponential, differentiated twice in torch) over all three design variables."""
    system, crit, space = tmd
    u = np.array([0.4, 0.3, 0.2])
    H = hessian(system, crit, space, u, SCIPY)
    exact = BENCH.tmd_exact_hessian(system, space, u)
    assert rel(H, exact) < 1e-9  # measured 2e-12 at rtol 1e-10 (3e-13 at 1e-12)
    assert rel(H, H.T) < 1e-12  # symmetric without being symmetrized, to rounding
    raw = hessian_vector_product(system, crit, space, u, np.eye(3), SCIPY).hv
    assert rel(raw, raw.T) < 1e-9


def test_products_are_linear_in_v_and_batching_does_not_change_them(tmd):
    system, crit, space = tmd
    u = np.array([0.4, 0.3, 0.2])
    v1, v2 = np.array([1.0, 2.0, -1.0]), np.array([0.5, -0.1, 0.3])
    both = hessian_vector_product(system, crit, space, u, np.stack([v1, v2, 2 * v1 - 3 * v2]), SCIPY).hv
    assert rel(both[2], 2 * both[0] - 3 * both[1]) < 1e-8
    alone = hessian_vector_product(system, crit, space, u, v1, SCIPY).hv[0]
    assert rel(alone, both[0]) < 1e-8  # the batch shares steps on scipy: equal to the tolerance


def test_fd_products_and_settings_errors(tmd):
    system, crit, space = tmd
    u = np.array([0.4, 0.3, 0.2])
    exact = BENCH.tmd_exact_hessian(system, space, u)
    fd = hessian_vector_product(system, crit, space, u, np.eye(3), SCIPY, method="fd")
    assert fd.n_simulations == 9 and rel(fd.hv, exact) < 1e-5  # step 1e-4: truncation ~1e-7
    with pytest.raises(ValueError, match="unknown; allowed"):
        hessian_vector_product(system, crit, space, u, np.eye(3), SCIPY, method="bfgs")
    with pytest.raises(ValueError, match="needs solver.backend='torchdiffeq'"):
        hessian_vector_product(system, crit, space, u, np.eye(3), SCIPY, method="reverse")
    with pytest.raises(ValueError, match="with torchdiffeq use 'reverse'"):
        hessian_vector_product(system, crit, space, u, np.eye(3), DOPRI8, method="second_order")
    with pytest.raises(ValueError, match="free parameters"):
        hessian_vector_product(system, crit, space, u[:2], np.eye(2), SCIPY)
    assert resolve(system, crit, space, SCIPY) == "second_order" and resolve(system, crit, space, DOPRI8) == "reverse"
    # a final condition (eq. 3) moves t_end with the design: second_order, which integrates to
    # system.t_end, refuses it; auto takes central differences of its (event-aware) gradients
    until = tsopt.UntilEvent(crit, tsopt.ZeroCrossing(state="x1", count=2))
    assert resolve(system, until, space, SCIPY) == "fd"
    with pytest.raises(ValueError, match="UntilEvent is not one"):
        hessian_vector_product(system, until, space, u, np.eye(3), SCIPY, method="second_order")
    assert set(METHODS) == {"auto", "second_order", "reverse", "fd"}


def test_problem_hessp_counts_its_simulations_and_products(tmd):
    system, crit, space = tmd
    pr = DesignProblem(system, crit, space, solver=SCIPY)
    u = np.array([0.4, 0.3, 0.2])
    H = pr.hessp(u, np.eye(3))
    assert H.shape == (3, 3) and pr.n_simulations == 3 and pr.n_hessp == 3 and pr.n_gradients == 0
    hv = pr.hessp(u, np.array([1.0, 0.0, 0.0]))
    assert hv.shape == (3,) and np.allclose(hv, H[0], rtol=1e-8)
    assert pr.counters()["n_hessp"] == 4
    pr.reset_counters()
    assert pr.n_hessp == 0


@pytest.mark.slow
def test_compiled_second_order_kernel_matches_the_scipy_path(tmd):
    """The compiled kernel (sofwd in the DOP853 template, each direction its own member) gives
    the numpy path's products (compiles one kernel per model on an empty cache)."""
    system, crit, space = tmd
    u = np.array([0.4, 0.3, 0.2])
    V = np.array([[1.0, 0.0, 0.0], [0.3, -1.0, 2.0]])
    comp = hessian_vector_product(system, crit, space, u, V, Solver())
    ref = hessian_vector_product(system, crit, space, u, V, SCIPY)
    assert rel(comp.hv, ref.hv) < 1e-8 and rel(comp.grad, ref.grad) < 1e-9
    exact = BENCH.tmd_exact_hessian(system, space, u)
    assert rel(comp.hv, V @ exact) < 1e-9


# -- the newton optimizer ----------------------------------------------------------------------


def test_newton_reaches_warburtons_optimum_inside_the_bounds():
    """The tuned mass damper's structural concept: Warburton's closed-form H2 optimum. At
    t_end = 100 s the neglected tail moves the optimum by 3e-4 relative in c_a (measured
    against the 300 s horizon), hence 1e-3."""
    system = TunedMassDamper(t_end=100.0)
    pr = DesignProblem(system, SquaredStateIntegral("x1"), DesignSpace.for_concept(system, "structural"),
                       solver=SCIPY, name="structural")
    r = TrustNewton().minimize(pr)
    best = system.h2_optimum()
    assert r.params["k_a"] == pytest.approx(best["k_a"], rel=1e-3) and r.params["c_a"] == pytest.approx(best["c_a"], rel=1e-3)
    assert all(0.0 <= v <= 1.0 for v in r.x) and r.feasible and r.optimizer == "newton"
    assert r.psi < r.psi_initial and r.n_failed == 0
    assert pr.n_hessp > 0 and r.n_hessp == pr.n_hessp and r.n_simulations == r.n_gradients + r.n_hessp  # forward: one solve each
    its = [h["iteration"] for h in r.history]
    assert its == sorted(its) and its[0] == 0 and r.history[-1]["psi_best"] == pytest.approx(r.psi, rel=1e-12)
    assert r.history[-1]["n_hessp"] == pr.n_hessp
    assert pr.psi_at(r.x, TIGHT) == pytest.approx(r.psi, rel=1e-6)
    json.dumps(r.to_dict())


def test_newton_and_lbfgsb_agree_on_an_optimum_at_the_bound():
    """The pendulum's controller concept over 10 s: the optimum is the gain's upper bound; the
    interior point gets there to within 1e-6 relative in psi (measured 1.7e-7)."""
    system = ElasticPendulum(t_end=10.0)
    pr = DesignProblem(system, SquaredStateIntegral("theta"), DesignSpace.for_concept(system, "controller"), solver=SCIPY)
    newton, lbfgsb = TrustNewton().minimize(pr), LBFGSB().minimize(pr)
    assert lbfgsb.x == [1.0] and 0.999 < newton.x[0] <= 1.0
    assert abs(newton.psi - lbfgsb.psi) <= 1e-6 * lbfgsb.psi


def test_newton_leaves_a_start_on_the_bound(tmd):
    """The tuned mass damper's nominal gain g = 0 is its lower bound; the optimum has g on its
    upper bound. Started on the bound, the interior point stayed there (psi 17x L-BFGS-B's over
    30 s); started 1e-3 inside it finds L-BFGS-B's optimum (measured 8e-9 relative)."""
    system, crit, space = tmd
    pr = DesignProblem(system, crit, space, solver=SCIPY, name="global")
    assert space.start()[2] == 0.0
    newton, lbfgsb = TrustNewton().minimize(pr), LBFGSB().minimize(pr)
    assert lbfgsb.x[2] == 1.0 and newton.x[2] > 0.999
    assert abs(newton.psi - lbfgsb.psi) <= 1e-6 * lbfgsb.psi


@pytest.mark.parametrize("budget", [{"max_simulations": 7}, {"maxfun": 2}, {"maxiter": 1}])
def test_newton_honours_its_budgets_and_starts_inside_the_box(tmd, budget):
    """Every budget stops the run within it; from the nominal gain g = 0 (on its lower bound)
    the start is evaluated there and the iterates start inside (``INTERIOR``)."""
    system, crit, space = tmd
    pr = DesignProblem(system, crit, space, solver=SCIPY, name="global")
    r = TrustNewton(**budget).minimize(pr)
    if "max_simulations" in budget:
        assert r.n_simulations <= budget["max_simulations"] and "budget reached" in r.stop_reason
    if "maxfun" in budget:
        assert r.n_gradients <= budget["maxfun"] and "budget reached" in r.stop_reason
    if "maxiter" in budget:
        assert r.history[-1]["iteration"] <= 1
    assert all(0.0 <= v <= 1.0 for v in r.x) and r.feasible
    assert r.history[0]["psi_best"] == pytest.approx(r.psi_initial) and r.psi <= r.psi_initial
    assert r.psi_initial == pytest.approx(pr.psi_at(space.start(), TIGHT), rel=1e-8)  # the start itself


def test_newton_checkpoint_and_resume_keep_the_counters(tmd):
    system, crit, space = tmd
    pr = DesignProblem(system, crit, space, solver=SCIPY, name="global")
    states = []
    first = TrustNewton(maxiter=2).minimize(pr, checkpoint=states.append)
    assert len(states) == 2 and json.loads(json.dumps(states[-1]))["counters"]["n_hessp"] > 0
    resumed = TrustNewton(maxiter=4).minimize(pr, resume=states[-1])
    assert resumed.n_simulations > first.n_simulations and resumed.psi <= first.psi
    assert [h["iteration"] for h in resumed.history][:3] == [0, 1, 2]


def test_newton_settings_are_checked():
    with pytest.raises(ValueError, match="newton.hessian='exact' is unknown"):
        TrustNewton(hessian="exact")
    with pytest.raises(ValueError, match="max_simulations"):
        TrustNewton(max_simulations=0)
    assert isinstance(get_optimizer("newton"), TrustNewton) and tsopt.TrustNewton is TrustNewton


def test_optimizer_newton_composes_and_runs(tmp_path):
    """tsopt system=tmd concept=structural optimizer=newton: the schema composes, instantiates
    and the run writes its record."""
    from hydra.utils import instantiate

    from tsopt.studies.run import run

    cfg = compose_config(["system=tmd", "concept=structural", "optimizer=newton", "solver.backend=scipy",
                          "system.model.t_end=20", "optimizer.maxiter=4", "optimizer.max_simulations=30",
                          "progress=false", "figures=false"])
    opt = instantiate(cfg.optimizer)
    assert isinstance(opt, TrustNewton) and opt.max_simulations == 30 and opt.hessian == "auto" and opt.full_hessian
    rec = run(cfg, output_dir=tmp_path)
    (r,) = rec["runs"]
    assert r["optimizer"] == "newton" and r["feasible"] and r["n_simulations"] <= 30
    assert r["psi"] < r["psi_initial"] and "Hessian-vector products" in r["stop_reason"]
    assert (tmp_path / "results.json").exists()


# -- the benchmark script ----------------------------------------------------------------------


def test_newton_vs_lbfgsb_script_tiny(tmp_path, capsys):
    out = tmp_path / "rows.json"
    rec = BENCH.main(["--t-end", "1", "--t-end-tmd", "5", "--concepts", "controller", "--repeats", "1",
                      "--backend", "scipy", "--reverse-t-end", "0.2", "--json", str(out)])
    text = capsys.readouterr().out
    assert "### Hessian-vector products" in text and "### Trust-region Newton" in text
    assert json.loads(out.read_text())["optimizers"] == json.loads(json.dumps(rec["optimizers"]))
    assert [r["case"] for r in rec["hvp"]] == ["pendulum controller", "tmd structural"]
    for r in rec["hvp"]:
        assert r["err_fd"] < 1e-6 and r["one_ratio"] > 0 and r["full_ratio"] > 0
    assert rec["hvp"][1]["err_exact"] < 1e-8
    assert rec["reverse"]["err_vs_second_order"] < 1e-6
    assert {(r["case"], r["optimizer"]) for r in rec["optimizers"]} == {
        (c, o) for c in ("pendulum controller", "tmd structural") for o in ("lbfgsb", "newton")}
    for r in rec["optimizers"]:
        assert r["same_optimum"] and all(0.0 <= v <= 1.0 for v in r["x"]) and math.isfinite(r["psi"])
