"""The torch path with compiled steps (``Solver(..., compile=True)``,
:mod:`tsopt.integrate.backends.torch_ode`): the same values and gradients as the default backend
and as torchdiffeq, for a batch, by backprop through the compiled steps.

Each test here compiles at most one step function (inductor, g++; on 2 cores, dopri8 values
~20-40 s without inductor's on-disk cache and ~4 s with it; dopri5 with autograd ~15 s / ~2 s).
The tests share one batch shape (two designs) so that each method and grad mode compiles once.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.optim.gradients import value_and_grad
from tsopt.params import DesignSpace
from tsopt.systems.pendulum import ElasticPendulum

CRITERION = SquaredStateIntegral("theta")
COMPILED = Solver("torchdiffeq", "dopri8", rtol=1e-8, atol=1e-10, compile=True)
EAGER = Solver("torchdiffeq", "dopri8", rtol=1e-8, atol=1e-10)
REFERENCE = Solver(rtol=1e-11, atol=1e-13)
#: two designs (scaled, global concept): Table 3's nominal c = 20, d = 1, k = 1, and c = 19,
#: d = 6.04, k = -2.4; the same as tests/test_sensitivity.py
U = np.array([[1 / 3, 0.9 / 9.9, 0.625], [0.3, 0.6, 0.2]])
#: psi and gradients at rtol 1e-8 against the rtol 1e-11 reference, t_end = 10 s: measured
#: psi <= 3.5e-9, gradients (norm-wise) <= 9e-9 for the compiled dopri8, as torchdiffeq's own
#: (tests/test_sensitivity.py: backprop 1.6e-7 through its interpolated end value); 1e-6 as
#: there. A wrong tableau coefficient or a dropped stage is off by > 1e-4.
PSI_RTOL = GRAD_RTOL = 1e-6
#: compiled against eager torchdiffeq, the same method at the same tolerance: rounding moves
#: the step sequence (the first steps' error estimates are rounding noise), so they agree to
#: the solver's accuracy, not bit for bit; measured <= 1e-9 relative.
SAME_METHOD_RTOL = 1e-7


def rel_err(g, ref):
    g, ref = np.asarray(g), np.asarray(ref)
    return float(np.abs(g - ref).max() / np.abs(ref).max())


@pytest.fixture(scope="module")
def pendulum():
    system = ElasticPendulum(t_end=10.0)
    space = DesignSpace.for_concept(system, "global")
    params = {k: v.detach().clone() for k, v in space.from_unit(U).items()}
    ref = value_and_grad(system, CRITERION, space, U, REFERENCE, "forward")
    assert not ref.failed.any()
    return system, space, params, ref


def test_compiled_batch_agrees_with_default_backend_and_torchdiffeq(pendulum):
    system, _, params, ref = pendulum
    t_eval = torch.linspace(0.0, 10.0, 11)
    tr = simulate(system, CRITERION, params, t_eval=t_eval, solver=COMPILED)
    assert tr.psi.shape == (2,) and tr.x.shape == (11, 2, 4) and tr.reasons == ["", ""]
    np.testing.assert_allclose(tr.psi.numpy(), ref.psi, rtol=PSI_RTOL)
    default = simulate(system, CRITERION, params, t_eval=t_eval, solver=REFERENCE)
    # the steps land on every output time, so the trajectory is as accurate as psi
    assert rel_err(tr.x.numpy(), default.x.numpy()) < PSI_RTOL
    eager = simulate(system, CRITERION, params, t_eval=t_eval, solver=EAGER)
    np.testing.assert_allclose(tr.psi.numpy(), eager.psi.numpy(), rtol=SAME_METHOD_RTOL)
    assert abs(tr.nfev - eager.nfev) <= 0.05 * eager.nfev  # the same method: the same work
    assert not tr.psi.requires_grad


@pytest.mark.parametrize("method", ["dopri5", pytest.param("dopri8", marks=pytest.mark.slow)])
def test_compiled_backprop_gradient_agrees_with_forward_sensitivities(pendulum, method):
    # the same compiled code for every tableau; dopri5's step compiles with its backward in
    # half dopri8's time (~15 s against ~30 s without inductor's cache), so it is the default
    # test and dopri8 the slow one (measured gradient errors: dopri5 7e-8, dopri8 9e-9)
    system, space, _, ref = pendulum
    ev = value_and_grad(system, CRITERION, space, U, dataclasses.replace(COMPILED, method=method), "backprop")
    assert ev.grad.shape == (2, 3) and not ev.failed.any()
    for i in range(2):
        assert rel_err(ev.grad[i], ref.grad[i]) < GRAD_RTOL
    np.testing.assert_allclose(ev.psi, ref.psi, rtol=PSI_RTOL)
    assert rel_err(ev.grad[0], ev.grad[1]) > 0.1  # the two designs really differ


@pytest.mark.slow
def test_compiled_backprop_agrees_t100():
    # issue 9's criterion (t_end = 100 s): backprop through ~700 compiled dopri8 steps against
    # the forward sensitivities; eager torchdiffeq measured 5.1e-8 (tests/test_sensitivity.py)
    system = ElasticPendulum(t_end=100.0)
    space = DesignSpace.for_concept(system, "global")
    ref = value_and_grad(system, CRITERION, space, U[0], REFERENCE, "forward")
    ev = value_and_grad(system, CRITERION, space, U[0], COMPILED, "backprop")
    assert rel_err(ev.grad[0], ref.grad[0]) < GRAD_RTOL
    assert ev.psi[0] == pytest.approx(ref.psi[0], rel=PSI_RTOL)


def test_compiled_failure_is_a_value(pendulum):
    system, _, params, _ = pendulum
    tr = simulate(system, CRITERION, params, solver=Solver("torchdiffeq", "dopri8", max_steps=3, compile=True))
    assert tr.failed.all() and torch.isnan(tr.psi).all()
    assert all("max_num_steps exceeded" in r for r in tr.reasons)


@pytest.mark.parametrize("sensitivity", ["adjoint", "forward"])
def test_compile_with_a_method_it_cannot_compile_is_refused_not_replaced(sensitivity):
    """The compiled steps serve values and backprop; the adjoint and forward tangents would run on
    eager torchdiffeq: refused with one line naming the setting, nothing silently replaced."""
    system = ElasticPendulum(t_end=1.0)
    space = DesignSpace.for_concept(system, "global")
    with pytest.raises(ValueError, match=f"solver.compile=true .*{sensitivity}.* set solver.compile=false"):
        value_and_grad(system, CRITERION, space, U[0], COMPILED, sensitivity)
    tr = simulate(system, CRITERION, solver=COMPILED, sensitivity="backprop")
    assert tr.path.kernel == "compiled_step" and tr.path.gradient == "backprop"


@pytest.mark.parametrize("kwargs", [
    dict(backend="scipy", method="DOP853"),
    dict(backend="torchdiffeq", method="rk4"),
    dict(backend="torchdiffeq", method="dopri8", options={"first_step": 0.1}),
    dict(backend="numba", method="DOP853"),
])
def test_compile_needs_an_adaptive_torchdiffeq_method(kwargs):
    with pytest.raises(ValueError, match="solver.compile=true needs"):
        Solver(compile=True, **kwargs)
    with pytest.raises(ValueError, match="solver.compile"):
        Solver(backend="torchdiffeq", method="dopri8", compile="yes")
