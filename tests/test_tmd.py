"""The tuned mass damper: start, equations of motion, energy, exact psi, gradients, and the
acceptance test: L-BFGS-B lands on Warburton's closed-form H2 optimum."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from scipy.optimize import minimize

import tsopt
from tsopt.config import register_configs
from tsopt.dynamics.base import AbstractStandardFormSystem
from tsopt.integrate import to_numpy as _to_numpy
from tsopt.studies.run import run
from tsopt.systems.tmd import RELATIVE, TunedMassDamper, warburton_h2

TIGHT = tsopt.Solver(rtol=1e-10, atol=1e-12)
X1 = tsopt.SquaredStateIntegral("x1")


def prepared(system, **values):
    return system.prepare(system.values({k: torch.as_tensor(v) for k, v in values.items()}))


def conservative(**kwargs) -> TunedMassDamper:
    """c_a = 0 (its default lower bound) and g = 0: the energy is conserved."""
    return TunedMassDamper(c_a={"value": 0.0}, g=0.0, **kwargs)


# -- scenario and defaults ------------------------------------------------------------------


@pytest.mark.parametrize("batched", [False, True])
def test_initial_state_is_unit_velocity_of_the_primary(batched):
    system = TunedMassDamper()
    values = dict(k_a=[0.02, 0.05, 0.1], c_a=[0.0, 0.01, 0.04]) if batched else dict(k_a=0.05, c_a=0.01)
    p = prepared(system, **values)
    x0 = system.initial_state(p)
    B = 3 if batched else 1
    assert x0.shape == (B, 4) and x0.dtype == torch.float64
    assert x0.tolist() == [[0.0, 0.0, 1.0, 0.0]] * B
    assert system.state_names == ("x1", "x2", "x1_dot", "x2_dot")
    # the initial energy m1 / 2 does not depend on the design
    torch.testing.assert_close(system.energy(x0, p), torch.full((B,), 0.5), rtol=0, atol=1e-15)
    # a batch of gains alone also sets the batch size
    assert system.initial_state(prepared(system, g=[0.0, 0.5])).shape == (2, 4)


def test_defaults_scale_with_the_mass_ratio():
    # RELATIVE in units of m2 omega1^2, 2 m2 omega1 and sqrt(k1 m1); here m1 = 2 kg, k1 = 8 N/m,
    # so omega1 = 2 rad/s, m2 = 0.2 kg
    system = TunedMassDamper(mass_ratio=0.1, m1=2.0, k1=8.0)
    units = {"k_a": 0.2 * 4.0, "c_a": 2 * 0.2 * 2.0, "g": 4.0}
    for name, rel in RELATIVE.items():
        prm = getattr(system, name)
        assert prm.group == ("control" if name == "g" else "structural")
        for key in ("value", "lower", "upper"):
            attr = "nominal" if key == "value" else key
            assert getattr(prm, attr).item() == pytest.approx(rel[key] * units[name], rel=1e-15), (name, key)
    # a number sets the nominal only; a partial mapping keeps the other default entries
    system = TunedMassDamper(k_a=0.04, c_a={"upper": 0.05, "lower": None})
    assert (system.k_a.nominal.item(), system.k_a.lower.item()) == (0.04, pytest.approx(0.25 * 0.05))
    assert (system.c_a.lower.item(), system.c_a.upper.item()) == (0.0, 0.05)


@pytest.mark.parametrize("mass_ratio", [0.01, 0.02, 0.05, 0.1, 0.2])
def test_h2_optimum_lies_well_inside_the_default_bounds(mass_ratio):
    system = TunedMassDamper(mass_ratio=mass_ratio)
    space = tsopt.DesignSpace.for_concept(system, "structural")
    u = space.to_unit(system.h2_optimum())
    assert bool(np.all((u > 0.1) & (u < 0.9))), u
    # and the nominal design is clearly non-optimal (psi >= 20 % above the optimum's)
    opt = {k: torch.tensor(v) for k, v in system.h2_optimum().items()}
    assert system.psi_infinite()[0] > 1.2 * system.psi_infinite(opt)[0]


def test_warburton_formula_and_its_h2_optimality():
    opt = warburton_h2(0.05)
    f = math.sqrt(1.025) / 1.05
    zeta = math.sqrt(0.05 * (1 + 0.0375) / (4 * 1.05 * 1.025))
    assert (opt["f"], opt["zeta"]) == (pytest.approx(f, rel=1e-15), pytest.approx(zeta, rel=1e-15))
    assert opt["k_a"] == pytest.approx(0.05 * f * f, rel=1e-15)
    assert opt["c_a"] == pytest.approx(2 * zeta * 0.05 * f, rel=1e-15)
    # units: k_a = m2 (f omega1)^2, c_a = 2 zeta m2 f omega1 with omega1 = sqrt(k1 / m1) = 2 rad/s
    scaled = warburton_h2(0.05, m1=2.0, k1=8.0)
    assert scaled["k_a"] == pytest.approx(0.1 * 4 * f * f, rel=1e-15)
    assert scaled["c_a"] == pytest.approx(2 * zeta * 0.1 * f * 2.0, rel=1e-15)
    # the closed form minimizes the exact psi_infinite: an independent numerical minimization
    # (Nelder-Mead on the Lyapunov value, no simulation) lands on it: measured 3.4e-8, the
    # resolution of a minimum whose psi changes by ~1e-15 relative over that distance
    for mu in (0.02, 0.1):
        system = TunedMassDamper(mass_ratio=mu)
        ref = system.h2_optimum()

        def psi(v):
            return system.psi_infinite({"k_a": torch.tensor(v[0] * ref["k_a"]), "c_a": torch.tensor(v[1] * ref["c_a"])})[0]

        res = minimize(psi, [0.9, 1.3], method="Nelder-Mead", options=dict(xatol=1e-9, fatol=1e-14))
        np.testing.assert_allclose(res.x, 1.0, rtol=0, atol=1e-6)


# -- equations of motion --------------------------------------------------------------------


def written_out_rhs(x, m1, m2, k1, k_a, c_a, g):
    """The equations of motion as in the class docstring, solved for the accelerations."""
    x1, x2, v1, v2 = x.T
    a1 = (-k1 * x1 - k_a * (x1 - x2) - c_a * (v1 - v2) - g * v1) / m1
    a2 = (k_a * (x1 - x2) + c_a * (v1 - v2)) / m2
    return np.stack([v1, v2, a1, a2], axis=-1)


# fused and generic rhs are the same algebra in a different order on O(1) numbers
RHS_RTOL, RHS_ATOL = 1e-13, 1e-13


@pytest.mark.parametrize("batched_params", [False, True])
def test_fused_rhs_equals_standard_form_and_written_out(batched_params):
    system = TunedMassDamper(mass_ratio=0.1, m1=2.0, k1=3.0)  # m1 != 1 exercises the per-unit-mass terms
    B = 8
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, 1.0, (B, 4))
    if batched_params:
        values = dict(k_a=rng.uniform(0.2, 1.0, B), c_a=rng.uniform(0.0, 0.3, B), g=rng.uniform(0.0, 3.0, B))
    else:
        values = dict(k_a=0.5, c_a=0.1, g=0.7)
    p = prepared(system, **values)
    xt = torch.from_numpy(x)
    fused_t = system.rhs(0.0, xt, p)
    assert isinstance(fused_t, torch.Tensor) and fused_t.shape == (B, 4)
    torch.testing.assert_close(fused_t, AbstractStandardFormSystem.rhs(system, 0.0, xt, p), rtol=RHS_RTOL, atol=RHS_ATOL)
    pn = _to_numpy(p)
    fused_n = system.rhs(0.0, x, pn)
    assert isinstance(fused_n, np.ndarray) and fused_n.shape == (B, 4)
    np.testing.assert_allclose(fused_n, AbstractStandardFormSystem.rhs(system, 0.0, x, pn), rtol=RHS_RTOL, atol=RHS_ATOL)
    np.testing.assert_allclose(fused_n, fused_t.numpy(), rtol=1e-15, atol=1e-15)
    ref = written_out_rhs(x, 2.0, 0.2, 3.0, values["k_a"], values["c_a"], values["g"])
    np.testing.assert_allclose(fused_n, ref, rtol=RHS_RTOL, atol=RHS_ATOL)
    # the linear model x' = A x that psi_infinite / psi_finite use is the same system
    A = system.state_matrix({k: torch.as_tensor(v) for k, v in values.items()})
    assert A.shape == ((B, 4, 4) if batched_params else (1, 4, 4))
    np.testing.assert_allclose(np.einsum("bij,bj->bi", A, x), ref, rtol=RHS_RTOL, atol=RHS_ATOL)


def test_rhs_accepts_complex_states_and_parameters():
    # the forward sensitivities evaluate the rhs at complex arguments (complex step)
    system = TunedMassDamper()
    rng = np.random.default_rng(2)
    x, dx = torch.from_numpy(rng.uniform(-1, 1, (3, 4))), torch.from_numpy(rng.uniform(-1, 1, (3, 4)))
    eps = 1e-20
    p = prepared(system, k_a=0.05, c_a=0.01, g=0.3)
    f = system.rhs(0.0, torch.complex(x, eps * dx), p)
    assert f.is_complex()
    # linear in x: Im f(x + i eps dx) / eps = A dx exactly
    A = system.state_matrix({"k_a": torch.tensor(0.05), "c_a": torch.tensor(0.01), "g": torch.tensor(0.3)})[0]
    np.testing.assert_allclose((f.imag / eps).numpy(), dx.numpy() @ A.T, rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(f.real, system.rhs(0.0, x, p), rtol=1e-15, atol=1e-15)
    # a complex parameter (the tangent direction of c_a): d f / d c_a = [0, 0, -e, e / m2], e = x1' - x2'
    pc = prepared(system, k_a=0.05, c_a=torch.complex(torch.tensor(0.01), torch.tensor(eps)), g=0.3)
    df = system.rhs(0.0, x, pc).imag / eps
    e = x[:, 2] - x[:, 3]
    torch.testing.assert_close(df, torch.stack([0 * e, 0 * e, -e, e / 0.05], dim=-1), rtol=1e-14, atol=1e-14)


# -- energy ---------------------------------------------------------------------------------


def test_energy_is_conserved_without_damping_and_control():
    system = conservative(t_end=100.0)
    t = torch.linspace(0.0, 100.0, 1001)
    tr = tsopt.simulate(system, X1, t_eval=t, solver=TIGHT)
    assert not bool(tr.failed.any()) and tr.x.shape == (1001, 1, 4)
    E = system.energy(tr.x, tr.params).detach()[:, 0]
    assert E[0].item() == 0.5
    drift = ((E - E[0]).abs() / E[0]).max().item()
    # measured 3.5e-10 over 100 s with DOP853 at rtol 1e-10 (dense output included); 3e-9 is
    # ~10x margin and far below the O(1) drift of a wrong term
    assert drift < 3e-9
    # and energy really moves into the absorber (its spring and mass)
    assert (tr.x[:, 0, 1] - tr.x[:, 0, 0]).abs().max() > 1.0
    # undamped, the integral diverges: psi_infinite says so
    assert system.psi_infinite()[0] == math.inf


def test_damping_and_feedback_dissipate_energy():
    # dE/dt = -c_a (x1' - x2')^2 - g x1'^2 <= 0: one design per dissipation path, batched
    system = TunedMassDamper(t_end=50.0)
    t = torch.linspace(0.0, 50.0, 501)
    params = {"c_a": torch.tensor([0.01, 0.0]), "g": torch.tensor([0.0, 0.1])}
    tr = tsopt.simulate(system, X1, params, t_eval=t, solver=TIGHT)
    E = system.energy(tr.x, tr.params).detach()
    # non-increasing up to the integration error (3.5e-10 relative in the undamped case; the
    # measured steps between output points all decrease, by 1.5e-8 N m or more)
    assert bool((E[1:] - E[:-1] <= 1e-9 * E[0]).all())
    assert bool((E[-1] < 0.5 * E[0]).all())


# -- psi against the exact Lyapunov values -----------------------------------------------


def test_simulated_psi_equals_the_lyapunov_value():
    system = TunedMassDamper()
    opt = system.h2_optimum()
    # nominal, the H2 optimum, and both with velocity feedback, batched in one solve
    params = {"k_a": torch.tensor([0.05, opt["k_a"], 0.05, opt["k_a"]]),
              "c_a": torch.tensor([0.025, opt["c_a"], 0.025, opt["c_a"]]),
              "g": torch.tensor([0.0, 0.0, 0.2, 0.2])}
    tr = tsopt.simulate(system, X1, params, solver=TIGHT)
    finite, infinite = system.psi_finite(params), system.psi_infinite(params)
    # the nominal psi is 6.3 m^2 s exactly (Lyapunov solve at rounding), the optimum's 4.4454
    assert infinite[0] == pytest.approx(6.3, rel=1e-13)
    assert infinite[1] == pytest.approx(4.445436397, rel=1e-9)
    # at t_end = 300 s the tail is negligible: measured 2e-13 of psi or less
    np.testing.assert_allclose(finite, infinite, rtol=1e-12)
    # DOP853 at rtol 1e-10 agrees with the exact value to 2.6e-12 (measured); 1e-9 leaves margin
    np.testing.assert_allclose(tr.psi.numpy(), finite, rtol=1e-9)


def test_finite_horizon_formula_with_a_tail_that_matters():
    # t_end = 10 s: 41 % and 11 % of psi_infinite are in the tail (nominal TMD; lighter damping
    # with feedback), and psi_finite still equals the simulation
    system = TunedMassDamper(t_end=10.0)
    params = {"c_a": torch.tensor([0.025, 0.01]), "g": torch.tensor([0.0, 0.1])}
    finite, infinite = system.psi_finite(params), system.psi_infinite(params)
    assert bool(np.all(finite < 0.9 * infinite))
    tr = tsopt.simulate(system, X1, params, solver=TIGHT)
    np.testing.assert_allclose(tr.psi.numpy(), finite, rtol=1e-9)
    # and with another horizon given explicitly
    np.testing.assert_allclose(system.psi_finite(params, t_end=300.0), TunedMassDamper().psi_finite(params), rtol=1e-14)
    with pytest.raises(ValueError, match="asymptotically stable"):
        conservative().psi_finite()


# -- gradients ------------------------------------------------------------------------------


def test_gradient_methods_agree_with_each_other_and_the_exact_one():
    system = TunedMassDamper(t_end=100.0)
    space = tsopt.DesignSpace.for_concept(system, "global")
    assert space.names == ["k_a", "c_a", "g"]
    u = np.array([[0.3, 0.5, 0.1], [0.5, 0.2, 0.0]])  # interior, and on the g bound
    fwd = tsopt.value_and_grad(system, X1, space, u, TIGHT, method="forward")
    fd = tsopt.value_and_grad(system, X1, space, u, TIGHT, method="fd", fd_step=1e-5)
    np.testing.assert_allclose(fwd.psi, fd.psi, rtol=1e-9)
    # central differences in one batched solve: integration noise ~rtol psi / h = 5e-5 on
    # components up to 450; measured agreement 1.1e-7 relative to the largest component
    scale = np.abs(fwd.grad).max()
    np.testing.assert_allclose(fwd.grad, fd.grad, rtol=0, atol=1e-6 * scale)
    # the exact gradient: central differences of the exact finite-horizon psi (no integrator,
    # rounding ~1e-16 psi / h); measured agreement 8.6e-10 relative to the largest component
    h = 1e-6
    exact = np.empty_like(fwd.grad)
    for j in range(space.dim):
        e = np.eye(space.dim)[j] * h
        plus, minus = system.psi_finite(space.from_unit(u + e)), system.psi_finite(space.from_unit(u - e))
        exact[:, j] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(fwd.grad, exact, rtol=0, atol=1e-8 * scale)
    np.testing.assert_allclose(fwd.psi, system.psi_finite(space.from_unit(u)), rtol=1e-9)


# -- acceptance: the structural optimum is Warburton's closed form -------------------------


@pytest.mark.parametrize("mass_ratio", [0.05, 0.1])
def test_lbfgsb_finds_the_closed_form_h2_optimum(mass_ratio):
    # L-BFGS-B's default tolerances (ftol 1e-9, gtol 1e-6) suffice, no tightening needed:
    # measured relative errors in (k_a, c_a) of (4e-8, 3e-8) after 12 simulations at mass
    # ratio 0.05 and (5e-10, 4e-9) after 10 at 0.1
    system = TunedMassDamper(mass_ratio=mass_ratio)
    problem = tsopt.DesignProblem(system, X1, tsopt.DesignSpace.for_concept(system, "structural"))
    result = tsopt.LBFGSB().minimize(problem)
    ref = system.h2_optimum()
    assert result.feasible and result.params["g"] == 0.0
    for key in ("k_a", "c_a"):
        assert result.params[key] == pytest.approx(ref[key], rel=1e-3), key
    psi_opt = system.psi_infinite({k: torch.tensor(v) for k, v in ref.items()})[0]
    assert result.psi == pytest.approx(psi_opt, rel=1e-7)
    assert result.psi_initial > 1.2 * result.psi


def _cfg(overrides):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        return compose("config", overrides=overrides)


def test_command_line_structural_run_finds_the_closed_form_h2_optimum(tmp_path):
    # tsopt system=tmd concept=structural optimizer=lbfgsb system.model.mass_ratio=0.05
    cfg = _cfg(["system=tmd", "concept=structural", "optimizer=lbfgsb", "system.model.mass_ratio=0.05",
                "figures=false", "progress=false"])
    record = run(cfg, output_dir=tmp_path)
    (r,) = record["runs"]
    assert (r["concept"], r["optimizer"]) == ("structural", "lbfgsb")
    ref = warburton_h2(0.05)
    for key in ("k_a", "c_a"):
        assert r["params"][key] == pytest.approx(ref[key], rel=1e-3), key
    assert r["params"]["g"] == 0.0
    assert r["psi_initial_tight"] == pytest.approx(6.3, rel=1e-10)
    assert (tmp_path / "results.json").exists()


def test_config_mass_ratio_moves_the_derived_defaults():
    cfg = _cfg(["system=tmd", "system.model.mass_ratio=0.1", "system.model.c_a.upper=0.1"])
    from hydra.utils import instantiate

    system = instantiate(cfg.system.model)
    assert isinstance(system, TunedMassDamper) and system.t_end == 300.0
    assert system.k_a.nominal.item() == pytest.approx(0.1)
    assert (system.c_a.nominal.item(), system.c_a.upper.item()) == (pytest.approx(0.05), 0.1)
    assert instantiate(cfg.system.criterion).state == "x1"


# -- validation -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(mass_ratio=0.0), "mass_ratio="),
        (dict(mass_ratio=-0.05), "mass_ratio="),
        (dict(mass_ratio=float("nan")), "mass_ratio="),
        (dict(m1=0.0), "m1="),
        (dict(k1=-1.0), "k1="),
        (dict(k1=float("inf")), "k1="),
        (dict(t_end=0.0), "t_end="),
        (dict(k_a={"value": 0.05, "lower": 0.0}), "k_a.lower"),
        (dict(k_a={"value": 0.05, "lower": -0.01}), "k_a.lower"),
        (dict(c_a={"lower": -0.01}), "c_a.lower"),
        (dict(g={"lower": -0.5}), "g.lower"),
        (dict(k_a=1.0), "'k_a'.*outside its bounds"),
        (dict(c_a={"value": 0.01, "upper": 0.0}), "'c_a'.*lower bound"),
        (dict(g={"gain": 1.0}), "'g'.*unknown key"),
    ],
)
def test_bad_inputs_raise_naming_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        TunedMassDamper(**kwargs)


def test_registered_and_exported():
    assert tsopt.TunedMassDamper is TunedMassDamper
    assert isinstance(tsopt.get_system("tmd", mass_ratio=0.1), TunedMassDamper)


@pytest.mark.parametrize("make", [
    lambda: tsopt.DifferentialEvolution(maxiter=60, popsize=10, seed=3),
    lambda: tsopt.DualAnnealing(maxiter=60, seed=3, max_simulations=1500),
], ids=["de", "dual_annealing"])
def test_scipy_global_optimizers_find_the_closed_form_h2_optimum(make):
    """The stochastic baselines of issue 12 (scipy's differential evolution, vectorized: one
    batched solve per generation; dual annealing) land on Warburton's closed form too."""
    system = TunedMassDamper(mass_ratio=0.05)
    problem = tsopt.DesignProblem(system, X1, tsopt.DesignSpace.for_concept(system, "structural"))
    result = make().minimize(problem)
    ref = system.h2_optimum()
    for key in ("k_a", "c_a"):
        assert result.params[key] == pytest.approx(ref[key], rel=2e-3), key
    fresh = tsopt.simulate(system, X1, {k: torch.tensor(v) for k, v in result.params.items()}, solver=TIGHT)
    assert result.psi == pytest.approx(fresh.psi.item(), rel=1e-7)  # the reported psi is the reported design's
    assert result.history[-1]["psi_best"] == result.psi
    assert result.history[-1]["n_simulations"] == result.n_simulations


def test_scipy_global_optimizers_keep_their_budget_and_refuse_resume():
    system = TunedMassDamper(mass_ratio=0.05)
    problem = tsopt.DesignProblem(system, X1, tsopt.DesignSpace.for_concept(system, "structural"))
    de = tsopt.DifferentialEvolution(maxiter=100, popsize=10, max_simulations=50)
    result = de.minimize(problem)
    assert result.stop_reason == "max_simulations=50"
    assert 50 <= result.n_simulations <= 50 + 20  # stops before the batch after the budget
    with pytest.raises(ValueError, match="cannot restore"):
        de.minimize(problem, resume={"x": [0.5, 0.5]})
