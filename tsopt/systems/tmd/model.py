"""A tuned mass damper (TMD) on an undamped primary, with active velocity feedback.

The classical linear benchmark of vibration absorption: its H2-optimal passive tuning for
force (or impulse) excitation of the primary is known in closed form (Warburton 1982), so an
optimizer's structural optimum can be checked against an exact answer, and its criterion has
an exact infinite-horizon value (a Lyapunov equation) to check the simulation against.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.linalg import expm, solve_continuous_lyapunov

from tsopt.dynamics.base import AbstractStandardFormSystem, Params, batch_shape, namespace, stack_last
from tsopt.params import ParamSpec, make_parameter, positive

#: Nominal designs and bounds, dimensionless: ``k_a`` in units of ``m2 omega1^2`` (the squared
#: frequency ratio ``f^2`` of the absorber alone), ``c_a`` in units of ``2 m2 omega1`` (the
#: absorber's damping ratio ``zeta f`` referred to the primary's frequency), ``g`` in units of
#: ``sqrt(k1 m1)`` (``g / (2 sqrt(k1 m1))`` is the damping ratio it gives the primary alone).
#: For mass ratios 0.01..0.2 Warburton's optimum has ``f^2`` = 0.985..0.764 and ``zeta f`` =
#: 0.049..0.182: inside both boxes with room on every side (>= 12 % of the range in scaled
#: units). The nominal is the textbook first guess, an absorber tuned to the primary (``f = 1``)
#: with ``zeta f = 0.25``: psi 42 % above the optimum at mass ratio 0.05 (2.6x at 0.01, 23 %
#: at 0.1 and 0.2), and no active control.
RELATIVE = {
    "k_a": dict(value=1.0, lower=0.25, upper=2.25),  # f in [0.5, 1.5]
    "c_a": dict(value=0.25, lower=0.0, upper=0.4),
    "g": dict(value=0.0, lower=0.0, upper=2.0),  # up to critical damping of the primary alone
}


def warburton_h2(mass_ratio: float, m1: float = 1.0, k1: float = 1.0) -> dict[str, float]:
    """Warburton's (1982) H2-optimal TMD for force or impulse excitation of an undamped primary.

    It minimizes the mean square displacement of the primary under white-noise force, i.e.
    ``int_0^inf x1^2 dt`` after a unit impulse on the primary (Parseval): this model's
    criterion with ``x1_dot(0) = 1 m/s`` and ``g = 0``.

    Args:
        mass_ratio: ``mu = m2 / m1`` (> 0). m1: primary mass (kg). k1: primary stiffness (N/m).

    Returns:
        ``{"f", "zeta", "k_a", "c_a"}``: frequency ratio ``omega2 / omega1`` and damping ratio
        ``c_a / (2 m2 omega2)`` (dimensionless), stiffness (N/m) and damping (N s/m).
    """
    mu = positive("tmd", "mass_ratio", mass_ratio)
    m1, k1 = positive("tmd", "m1", m1), positive("tmd", "k1", k1)
    f = math.sqrt(1.0 + mu / 2.0) / (1.0 + mu)
    zeta = math.sqrt(mu * (1.0 + 3.0 * mu / 4.0) / (4.0 * (1.0 + mu) * (1.0 + mu / 2.0)))
    omega1 = math.sqrt(k1 / m1)  # rad/s
    m2 = mu * m1  # kg
    return {"f": f, "zeta": zeta, "k_a": m2 * (f * omega1) ** 2, "c_a": 2.0 * zeta * m2 * f * omega1}






class TunedMassDamper(AbstractStandardFormSystem):
    """An undamped primary with a tuned mass damper and velocity feedback on the primary.

    Primary mass ``m1`` on a spring ``k1`` (no damping of its own); absorber mass
    ``m2 = mass_ratio * m1`` coupled to it by a spring ``k_a`` and a damper ``c_a``; an active
    force ``u = -g x1'`` on the primary. Coordinates ``y = [x1, x2]`` (m, absolute
    displacements), velocities ``z = y'``; the state is ``x = [x1, x2, x1', x2']``:

        m1 x1'' = -k1 x1 - k_a (x1 - x2) - c_a (x1' - x2') + u,    u = -g x1',
        m2 x2'' =  k_a (x1 - x2) + c_a (x1' - x2').

    Design variables: ``k_a`` (N/m) and ``c_a`` (N s/m), group ``structural`` (the passive
    TMD); ``g`` (N s/m), group ``control`` (nominal 0). Start: at rest with unit velocity of the
    primary, ``x1 = x2 = x2' = 0``, ``x1' = 1 m/s`` (a unit impulse per unit mass on the
    primary), whose energy ``m1 / 2`` does not depend on the design. With ``SquaredStateIntegral
    ("x1")``, ``psi = int_0^t_end x1^2 dt`` (m^2 s); :meth:`h2_optimum` is its closed-form
    minimizer over ``(k_a, c_a)`` for ``t_end -> inf`` and ``g = 0``, and :meth:`psi_infinite`
    / :meth:`psi_finite` its exact values.

    Unset nominal values and bounds are relative to the mass ratio (see :data:`RELATIVE`):
    ``k_a`` in ``[0.25, 2.25] m2 omega1^2`` (nominal ``m2 omega1^2``, tuned to the primary),
    ``c_a`` in ``[0, 0.4] 2 m2 omega1`` (nominal ``0.25 * 2 m2 omega1``), ``g`` in
    ``[0, 2] sqrt(k1 m1)`` (nominal 0), with ``omega1 = sqrt(k1 / m1)``; the optimum lies well
    inside for mass ratios 0.01..0.2. Bounds must keep ``k_a > 0``, ``c_a >= 0`` and ``g >= 0``:
    then ``dE/dt = -c_a (x1' - x2')^2 - g x1'^2 <= 0``: no design in the box grows (a simulation
    never fails), and every one with ``c_a > 0`` or ``g > 0`` decays.

    Horizon: at the default ``t_end = 300 s`` the neglected tail ``int_t_end^inf x1^2 dt`` is,
    relative to psi, 2e-13 at the H2 optimum and 6e-14 at the nominal for mass ratio 0.05
    (eigenvalue real parts -0.047 and -0.051 1/s; 1e-15 or less for 0.1 and 0.2). The slowest
    case in the documented range, mass ratio 0.01, has 4e-7 at its optimum (which it moves by
    5e-6 relative in ``c_a``) and 2e-3 at its nominal (real part -0.010 1/s); all computed
    exactly with :meth:`psi_finite` and :meth:`psi_infinite`.

    Args:
        mass_ratio: ``m2 / m1`` (> 0; bounds are designed for 0.01..0.2).
        m1: primary mass (kg). k1: primary stiffness (N/m).
        k_a, c_a, g: a number (the nominal value, default bounds), ``{value, lower, upper}``
            (missing or ``None`` entries take the defaults above), or ``None`` (all defaults).
        t_end: final time of the criterion (s).

    Raises:
        ValueError: for a non-positive or non-finite ``mass_ratio``, ``m1``, ``k1`` or
            ``t_end``, or bounds that allow ``k_a <= 0``, ``c_a < 0`` or ``g < 0``. The
            message names the key.
    """

    state_names = ("x1", "x2", "x1_dot", "x2_dot")
    state_units = ("m", "m", "m/s", "m/s")
    n_coordinates = 2
    diagonal_mass = True

    def __init__(
        self,
        mass_ratio: float = 0.05,
        m1: float = 1.0,
        k1: float = 1.0,
        k_a: ParamSpec = None,
        c_a: ParamSpec = None,
        g: ParamSpec = None,
        t_end: float = 300.0,
    ) -> None:
        super().__init__()
        self.mass_ratio = positive("tmd", "mass_ratio", mass_ratio)
        self.m1 = positive("tmd", "m1", m1)  # kg
        self.k1 = positive("tmd", "k1", k1)  # N/m
        self.t_end = positive("tmd", "t_end", t_end)  # s
        self.m2 = self.mass_ratio * self.m1  # kg
        self.omega1 = math.sqrt(self.k1 / self.m1)  # rad/s
        units = {
            "k_a": self.m2 * self.omega1**2,  # N/m
            "c_a": 2.0 * self.m2 * self.omega1,  # N s/m
            "g": math.sqrt(self.k1 * self.m1),  # N s/m
        }
        defaults = {name: {k: v * units[name] for k, v in RELATIVE[name].items()} for name in RELATIVE}
        self.k_a = make_parameter(k_a, defaults["k_a"], name="k_a", unit="N/m", group="structural")
        self.c_a = make_parameter(c_a, defaults["c_a"], name="c_a", unit="N s/m", group="structural")
        self.g = make_parameter(g, defaults["g"], name="g", unit="N s/m", group="control")
        if not self.k_a.lower.item() > 0:
            raise ValueError(f"tmd: stiffness k_a must stay > 0 over its bounds; got k_a.lower={self.k_a.lower.item()}")
        if not self.c_a.lower.item() >= 0:
            raise ValueError(f"tmd: damping c_a must stay >= 0 over its bounds; got c_a.lower={self.c_a.lower.item()}")
        if not self.g.lower.item() >= 0:
            raise ValueError(
                f"tmd: gain g must stay >= 0 over its bounds (a negative gain feeds energy in); "
                f"got g.lower={self.g.lower.item()}"
            )

    # -- scenario -------------------------------------------------------------------------
    def constants(self) -> dict[str, float]:
        """``mass_ratio`` (-), ``m1`` (kg), ``k1`` (N/m): run-time inputs of the compiled kernels, each
        may be given per batch member (the absorber mass ``m2 = mass_ratio m1`` follows)."""
        return {"mass_ratio": self.mass_ratio, "m1": self.m1, "k1": self.k1}

    def prepare(self, p: Params) -> dict[str, torch.Tensor]:
        k_a, c_a, g, m1 = p["k_a"], p["c_a"], p["g"], p["m1"]
        return {
            "k_a": k_a, "c_a": c_a, "g": g,
            "g_m1": g / m1,  # per unit mass, for rhs
            "m1": m1, "m2": p["mass_ratio"] * m1, "k1": p["k1"],
        }

    def initial_state(self, p: Params) -> torch.Tensor:
        # x1 = x2 = 0, x1' = 1 m/s, x2' = 0 for every design: (B, 4) real
        shape = batch_shape(p)
        B = shape[0] if shape else 1
        x0 = torch.zeros(B, 4, dtype=torch.float64, device=p["k_a"].device)
        x0[:, 2] = 1.0
        return x0

    # -- equations of motion --------------------------------------------------------------
    def mass_matrix(self, t, y, p):
        xp = namespace(y)
        zero = 0.0 * y[..., 0]
        return xp.stack([zero + p["m1"], zero + p["m2"]], axis=-1)

    def forces(self, t, y, z, p):
        xp = namespace(y)
        x1, x2 = y[..., 0], y[..., 1]
        v1, v2 = z[..., 0], z[..., 1]
        coupling = p["k_a"] * (x1 - x2) + p["c_a"] * (v1 - v2)  # N: on the absorber; minus it on the primary
        u = -p["g"] * v1  # active velocity feedback
        k = xp.stack([0.0 * x1, 0.0 * x1], axis=-1)
        q = xp.stack([-p["k1"] * x1 - coupling + u, coupling], axis=-1)
        return k, q

    def rhs(self, t, x, p):
        # The standard form (q - k) / diag(M) written out (tested to agree), fused: 11
        # arithmetic ops, where the generic form first builds M, k and q and then divides.
        xp = namespace(x)
        x1, x2, v1, v2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        coupling = p["k_a"] * (x1 - x2) + p["c_a"] * (v1 - v2)  # N
        a1 = (-p["k1"] * x1 - coupling) / p["m1"] - p["g_m1"] * v1
        a2 = coupling / p["m2"]
        return stack_last(xp, [v1, v2, a1, a2])

    # -- diagnostics ----------------------------------------------------------------------
    def energy(self, x: torch.Tensor, p: Params) -> torch.Tensor:
        """Mechanical energy (N m), ``(B,)`` or ``(T, B)``: kinetic energy of both masses plus
        the energy of both springs. ``m1 / 2`` at the initial state; conserved when
        ``c_a = g = 0`` (``dE/dt = -c_a (x1' - x2')^2 - g x1'^2``)."""
        x1, x2, v1, v2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        d = x1 - x2
        return 0.5 * (p["m1"] * v1 * v1 + p["m2"] * v2 * v2 + p["k1"] * x1 * x1 + p["k_a"] * d * d)

    def h2_optimum(self) -> dict[str, float]:
        """Warburton's closed-form optimum ``{"k_a", "c_a"}`` (N/m, N s/m) for this mass ratio,
        the minimizer of ``int_0^inf x1^2 dt`` at ``g = 0``; see :func:`warburton_h2`."""
        opt = warburton_h2(self.mass_ratio, self.m1, self.k1)
        return {"k_a": opt["k_a"], "c_a": opt["c_a"]}

    def state_matrix(self, params: Params | None = None) -> np.ndarray:
        """``A`` of ``x' = A x`` (numpy, ``(B, 4, 4)``) for design overrides ``params``."""
        v = {k: torch.as_tensor(t).detach().cpu().numpy().astype(np.float64) for k, t in self.values(params).items()}
        k_a, c_a, g = np.broadcast_arrays(v["k_a"], v["c_a"], v["g"])
        k_a, c_a, g = (np.atleast_1d(a) for a in (k_a, c_a, g))
        m1, m2, k1 = self.m1, self.m2, self.k1
        A = np.zeros((len(k_a), 4, 4))
        A[:, 0, 2] = A[:, 1, 3] = 1.0
        A[:, 2, 0], A[:, 2, 1] = -(k1 + k_a) / m1, k_a / m1
        A[:, 2, 2], A[:, 2, 3] = -(c_a + g) / m1, c_a / m1
        A[:, 3, 0], A[:, 3, 1] = k_a / m2, -k_a / m2
        A[:, 3, 2], A[:, 3, 3] = c_a / m2, -c_a / m2
        return A

    def _gramian(self, A: np.ndarray) -> np.ndarray | None:
        """``P`` of ``A^T P + P A = -C^T C`` with ``C = [1, 0, 0, 0]``, or ``None`` when ``A`` is
        not asymptotically stable (the integral diverges, or the equation is singular)."""
        if not np.linalg.eigvals(A).real.max() < 0:
            return None
        Q = np.zeros((4, 4))
        Q[0, 0] = 1.0
        return solve_continuous_lyapunov(A.T, -Q)  # solves A^T P + P A = -Q

    def psi_infinite(self, params: Params | None = None) -> np.ndarray:
        """Exact ``int_0^inf x1^2 dt`` (m^2 s) from the start, ``(B,)``: ``x0^T P x0`` with the
        Lyapunov equation ``A^T P + P A = -C^T C``; ``inf`` for a design that is not
        asymptotically stable (e.g. ``c_a = g = 0``)."""
        x0 = np.array([0.0, 0.0, 1.0, 0.0])
        out = []
        for A in self.state_matrix(params):
            P = self._gramian(A)
            out.append(math.inf if P is None else float(x0 @ P @ x0))
        return np.array(out)

    def psi_finite(self, params: Params | None = None, t_end: float | None = None) -> np.ndarray:
        """Exact ``int_0^t_end x1^2 dt`` (m^2 s), ``(B,)``: ``x0^T (P - e^{A^T T} P e^{A T}) x0``.

        Raises:
            ValueError: for a design that is not asymptotically stable (``P`` does not exist).
        """
        T = self.t_end if t_end is None else positive("tmd", "t_end", t_end)
        x0 = np.array([0.0, 0.0, 1.0, 0.0])
        out = []
        for b, A in enumerate(self.state_matrix(params)):
            P = self._gramian(A)
            if P is None:
                raise ValueError(f"tmd: psi_finite needs an asymptotically stable design; design {b} is not (c_a = g = 0?)")
            E = expm(A * T)
            out.append(float(x0 @ (P - E.T @ P @ E) @ x0))
        return np.array(out)
