"""Each backend object behind the one ``simulate``: the same problem gives the same psi whether it
is simulated to ``t_end``, ended by a final condition at ``t_end`` (the events' rescaled solve),
or solved with second-order tangents (Hessian-vector products); every combination records the
path it ran, and the combinations that cannot run as asked are refused, not replaced."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tsopt
from tsopt.integrate import Solver, simulate
from tsopt.optim.hessian import hessian_vector_product

T_END = 4.0
THETA = tsopt.SquaredStateIntegral("theta")
DESIGNS = {"c": torch.tensor([20.0, 33.0], dtype=torch.float64), "k": torch.tensor([1.0, -2.0], dtype=torch.float64)}
TIGHT = dict(rtol=1e-10, atol=1e-12)
#: Radau is as accurate as the checks need at 1e-8 and takes 3x fewer (Python-driven) steps than at 1e-10
RADAU = dict(method="Radau", rtol=1e-8, atol=1e-10)

#: (solver, expected path of a values solve, of a forward-sensitivity solve or None where refused)
BACKENDS = {
    "numba-dop853": (Solver(**TIGHT), ("numba", "dop853", ""), ("numba", "dop853", "jvp")),
    "numba-radau": (Solver(**RADAU), ("numba", "implicit", ""), ("numba", "implicit", "jvp")),
    "scipy": (Solver(backend="scipy", **TIGHT), ("scipy", "solve_ivp", ""), ("scipy", "solve_ivp", "complex")),
    "torchdiffeq": (Solver(backend="torchdiffeq", method="dopri8", **TIGHT), ("torchdiffeq", "odeint", ""),
                    ("torchdiffeq", "odeint", "complex")),
    "compiled-step": (Solver(backend="torchdiffeq", method="dopri8", compile=True, **TIGHT),
                      ("torchdiffeq", "compiled_step", ""), None),
}


def _pendulum():
    return tsopt.ElasticPendulum(t_end=T_END)


@pytest.mark.parametrize("name", list(BACKENDS))
def test_simulate_records_the_path_of_each_backend(name):
    solver, values_path, forward_path = BACKENDS[name]
    system = _pendulum()
    tr = simulate(system, THETA, DESIGNS, solver=solver)
    assert (tr.path.backend, tr.path.kernel, tr.path.tangents) == values_path
    assert tr.path.method == solver.method and tr.path.gradient == "none" and tr.path.rtol == solver.rtol
    ref = simulate(system, THETA, DESIGNS, solver=Solver(rtol=1e-12, atol=1e-14))
    torch.testing.assert_close(tr.psi, ref.psi, rtol=1e-7, atol=0)  # every backend solves the same problem
    if forward_path is None:
        with pytest.raises(ValueError, match="solver.compile=true"):
            simulate(system, THETA, DESIGNS, solver=solver, sensitivity="forward", wrt=["c", "k"])
        return
    fw = simulate(system, THETA, DESIGNS, solver=solver, sensitivity="forward", wrt=["c", "k"])
    assert (fw.path.backend, fw.path.kernel, fw.path.tangents) == forward_path and fw.path.gradient == "forward"
    reff = simulate(system, THETA, DESIGNS, solver=Solver(rtol=1e-12, atol=1e-14), sensitivity="forward", wrt=["c", "k"])
    for k in ("c", "k"):
        torch.testing.assert_close(fw.dpsi[k], reff.dpsi[k], rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("name", list(BACKENDS))
def test_an_event_at_the_horizon_gives_the_plain_solve(name):
    """A final condition whose root is ``t_end`` itself: the event search, the rescaled solve on the
    same backend and the Newton step give the psi of the plain solve (to the tolerance), with the
    final solve's path recorded."""
    solver, values_path, _ = BACKENDS[name]
    system = _pendulum()
    plain = simulate(system, THETA, DESIGNS, solver=solver)
    at_t_end = tsopt.FinalCondition(expr=f"t - {T_END}", if_missing="fail")
    system_long = tsopt.ElasticPendulum(t_end=1.5 * T_END)  # the event at T_END, inside the horizon
    ev = simulate(system_long, THETA, DESIGNS, solver=solver, final_condition=at_t_end)
    assert ev.event.all() and not ev.failed.any()
    torch.testing.assert_close(ev.t_end, torch.full((2,), T_END, dtype=torch.float64), rtol=1e-9, atol=0)
    torch.testing.assert_close(ev.psi, plain.psi, rtol=1e-6, atol=0)
    assert (ev.path.backend, ev.path.kernel) == values_path[:2]


@pytest.mark.parametrize("solver", [Solver(**TIGHT), Solver(backend="scipy", **TIGHT), Solver(**RADAU)],
                         ids=["numba-dop853", "scipy", "numba-radau"])
def test_second_order_tangents_give_the_psi_and_gradient_of_simulate(solver):
    """Hessian-vector products run through the same backend objects: their psi and gradient equal
    a forward-sensitivity solve's to the tolerance; the path says which backend solved them."""
    system = _pendulum()
    space = tsopt.DesignSpace.for_concept(system, "global")
    u = np.array([[0.3, 0.2, 0.6], [0.5, 0.5, 0.5]])
    hv = hessian_vector_product(system, THETA, space, u, np.eye(3)[[0, 2]], solver=solver, method="second_order")
    ev = tsopt.value_and_grad(system, THETA, space, u, Solver(rtol=1e-12, atol=1e-14), "forward")
    np.testing.assert_allclose(hv.psi, ev.psi, rtol=1e-7)
    np.testing.assert_allclose(hv.grad, ev.grad, rtol=1e-5, atol=1e-9)
    expected = {"numba": "dop853", "scipy": "solve_ivp"}[hv.path.backend]
    assert hv.path.kernel == expected and hv.path.gradient == "second_order"
    assert hv.path.backend == ("numba" if solver.backend == "auto" and solver.method == "DOP853" else "scipy")


REFUSED = [
    (dict(backend="torchdiffeq", method="dopri8", compile=True), "adjoint", "solver.compile=true .*adjoint"),
    (dict(backend="torchdiffeq", method="dopri8", compile=True), "forward", "solver.compile=true .*forward tangents"),
    (dict(), "backprop", "sensitivity='backprop' differentiates through the integrator"),
    (dict(backend="scipy"), "adjoint", "sensitivity='adjoint' differentiates through the integrator"),
]


@pytest.mark.parametrize("settings, sensitivity, message", REFUSED)
def test_combinations_that_cannot_run_as_asked_are_refused(settings, sensitivity, message):
    with pytest.raises(ValueError, match=message):
        simulate(_pendulum(), THETA, solver=Solver(**settings), sensitivity=sensitivity)


def test_a_model_that_does_not_trace_says_why_on_scipy_and_is_refused_on_numba():
    class Branchy(tsopt.ElasticPendulum):
        def rhs(self, t, x, p):
            if (x[..., 1] > 0).all():
                return super().rhs(t, x, p)
            raise AssertionError("r > 0")

    tr = simulate(Branchy(t_end=1.0), THETA)
    assert tr.path.backend == "scipy" and tr.path.note.startswith("the model does not trace")
    with pytest.raises(ValueError, match="solver.backend='numba'.*cannot be compiled"):
        simulate(Branchy(t_end=1.0), THETA, solver=Solver(backend="numba"))
