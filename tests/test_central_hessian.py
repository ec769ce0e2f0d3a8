"""tsopt.optim.hessian.central_hessian, the yardstick of the exact Hessian methods, against
Hessians known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tsopt
from tsopt.dynamics.base import namespace, stack_last
from tsopt.optim.hessian import central_hessian
from tsopt.params import make_parameter

TIGHT = tsopt.Solver(backend="scipy", rtol=1e-12, atol=1e-14)
T = 2.0  # s


class Decay(tsopt.AbstractSystem):
    """``x' = -a x``, ``x(0) = b``: with psi = int_0^T x^2 dt, ``b^2 (1 - exp(-2 a T)) / (2 a)``."""

    state_names = ("x",)

    def __init__(self) -> None:
        super().__init__()
        self.t_end = T
        self.a = make_parameter(None, dict(value=0.8, lower=0.2, upper=2.0), name="a", unit="1/s", group="structural")
        self.b = make_parameter(None, dict(value=1.0, lower=0.5, upper=2.0), name="b", unit="m", group="control")

    def initial_state(self, p):
        shape = torch.broadcast_shapes(*(v.shape for v in p.values()))
        return (p["b"] + torch.zeros(shape, dtype=torch.float64)).reshape(-1, 1)

    def rhs(self, t, x, p):
        return stack_last(namespace(x), [-p["a"] * x[..., 0]])


class Quadratic(tsopt.AbstractCriterion):
    """``psi = 3 a^2 - 2 a b + 5 b^2 + a`` (the terminal part only): central differences of its
    gradient are exact up to rounding."""

    def terminal(self, t_end, x_end, p):
        a, b = p["a"], p["b"]
        return 3.0 * a * a - 2.0 * a * b + 5.0 * b * b + a + 0.0 * x_end[..., 0]


def _scaled(space, H_p):
    s = np.asarray(space.scale())
    return s[:, None] * H_p * s[None, :]  # u -> p is affine: H_u = diag(s) H_p diag(s)


def test_quadratic_criterion_exactly():
    system = Decay()
    space = tsopt.DesignSpace.for_concept(system, "global")
    assert space.names == ["a", "b"]
    H = central_hessian(system, Quadratic(), space, np.array([0.3, 0.6]), TIGHT)
    np.testing.assert_allclose(H, _scaled(space, np.array([[6.0, -2.0], [-2.0, 10.0]])), rtol=1e-8, atol=0)


@pytest.mark.parametrize("u", [[0.2, 0.7], [0.8, 0.1]])
def test_integral_criterion_against_the_closed_form(u):
    """A non-polynomial psi(a, b) with a cross term, integrated at rtol 1e-12: exact to ~1e-12
    at the default step, and the error falls as step^4 (Richardson's extrapolation; a plain
    central difference falls as step^2)."""
    system = Decay()
    space = tsopt.DesignSpace.for_concept(system, "global")
    criterion = tsopt.SquaredStateIntegral("x")
    lower = torch.tensor([lo for lo, _ in space.bounds()], dtype=torch.float64)
    scale = torch.tensor(space.scale(), dtype=torch.float64)

    def psi(uu):
        a, b = lower + uu * scale
        return b * b * (1.0 - torch.exp(-2.0 * a * T)) / (2.0 * a)

    exact = torch.autograd.functional.hessian(psi, torch.tensor(u, dtype=torch.float64)).numpy()
    assert np.abs(exact[0, 1]) > 0.1 * np.abs(exact).max()  # the cross term counts

    def err(**kw):
        H = central_hessian(system, criterion, space, np.array(u), TIGHT, **kw)
        return np.linalg.norm(H - exact) / np.linalg.norm(exact)

    assert err() < 1e-9  # measured 1.7e-12 and 1.9e-12
    # steps 0.1 and 0.05, where truncation dominates: measured 16.1x and 16.1x
    assert 12 < err(step=0.1) / err(step=0.05) < 20


def test_refuses_a_batch_and_a_failed_stencil():
    system = Decay()
    space = tsopt.DesignSpace.for_concept(system, "global")
    with pytest.raises(ValueError, match=r"one design of shape \(2,\)"):
        central_hessian(system, Quadratic(), space, np.zeros((3, 2)), TIGHT)
    with pytest.raises(ValueError, match="a simulation of the stencil failed"):
        central_hessian(system, Quadratic(), space, np.array([np.nan, 0.5]), TIGHT)
