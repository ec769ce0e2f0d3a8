"""Your own system, outside the tsopt package: a Duffing oscillator with a damper and a position
feedback controller, and a criterion that weighs the vibration against the control effort.

    m x'' + c x' + k x + alpha x^3 = u,    u = -g x

State ``[x, v]`` (m, m/s), starting at rest at ``x(0) = x0``. Design variables: the damper ``c``
(N s/m, group ``structural``) and the controller's gain ``g`` (N/m, group ``control``), so the
paper's three concepts apply (``concept=controller|structural|global``). Constants: ``m`` (kg),
``k`` (N/m), ``alpha`` (N/m^3) and ``x0`` (m), declared in :meth:`DuffingOscillator.constants` and
read from ``p``: run-time inputs of the compiled kernels, so another value compiles nothing.

Used from the command line through ``hydra.searchpath`` (``conf/system/duffing.yaml`` beside this
file) and from Python; see the README, "Your own system".
"""

from __future__ import annotations

import torch

import tsopt
from tsopt.dynamics.base import namespace
from tsopt.params import make_parameter, positive


class DuffingOscillator(tsopt.AbstractSystem):
    """``m x'' + c x' + k x + alpha x^3 = u`` with ``u = -g x``, from rest at ``x0``.

    Args:
        m: mass (kg). k: linear stiffness (N/m). alpha: cubic stiffness (N/m^3, >= 0: hardening).
        x0: initial displacement (m).
        c: the damper (N s/m): a number (the nominal value) or ``{value, lower, upper}``.
        g: the controller's gain (N/m), likewise.
        t_end: horizon of the criterion (s).
    """

    state_names = ("x", "v")
    state_units = ("m", "m/s")

    def __init__(self, m: float = 1.0, k: float = 1.0, alpha: float = 0.5, x0: float = 1.0, c=None, g=None,
                 t_end: float = 30.0) -> None:
        super().__init__()
        self.m = positive("duffing", "m", m)  # kg
        self.k = positive("duffing", "k", k)  # N/m
        self.alpha = float(alpha)  # N/m^3
        if not self.alpha >= 0:
            raise ValueError(f"duffing: alpha={alpha} must be >= 0 (a softening spring has no bounded motion)")
        self.x0 = float(x0)  # m
        self.t_end = positive("duffing", "t_end", t_end)  # s
        self.c = make_parameter(c, dict(value=0.2, lower=0.05, upper=2.0), name="c", unit="N s/m", group="structural")
        self.g = make_parameter(g, dict(value=0.0, lower=0.0, upper=5.0), name="g", unit="N/m", group="control")

    def constants(self) -> dict[str, float]:
        # read from p below, never from self.: run-time inputs of the compiled kernels (a new value
        # compiles nothing; simulate(..., params={"alpha": torch.tensor([0.0, 0.5, 1.0])}) gives
        # one per design). A constant read from an attribute would be baked into the kernel.
        return {"m": self.m, "k": self.k, "alpha": self.alpha, "x0": self.x0}

    def initial_state(self, p):
        # (B, 2): every design starts at rest at x0 (p holds the design parameters and constants,
        # each 0-d or one value per design)
        shape = torch.broadcast_shapes(*(v.shape for v in p.values()))
        x0 = p["x0"] + torch.zeros(shape, dtype=torch.float64, device=p["x0"].device)
        return torch.stack([x0, 0.0 * x0], dim=-1).reshape(-1, 2)

    def rhs(self, t, x, p):
        # once for numpy and torch (namespace(x)), batched: x is (B, 2), parameters 0-d or (B,);
        # arithmetic only (complex-analytic: the forward sensitivities are exact), no `if` on x
        xp = namespace(x)
        pos, vel = x[..., 0], x[..., 1]
        u = -p["g"] * pos  # N: the controller (position feedback, an active spring)
        acc = (u - p["c"] * vel - p["k"] * pos - p["alpha"] * pos * pos * pos) / p["m"]
        return xp.stack([vel, acc], axis=-1)


class VibrationAndEffort(tsopt.AbstractCriterion):
    """``psi = int_0^t_end x^2 + weight u^2 dt`` (m^2 s): the vibration against the effort of
    ``u = -g x``. ``weight`` (m^2/N^2) is an attribute, baked into the compiled kernel: each value
    compiles once."""

    n_integrands = 1

    def __init__(self, weight: float = 0.1) -> None:
        super().__init__()
        self.weight = float(weight)

    def integrand(self, t, x, xdot, p):
        pos = x[..., 0]
        u = p["g"] * pos
        return namespace(x).stack([pos * pos + self.weight * u * u], axis=-1)  # (B, 1)

    def describe(self) -> str:
        return f"int_0^T x^2 + {self.weight:g} u^2 dt"
