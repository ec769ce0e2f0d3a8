"""A design problem with known minima, for the global searches (restarts, multi-start, screen).

``Wells`` is a one-state model ``x' = w(p)``, ``x(0) = 0`` over one second, so ``x(1) = w(p)``
and ``psi = int_0^1 x^2 dt = w(p)^2 / 3`` exactly (any Runge-Kutta method integrates a constant
right-hand side without error): the optimizers meet ``w`` through the engine, as they meet a model.
``w(u) = 2 - sum_i a_i exp(-|u - c_i|^2 / (2 s_i^2))`` on the unit cube of three design
parameters ``u`` is a sum of Gaussian wells (``w > 0`` everywhere, so psi's minima are ``w``'s):
the deepest well is narrow and in a corner, the wide shallow ones hold most of the box, as the
pendulum's global concept does (its best basin is a corner, `experiments/optimizers/README.md`).
"""

from __future__ import annotations

import numpy as np
import torch

import tsopt
from tsopt.dynamics.base import AbstractSystem
from tsopt.params import make_parameter

#: (depth a, centre c, width s): the global minimum is the first
WELLS = (
    (1.5, (0.92, 0.08, 0.9), 0.06),
    (1.0, (0.3, 0.6, 0.4), 0.2),
    (0.9, (0.75, 0.8, 0.2), 0.18),
    (0.9, (0.1, 0.1, 0.1), 0.1),
)
NAMES = ("u1", "u2", "u3")


def w_of(U) -> np.ndarray:
    """``w`` of scaled designs ``(B, 3)`` in numpy (the exact psi is ``w**2 / 3``)."""
    U = np.atleast_2d(np.asarray(U, dtype=float))
    out = np.full(len(U), 2.0)
    for a, c, s in WELLS:
        out -= a * np.exp(-np.sum((U - np.asarray(c)) ** 2, axis=1) / (2 * s**2))
    return out


def minima() -> np.ndarray:
    """The local minima of ``w`` in the unit cube ``(4, 3)``, found by polishing from each centre."""
    from scipy.optimize import minimize

    return np.array([minimize(lambda u: w_of(u[None])[0], np.asarray(c), bounds=[(0, 1)] * 3,
                              method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12}).x for _, c, _ in WELLS])


class Wells(AbstractSystem):
    state_names = ("x",)
    t_end = 1.0

    def __init__(self) -> None:
        super().__init__()
        for name in NAMES:
            setattr(self, name, make_parameter(0.5, {"value": 0.5, "lower": 0.0, "upper": 1.0}, name=name, unit="-"))

    def initial_state(self, p):
        shapes = [p[k].shape for k in NAMES]
        B = torch.broadcast_shapes(*shapes)
        return torch.zeros((B[0] if B else 1), 1, dtype=torch.float64)

    def rhs(self, t, x, p):
        w = 2.0 + 0.0 * x[..., 0]
        for a, c, s in WELLS:
            d2 = sum((p[k] - ci) ** 2 for k, ci in zip(NAMES, c))
            w = w - a * torch.exp(-d2 / (2 * s**2))
        return w[..., None]


def problem(**kwargs) -> tsopt.DesignProblem:
    """The wells as a design problem on torchdiffeq's fixed-step RK4 (exact here, one batched
    tensor solve per batch, nothing to compile), gradients by backpropagation."""
    system = Wells()
    space = tsopt.DesignSpace(system, ["structural"])
    solver = tsopt.Solver(backend="torchdiffeq", method="rk4", options={"step_size": 0.5})
    return tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("x"), space, solver, sensitivity="backprop",
                               name="wells", **kwargs)
