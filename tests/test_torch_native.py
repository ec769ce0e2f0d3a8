"""The design parameters are the leaves of the gradient: torch-native use of a model."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch

import tsopt
from tsopt.params import BoundedParameter

TIGHT = tsopt.Solver(rtol=1e-10, atol=1e-12)
DOPRI8 = tsopt.Solver("torchdiffeq", "dopri8", rtol=1e-10, atol=1e-12)
# the same rtol-1e-10 solves by forward sensitivities and backprop agree to ~5e-10 relative
# (measured); 1e-6 leaves margin and still catches a wrong chain rule. The continuous adjoint is
# less accurate at the same tolerance (measured 2.6e-6; the engine issue tracks it): 1e-5.
RTOL, RTOL_ADJOINT = 1e-6, 1e-5


def grads(model):
    return np.array([model.c.grad.item(), model.d.grad.item(), model.k.grad.item()])


METHODS = [("forward", TIGHT), ("backprop", DOPRI8), ("adjoint", DOPRI8)]


@pytest.fixture(scope="module")
def model_gradients():
    """``{method: (model, psi, grads)}``: one fresh model per method, psi.sum().backward() once."""
    out = {}
    for method, solver in METHODS:
        model = tsopt.ElasticPendulum(t_end=10.0)
        traj = tsopt.simulate(model, tsopt.SquaredStateIntegral("theta"), solver=solver, sensitivity=method)
        traj.psi.sum().backward()
        out[method] = (model, traj.psi.item(), grads(model))
    return out


@pytest.mark.parametrize("method", [m for m, _ in METHODS])
def test_gradient_lands_in_the_model_parameters(model_gradients, method):
    model, psi, g = model_gradients[method]
    assert isinstance(model.c, BoundedParameter) and isinstance(model.c, torch.nn.Parameter)
    # reference: central finite differences in the scaled coordinates of the global concept,
    # divided by the box widths (30, 9.9, 8) -> physical units
    space = tsopt.DesignSpace.for_concept(tsopt.ElasticPendulum(t_end=10.0), "global")
    ev = tsopt.value_and_grad(space.module, tsopt.SquaredStateIntegral("theta"), space, space.start(), TIGHT, "fd")
    np.testing.assert_allclose(g, ev.grad[0] / space.scale(), rtol=2e-5)  # fd ~1e-7, adjoint 2.6e-6
    assert psi == pytest.approx(0.5190340, rel=1e-6)


def test_all_methods_give_the_same_model_gradient(model_gradients):
    got = {m: g for m, (_, _, g) in model_gradients.items()}
    np.testing.assert_allclose(got["backprop"], got["forward"], rtol=RTOL)
    np.testing.assert_allclose(got["adjoint"], got["forward"], rtol=RTOL_ADJOINT)


def test_frozen_parameters_get_no_gradient():
    model = tsopt.ElasticPendulum(t_end=5.0)
    space = tsopt.DesignSpace.for_concept(model, "controller")  # frees k only
    tsopt.simulate(model, tsopt.SquaredStateIntegral("theta"), sensitivity="forward").psi.sum().backward()
    assert model.c.grad is None and model.d.grad is None and model.k.grad is not None
    assert [p is model.k for p in space.parameters()] == [True]


def test_torch_optim_with_bounds_respected():
    # Adam on the controller gain, projected into Table 3's bounds after each step: the
    # gradient descends, and a step that would leave the box is clamped onto the bound
    model = tsopt.ElasticPendulum(t_end=10.0)
    space = tsopt.DesignSpace.for_concept(model, "controller")
    criterion = tsopt.SquaredStateIntegral("theta")
    opt = torch.optim.Adam(space.parameters(), lr=1.0)  # m/(s rad^2) per step: large on purpose
    psi = []
    for _ in range(8):
        opt.zero_grad()
        traj = tsopt.simulate(model, criterion, sensitivity="forward")
        traj.psi.sum().backward()
        psi.append(traj.psi.item())
        opt.step()
        space.clamp_()
        assert -4.0 <= model.k.item() <= 4.0
    # at t_end = 10 s psi falls with k over the whole box (scanned), so Adam runs onto k = 4
    assert model.k.item() == 4.0
    assert psi[-1] < 0.95 * psi[0]
    # the design the module holds is what the scaled coordinates see
    np.testing.assert_allclose(space.unit_values(), [1.0])


def test_bounded_parameter_survives_copy_pickle_and_dtype_moves():
    model = tsopt.ElasticPendulum()
    with torch.no_grad():
        model.c.fill_(33.0)
    for other in (copy.deepcopy(model), pickle.loads(pickle.dumps(model)), model.to(torch.float64)):
        assert isinstance(other.c, BoundedParameter)
        assert other.c.item() == 33.0 and other.c.nominal.item() == 20.0
        assert (other.c.lower.item(), other.c.upper.item(), other.c.unit, other.c.group) == (10.0, 40.0, "N/m", "structural")


def test_the_model_is_a_plain_ode_function_for_torchdiffeq():
    # AbstractSystem.forward(t, x): the right-hand side at the module's own parameter values, so
    # torchdiffeq.odeint(model, x0, t) works without tsopt's simulate and gives its trajectory
    import torchdiffeq

    model = tsopt.ElasticPendulum(t_end=2.0)
    t = torch.linspace(0.0, 2.0, 5, dtype=torch.float64)
    x0 = model.initial_state(model.prepare(model.values()))
    plain = torchdiffeq.odeint(model, x0, t, method="dopri8", rtol=1e-10, atol=1e-12)
    ours = tsopt.simulate(model, None, t_eval=t, solver=TIGHT)
    # measured 3.9e-7: torchdiffeq evaluates output points with dopri8's 4th-order interpolant
    # (see tests/test_pendulum.py); 1e-5 leaves margin, far below a wrong right-hand side (~1e-1)
    torch.testing.assert_close(plain.detach(), ours.x, rtol=1e-5, atol=1e-5)
    # and the gradient of a plain odeint output reaches the parameters too
    plain[-1, 0, 0].backward()
    assert model.c.grad is not None and torch.isfinite(model.c.grad)
