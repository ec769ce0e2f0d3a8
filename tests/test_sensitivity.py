"""Gradients d psi / d u of the pendulum criterion by every method, against one reference.

The reference is the forward (complex-step sensitivity equation) gradient on the scipy backend
at rtol 1e-11: its error is ~1e-9 relative and it is cheap. Agreement is measured norm-wise,
``max|g - g_ref| / max|g_ref|``, the accuracy of the gradient as a search direction (a
component near zero is not required to match to 1e-6 of itself).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tsopt
from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.optim.gradients import value_and_grad
from tsopt.params import DesignSpace
from tsopt.systems.pendulum import ElasticPendulum

CRITERION = SquaredStateIntegral("theta")
REFERENCE = Solver(rtol=1e-11, atol=1e-13)
SCIPY = Solver(rtol=1e-8, atol=1e-10)
DOPRI8 = Solver(backend="torchdiffeq", method="dopri8", rtol=1e-8, atol=1e-10)
FD = Solver(rtol=1e-10, atol=1e-12)  # fd needs a tight solve: its step is 1e-5
#: Central differences in u with step 1e-5: truncation ~h^2 g''' is measured 1e-8 relative at
#: the nominal design (1.2e-6 with the default 1e-4, scaling as h^2: the d-direction is
#: strongly curved near d's lower bound); the 2h+1 designs share one batched solve, so the
#: integration error cancels and rtol 1e-10 leaves rounding ~1e-10 psi / 1e-5 = 1e-5 absolute.
FD_STEP = 1e-5

NOMINAL = np.array([1 / 3, 0.9 / 9.9, 0.625])  # Table 3: c = 20, d = 1, k = 1
OTHER = np.array([0.3, 0.6, 0.2])  # c = 19, d = 6.04, k = -2.4

#: Gradient tolerance at rtol 1e-8 (forward / backprop / fd). Measured against the reference
#: at t_end = 10 s: forward-scipy 1e-9, fd 6e-9, forward-dopri8 9e-8, backprop 1.6e-7 (the
#: torchdiffeq methods see psi(t_end) through dopri8's 4th-order dense-output interpolant);
#: at t_end = 100 s all are below 5e-8. 1e-6 keeps >6x margin.
GRAD_RTOL = 1e-6
#: psi itself agrees across methods to the solver accuracy: measured <= 1.3e-7 relative
#: (torchdiffeq's interpolated end value again); 1e-6.
PSI_RTOL = 1e-6

METHODS = {
    "forward-scipy": ("forward", SCIPY),
    "forward-dopri8": ("forward", DOPRI8),
    "backprop-dopri8": ("backprop", DOPRI8),
    "fd-scipy": ("fd", FD),
}


def rel_err(g, ref):
    g, ref = np.asarray(g), np.asarray(ref)
    return float(np.abs(g - ref).max() / np.abs(ref).max())


def evaluate(system, space, u, method):
    how, solver = METHODS[method] if method in METHODS else method
    return value_and_grad(system, CRITERION, space, u, solver, how, fd_step=FD_STEP)


@pytest.fixture(scope="module")
def pendulum10():
    system = ElasticPendulum(t_end=10.0)
    return system, DesignSpace.for_concept(system, "global")


@pytest.fixture(scope="module")
def reference10(pendulum10):
    system, space = pendulum10
    ev = value_and_grad(system, CRITERION, space, np.stack([NOMINAL, OTHER]), REFERENCE, "forward")
    assert not ev.failed.any()
    return {"nominal": (ev.psi[0], ev.grad[0]), "other": (ev.psi[1], ev.grad[1])}


POINTS = {"nominal": NOMINAL, "other": OTHER}


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("point", list(POINTS))
def test_gradient_methods_agree_t10(pendulum10, reference10, method, point):
    system, space = pendulum10
    psi_ref, g_ref = reference10[point]
    ev = evaluate(system, space, POINTS[point], method)
    assert ev.grad.shape == (1, 3) and ev.psi.shape == (1,)
    assert not ev.failed.any() and ev.reasons == [""]
    assert rel_err(ev.grad[0], g_ref) < GRAD_RTOL
    assert ev.psi[0] == pytest.approx(psi_ref, rel=PSI_RTOL)
    assert ev.n_simulations == (7 if method.startswith("fd") else 1)  # 2h + 1 designs for fd


def test_reference_gradient_is_not_degenerate(reference10):
    # every component matters at the nominal design, so the comparisons test all three
    _, g = reference10["nominal"]
    assert np.all(np.abs(g) > 0.1)
    # an independent scipy script of eqs. (33)-(34), (41)-(42), rtol 1e-12, central fd h = 1e-4:
    # [1.5008033, -1.9793732, -0.1689516]
    np.testing.assert_allclose(g, [1.5008035, -1.9793719, -0.1689516], rtol=1e-6)


# -- adjoint --------------------------------------------------------------------------------

#: The adjoint re-integrates the state backward from each output point of its forward pass.
#: Before issue 9 torchdiffeq read those points off dopri8's 4th-order interpolant on both
#: passes (gradient error 2e-5 at rtol 1e-8, 201-point grid); with steps landing on the grid
#: (``step_t`` on both passes) it is as accurate as the forward sensitivities: 1e-7, the
#: issue's bound, at the default dopri8 tolerance (measured 3.2e-11 at t_end = 10 s, 3.8e-8 at
#: 100 s against the rtol 1e-12 reference).
ADJOINT_RTOL = 1e-7
DOPRI8 = Solver(backend="torchdiffeq", method="dopri8", rtol=1e-8, atol=1e-10)  # conf/solver/dopri8.yaml


@pytest.mark.parametrize("point", ["nominal", pytest.param("other", marks=pytest.mark.slow)])  # ~20 s each
def test_adjoint_agrees_with_forward_sensitivities_at_the_default_tolerance(point):
    """Issue 9: torchdiffeq's backward pass took no options (adjoint_options replaced them),
    so it interpolated at every grid point: 5e-5 off. Fails with that code by 100x. On the
    full criterion (t_end = 100 s; ~10 s each): measured 3.8e-8 (nominal), 1.9e-8 (other).
    A denser grid than the steps is no better at this tolerance: at t_end = 20 s the same
    201 points give 2.2e-7 at the other point (51 points: 7e-9, 801: 7e-13)."""
    system = ElasticPendulum(t_end=100.0)
    space = DesignSpace.for_concept(system, "global")
    fwd = value_and_grad(system, CRITERION, space, POINTS[point], Solver(), "forward")
    adj = value_and_grad(system, CRITERION, space, POINTS[point], DOPRI8, "adjoint")
    assert not adj.failed.any()
    assert rel_err(adj.grad[0], fwd.grad[0]) < ADJOINT_RTOL


@pytest.mark.parametrize("point", list(POINTS))
def test_adjoint_gradient_agrees_t5(point):
    system = ElasticPendulum(t_end=5.0)
    space = DesignSpace.for_concept(system, "global")
    ref = value_and_grad(system, CRITERION, space, POINTS[point], REFERENCE, "forward")
    solver = Solver(backend="torchdiffeq", method="dopri8", rtol=1e-10, atol=1e-12, adjoint_grid=26)
    ev = value_and_grad(system, CRITERION, space, POINTS[point], solver, "adjoint")
    assert not ev.failed.any()
    assert rel_err(ev.grad[0], ref.grad[0]) < ADJOINT_RTOL
    assert ev.psi[0] == pytest.approx(ref.psi[0], rel=PSI_RTOL)


# -- the full criterion, t_end = 100 s -------------------------------------------------------


@pytest.fixture(scope="module")
def pendulum100():
    system = ElasticPendulum()
    assert system.t_end == 100.0
    space = DesignSpace.for_concept(system, "global")
    ref = value_and_grad(system, CRITERION, space, NOMINAL, REFERENCE, "forward")
    return system, space, ref


@pytest.mark.parametrize("method", ["forward-scipy", "fd-scipy", "forward-dopri8"])
def test_gradient_methods_agree_t100(pendulum100, method):
    # measured against the reference: forward-scipy 7.0e-9, fd 1.3e-8, forward-dopri8 1.8e-8
    system, space, ref = pendulum100
    ev = evaluate(system, space, NOMINAL, method)
    assert rel_err(ev.grad[0], ref.grad[0]) < GRAD_RTOL
    assert ev.psi[0] == pytest.approx(ref.psi[0], rel=PSI_RTOL)
    assert ev.psi[0] == pytest.approx(1.2762805, rel=1e-6)  # psi of the original design (independent script: 1.27628046)


def test_backprop_gradient_agrees_t100(pendulum100):
    # the most expensive default test (~6 s idle, ~20 s on a loaded machine): reverse mode
    # through ~10^4 dopri8 stages over the full criterion; measured 5.1e-8
    system, space, ref = pendulum100
    ev = evaluate(system, space, NOMINAL, "backprop-dopri8")
    assert rel_err(ev.grad[0], ref.grad[0]) < GRAD_RTOL
    assert ev.psi[0] == pytest.approx(ref.psi[0], rel=PSI_RTOL)


# -- batches and concepts --------------------------------------------------------------------


def test_batched_forward_sensitivities_equal_one_by_one(pendulum10):
    system, space = pendulum10
    U = np.stack([NOMINAL, OTHER, [1.0, 0.0035, 1.0]])  # the last: Table 4's global optimum
    solver = Solver(rtol=1e-10, atol=1e-12)
    batch = value_and_grad(system, CRITERION, space, U, solver, "forward")
    assert batch.grad.shape == (3, 3) and batch.psi.shape == (3,)
    for i in range(3):
        solo = value_and_grad(system, CRITERION, space, U[i], solver, "forward")
        # RMS error norm over the batch: different steps, solver-accuracy agreement; measured
        # up to 1.6e-9 (grad, Table 4's global design, |dpsi/du| ~ 33) and 7e-12 (psi) at
        # rtol 1e-10; 1e-8 keeps margin
        assert rel_err(batch.grad[i], solo.grad[0]) < 1e-8
        assert batch.psi[i] == pytest.approx(solo.psi[0], rel=1e-9)
    assert rel_err(batch.grad[0], batch.grad[2]) > 0.1  # the designs really differ


@pytest.fixture(scope="module")
def controller10():
    system = ElasticPendulum(t_end=10.0)
    return system, DesignSpace.for_concept(system, "controller")


@pytest.mark.parametrize("method", ["forward-scipy", "fd-scipy", "backprop-dopri8"])
@pytest.mark.parametrize("u", [0.625, 0.2], ids=["k=1", "k=-2.4"])
def test_controller_concept_gradient(controller10, method, u):
    # only k is free, and the initial state does not depend on k: the sensitivity of x0 is
    # zero (a real start in the complex-step solve) and psi depends on k through the rhs alone
    system, space = controller10
    ref = value_and_grad(system, CRITERION, space, [u], REFERENCE, "forward")
    ev = evaluate(system, space, np.array([u]), method)
    assert ev.grad.shape == (1, 1)
    # measured <= 1.8e-8 for all three methods at both points
    assert rel_err(ev.grad[0], ref.grad[0]) < GRAD_RTOL
    assert ev.psi[0] == pytest.approx(ref.psi[0], rel=PSI_RTOL)
    assert abs(ref.grad[0, 0]) > 0.1


def test_controller_gradient_is_the_k_component_of_the_global_one(pendulum10, controller10, reference10):
    system, space = controller10
    ev = value_and_grad(system, CRITERION, space, [NOMINAL[2]], REFERENCE, "forward")
    _, g_global = reference10["nominal"]
    # same design, same scale (8 m/(s rad^2)) for k; separate solves at rtol 1e-11: measured
    # 2.5e-13 apart
    assert ev.grad[0, 0] == pytest.approx(g_global[2], rel=1e-8)


def test_forward_sensitivity_of_the_trajectory_matches_fd():
    # dx/dc over the whole trajectory, not only d psi: the state sensitivities themselves
    system = ElasticPendulum(t_end=3.0)
    t = torch.linspace(0.0, 3.0, 31)
    solver = Solver(rtol=1e-11, atol=1e-13)
    tr = simulate(system, CRITERION, {"c": torch.tensor(20.0)}, t_eval=t, solver=solver, sensitivity="forward", wrt=["c"])
    h = 1e-4
    both = simulate(system, CRITERION, {"c": torch.tensor([20.0 + h, 20.0 - h])}, t_eval=t, solver=solver)
    fd = (both.x[:, 0] - both.x[:, 1]) / (2 * h)
    # central difference in c with h = 1e-4 (c ~ 20): truncation ~h^2 x''' ~ 1e-8; shared steps
    torch.testing.assert_close(tr.dx["c"][:, 0], fd, rtol=1e-6, atol=1e-6)
    assert tr.dx["c"].abs().max() > 0.01


# -- errors and failed designs ---------------------------------------------------------------


def test_unknown_method_raises(pendulum10):
    system, space = pendulum10
    with pytest.raises(ValueError, match="newton"):
        value_and_grad(system, CRITERION, space, NOMINAL, SCIPY, "newton")


@pytest.mark.parametrize("method", ["backprop", "adjoint"])
def test_reverse_modes_need_torchdiffeq(pendulum10, method):
    system, space = pendulum10
    with pytest.raises(ValueError, match="torchdiffeq"):
        value_and_grad(system, CRITERION, space, NOMINAL, SCIPY, method)


@pytest.mark.parametrize("method", ["forward", "fd"])
def test_failed_member_is_reported_and_others_keep_their_gradient(pendulum10, reference10, method):
    system, space = pendulum10
    collapsing = space.to_unit({"c": 40.0, "d": 0.1, "k": -4.0})  # r -> r_min at t ~ 6 s
    solver = FD if method == "fd" else SCIPY
    ev = value_and_grad(system, CRITERION, space, np.stack([NOMINAL, collapsing]), solver, method, fd_step=FD_STEP)
    assert ev.failed.tolist() == [False, True]
    assert np.isnan(ev.psi[1]) and ev.reasons[1]
    if method == "forward":
        assert np.isnan(ev.grad[1]).all()
    _, g_ref = reference10["nominal"]
    assert rel_err(ev.grad[0], g_ref) < GRAD_RTOL


def test_adjoint_keeps_its_fine_grid_when_only_the_end_is_asked_for():
    """simulate(t_eval=[0, T], sensitivity="adjoint") used only the asked times as the adjoint's
    grid, and the backward re-integration of a damped chain over one 20 s interval gave
    d psi / d k1 = -9.8 against -19.75. The asked times are now merged into Solver.adjoint_grid's,
    and the outputs are still exactly the asked times. Measured here (dopri5, rtol 1e-6): on the
    merged 11-point grid 9e-6 and 2e-5 off (k1, k2); on the asked times alone (adjoint_grid=2)
    10 % and 0.14 % off. The time is the grid's (~0.3 s per interval), not the tolerance's."""
    from tsopt.systems.tss import TetheredSatelliteSystem, TSSEnergyCriterion

    def model():
        return TetheredSatelliteSystem(n=3, t_end=20.0, L_T=20e3, rho_T=0.3e-3, M_P=170.0, EA=31548.6, D=2500.0,
                                       control="longitudinal", normalized_gains=True, winch_reference="equilibrium",
                                       k1={"value": 0.0, "lower": -0.5, "upper": 10.0},
                                       k2={"value": 10.0, "lower": 0.0, "upper": 1000.0},
                                       in_plane_deg=40.0, longitudinal_m=5.0)

    crit = TSSEnergyCriterion()
    solver = tsopt.Solver("torchdiffeq", "dopri5", rtol=1e-6, atol=1e-6, adjoint_grid=11)
    ref = tsopt.simulate(model(), crit, solver=tsopt.Solver(rtol=1e-12, atol=1e-10), sensitivity="forward", wrt=["k1", "k2"])
    for t_eval in ([0.0, 7.0, 20.0],):  # the end and one inner time (off the grid) asked for
        m = model()
        tsopt.DesignSpace.for_concept(m, "controller")
        tr = tsopt.simulate(m, crit, t_eval=t_eval, solver=solver, sensitivity="adjoint")
        assert tr.t.tolist() == t_eval and tr.x.shape[0] == len(t_eval)
        tr.psi.sum().backward()
        for k in ("k1", "k2"):
            assert getattr(m, k).grad.item() == pytest.approx(ref.dpsi[k].item(), rel=1e-4), (t_eval, k)
