"""The elastic pendulum benchmark of section 4 (eqs. 32-43, Tables 3-4)."""

from __future__ import annotations

import math

import torch

from tsopt.dynamics.base import (
    AbstractStandardFormSystem,
    Params,
    batch_shape,
    namespace,
    per_member,
    scalar,
    stack_last,
)
from tsopt.dynamics.control import sliding_mode_acceleration
from tsopt.params import ParamSpec, make_parameter, positive

#: Table 3: original values and bounds of the design variables.
TABLE3 = {
    "c": dict(value=20.0, lower=10.0, upper=40.0),
    "d": dict(value=1.0, lower=0.1, upper=10.0),
    "k": dict(value=1.0, lower=-4.0, upper=4.0),
}
#: Readings of "W_ini is the initial energy due to gravity and the initial stretch of the
#: spring" (section 4.2); see ElasticPendulum.
W_INI_READINGS = ("literal", "above_equilibrium")
#: Table 4 of the paper: the reported optima (parenthesised values were frozen).
TABLE4 = {
    "controller": {"c": 20.0, "d": 1.0, "k": -0.134},
    "structural": {"c": 25.08, "d": 0.387, "k": 1.0},
    "global": {"c": 40.0, "d": 0.135, "k": 4.0},
}






class ElasticPendulum(AbstractStandardFormSystem):
    """Elastic pendulum with an actively accelerated suspension, eqs. (33)-(34).

    Coordinates ``y = [theta, r]`` (rad, m), velocities ``z = y'``; the state is
    ``x = [theta, r, theta', r']``. Design variables: spring stiffness ``c`` (N/m) and damping
    ``d`` (N s/m), group ``structural``; controller gain ``k`` (m/(s rad^2)), group ``control``.

    Initial conditions (section 4.2): ``theta(0) = theta0``, ``theta'(0) = r'(0) = 0`` and
    ``r(0) = r_eq - dr`` with the rest length ``l0 = r_eq - m g / c`` (eq. 41) and ``dr`` from
    the constant initial energy (eq. 42). Section 4.2 defines the energy it holds constant as
    "W_ini is the initial energy due to gravity and the initial stretch of the spring", and the
    default reading, ``W_ini_reading="literal"``, takes it word for word: gravity measured from
    the equilibrium position, plus the energy of the spring's stretch from its unstretched
    length ``l0``,

        W_ini = m g (r_eq - r0 cos theta0) + c (r0 - l0)^2 / 2,

    so with ``a = m g (1 - cos theta0)`` and ``r0 - l0 = m g / c - dr``

        c dr^2 / 2 - a dr + a r_eq + (m g)^2 / (2 c) - W_ini = 0.

    ``W_ini_reading="above_equilibrium"`` (this code's earlier reading) measures the
    spring energy from the equilibrium as well, ``W_ini = V(r0, theta0) - V(r_eq, 0)`` with
    ``V(r, theta) = -m g r cos(theta) + c (r - l0)^2 / 2``: the same quadratic without the
    spring energy stored at the equilibrium, ``(m g)^2 / (2 c)``. That term depends on the
    design variable ``c``, so the two readings move the start differently as ``c`` varies.
    The literal reading reproduces Table 4's structural and global designs from Table 3's
    start with nothing tuned (experiments/pendulum/README.md); the other does not.

    The quadratic's two roots are the two branches: ``"compressed"`` (``dr > 0``: the mass
    starts above its equilibrium, the literal sign of eq. 42, the default) and ``"stretched"``
    (``dr < 0``). ``dr`` is computed in torch from ``c``, so gradients see how the start moves
    with the design, and ``W_ini`` holds for every ``c`` (tested). Under the literal reading a
    start with energy ``W_ini`` exists only for ``c >= c_min`` (:meth:`c_min`; 7.83 N/m for
    the paper's data), because the spring alone stores ``(m g)^2 / (2 c)`` at the equilibrium.

    Args:
        m: mass (kg). g: gravitational acceleration (m/s^2).
        theta0_deg: initial angle (deg). r_eq: equilibrium length (m). W_ini: initial energy (N m).
        c, d, k: ``None`` (Table 3's value and bounds), a number (the nominal value, Table 3's
            bounds) or a partial ``{value, lower, upper}``.
        r0_branch: ``"compressed"`` or ``"stretched"``, see above.
        W_ini_reading: ``"literal"`` (default) or ``"above_equilibrium"``, see above.
        t_end: final time of the criterion (s), eq. (43).
        r_min: a design whose length falls below this (m) is marked failed (the model's
            ``1/r`` term is singular at ``r = 0``).
    """

    state_names = ("theta", "r", "theta_dot", "r_dot")
    n_coordinates = 2
    diagonal_mass = True
    invalid_reason = "pendulum length r collapsed below r_min"

    def __init__(
        self,
        m: float = 1.0,
        g: float = 9.81,
        theta0_deg: float = 30.0,
        r_eq: float = 1.5,
        W_ini: float = 8.0,
        c: ParamSpec = None,
        d: ParamSpec = None,
        k: ParamSpec = None,
        r0_branch: str = "compressed",
        W_ini_reading: str = "literal",
        t_end: float = 100.0,
        r_min: float = 0.01,
    ) -> None:
        super().__init__()
        self.m = positive("pendulum", "m", m)  # kg
        self.g = positive("pendulum", "g", g)  # m/s^2
        self.r_eq = positive("pendulum", "r_eq", r_eq)  # m
        self.W_ini = positive("pendulum", "W_ini", W_ini)  # N m
        self.t_end = positive("pendulum", "t_end", t_end)  # s
        self.r_min = positive("pendulum", "r_min", r_min)  # m
        self.theta0_deg = float(theta0_deg)  # deg
        self.theta0 = math.radians(self.theta0_deg)  # rad
        if r0_branch not in ("compressed", "stretched"):
            raise ValueError(
                f"pendulum: r0_branch='{r0_branch}' is unknown; allowed: compressed, stretched"
            )
        self.r0_branch = r0_branch
        if W_ini_reading not in W_INI_READINGS:
            raise ValueError(
                f"pendulum: W_ini_reading='{W_ini_reading}' is unknown; allowed: {', '.join(W_INI_READINGS)}"
            )
        self.W_ini_reading = W_ini_reading
        gravity_offset = self.m * self.g * self.r_eq * (1.0 - math.cos(self.theta0))
        if not gravity_offset < self.W_ini:
            # For W_ini below the potential of the offset angle at r = r_eq the energy
            # quadratic has no real root for large c: no start with that energy exists.
            raise ValueError(
                f"pendulum: W_ini={self.W_ini} N m must exceed m g r_eq (1 - cos theta0) = "
                f"{gravity_offset:.4g} N m, the energy of the angular offset alone"
            )
        self.c = make_parameter(c, TABLE3["c"], name="c", unit="N/m", group="structural")
        self.d = make_parameter(d, TABLE3["d"], name="d", unit="N s/m", group="structural")
        self.k = make_parameter(k, TABLE3["k"], name="k", unit="m/(s rad^2)", group="control")
        if not self.c.lower.item() > 0:
            raise ValueError(f"pendulum: stiffness c must stay > 0 over its bounds; got c.lower={self.c.lower.item()}")
        if not self.c.lower.item() >= self.c_min():
            raise ValueError(
                f"pendulum: no start with W_ini={self.W_ini} N m exists for c < {self.c_min():.4g} N/m under "
                f"W_ini_reading='{self.W_ini_reading}' (the spring alone stores (m g)^2 / (2 c) at the "
                f"equilibrium); got c.lower={self.c.lower.item()}: raise c.lower or W_ini"
            )
        if not self.d.lower.item() >= 0:
            raise ValueError(f"pendulum: damping d must stay >= 0 over its bounds; got d.lower={self.d.lower.item()}")

    # -- scenario -------------------------------------------------------------------------
    def constants(self) -> dict[str, float]:
        """``m`` (kg), ``g`` (m/s^2), ``theta0_deg`` (deg), ``r_eq`` (m), ``W_ini`` (N m), ``r_min`` (m):
        run-time inputs of the compiled kernels, each may be given per batch member."""
        return {"m": self.m, "g": self.g, "theta0_deg": self.theta0_deg, "r_eq": self.r_eq, "W_ini": self.W_ini,
                "r_min": self.r_min}

    def _derived(self, k) -> dict[str, float]:
        """Constants of the start and the rest length, from the model's constants (Python floats)."""
        theta0 = math.radians(k["theta0_deg"])  # rad
        mg = k["m"] * k["g"]  # N
        # a (N): the gravity term m g (1 - cos theta0) of the start's energy quadratic, eq. (42)
        return {"theta0": theta0, "mg": mg, "mg2": mg**2, "a": mg * (1.0 - math.cos(theta0))}

    def prepare(self, p: Params) -> dict[str, torch.Tensor]:
        c, d, m = p["c"], p["d"], scalar(p["m"])
        k = per_member(self._derived, {name: scalar(p[name]) for name in ("m", "g", "theta0_deg")}, c.device)
        # m g / c as torch computes a number over a tensor, 1 / c times m g, whether m g is one
        # number or one per member: the same bits as a model built with that constant
        return {
            "c": c, "d": d, "k": p["k"],
            "l0": scalar(p["r_eq"]) - torch.reciprocal(c) * k["mg"],  # eq. (41)
            "c_m": c / m, "d_m": d / m,  # per unit mass, for rhs
            "m": p["m"], "g": p["g"], "r_eq": p["r_eq"], "W_ini": p["W_ini"], "r_min": p["r_min"],
            **{name: torch.as_tensor(v, dtype=torch.float64, device=c.device) for name, v in k.items()},
        }

    def _spring_at_equilibrium(self, c, p):
        """Spring energy stored at the equilibrium, ``(m g)^2 / (2 c)`` (N m), under the
        literal reading; zero when energies are measured from the equilibrium."""
        if self.W_ini_reading == "above_equilibrium":
            return 0.0 * c
        return torch.reciprocal(2.0 * c) * scalar(p["mg2"])  # as in prepare

    def c_min(self) -> float:
        """Smallest stiffness (N/m) for which a start with energy ``W_ini`` exists."""
        a = self.m * self.g * (1.0 - math.cos(self.theta0))
        if self.W_ini_reading == "above_equilibrium":
            return 0.0  # the discriminant a^2 + 2 c (W_ini - a r_eq) is positive for every c > 0
        # discriminant a^2 - 2 c (a r_eq - W_ini) - (m g)^2 >= 0
        return max(((self.m * self.g) ** 2 - a * a) / (2.0 * (self.W_ini - a * self.r_eq)), 0.0)

    def delta_r(self, p: Params) -> torch.Tensor:
        """``dr`` of eq. (42) for the prepared parameters ``p`` (stiffness ``c`` and the
        constants); see the class docstring."""
        c, a = p["c"], scalar(p["a"])
        disc = a * a - 2.0 * c * (a * scalar(p["r_eq"]) + self._spring_at_equilibrium(c, p) - scalar(p["W_ini"]))
        sign = 1.0 if self.r0_branch == "compressed" else -1.0
        return (a + sign * torch.sqrt(disc)) / c

    def initial_state(self, p: Params) -> torch.Tensor:
        r0 = scalar(p["r_eq"]) - self.delta_r(p)  # eq. (42)
        shape = batch_shape(p)
        r0 = r0.expand(shape) if shape else r0.reshape(1)
        zero = torch.zeros_like(r0)
        theta0 = zero + p["theta0"]  # eqs. (36)-(38)
        return torch.stack([theta0, r0, zero, zero], dim=-1).reshape(-1, 4)

    # -- equations of motion, eq. (33) ----------------------------------------------------
    def mass_matrix(self, t, y, p):
        xp = namespace(y)
        r = y[..., 1]
        return xp.stack([p["m"] * r * r, 0.0 * r + p["m"]], axis=-1)

    def forces(self, t, y, z, p):
        xp = namespace(y)
        theta, r = y[..., 0], y[..., 1]
        theta_dot, r_dot = z[..., 0], z[..., 1]
        u_dd = sliding_mode_acceleration(p["k"], theta, theta_dot)  # eq. (34)
        g_eff = p["g"] - u_dd
        s, co = xp.sin(theta), xp.cos(theta)
        mr = p["m"] * r
        k = xp.stack([2.0 * mr * r_dot * theta_dot, -mr * theta_dot * theta_dot], axis=-1)
        q = xp.stack(
            [-mr * g_eff * s, p["m"] * g_eff * co - p["c"] * (r - p["l0"]) - p["d"] * r_dot],
            axis=-1,
        )
        return k, q

    def rhs(self, t, x, p):
        # Eq. (33) solved for the accelerations, the same algebra as the generic standard form
        # (q - k) / diag(M) (tested to agree), fused: eager torch costs ~3 us per op and this
        # runs ~10^4 times per simulation, so 21 ops instead of ~45 halve a simulation.
        xp = namespace(x)
        theta, r, theta_dot, r_dot = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        g_eff = p["g"] + p["k"] * theta * theta_dot  # g - u'', eq. (34)
        theta_dd = (-2.0 * r_dot * theta_dot - g_eff * xp.sin(theta)) / r
        r_dd = (
            theta_dot * theta_dot * r + g_eff * xp.cos(theta)
            - p["c_m"] * (r - p["l0"]) - p["d_m"] * r_dot
        )
        return stack_last(xp, [theta_dot, r_dot, theta_dd, r_dd])

    def valid(self, x, p):
        return x[..., 1] > p["r_min"]

    # -- diagnostics ----------------------------------------------------------------------
    def energy(self, x: torch.Tensor, p: Params) -> torch.Tensor:
        """Mechanical energy (N m) in the datum of ``W_ini_reading``, ``(B,)`` or ``(T, B)``.

        Kinetic energy plus gravity measured from the equilibrium height ``r_eq`` plus the
        spring energy, measured from the unstretched length (``"literal"``) or from the
        equilibrium (``"above_equilibrium"``). Conserved when ``d = 0`` and ``k = 0``; equals
        ``W_ini`` at the initial state.
        """
        theta, r, theta_dot, r_dot = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        c, l0, m = p["c"], p["l0"], p["m"]
        kinetic = 0.5 * m * (r_dot * r_dot + r * r * theta_dot * theta_dot)
        gravity = m * p["g"] * (p["r_eq"] - r * namespace(x).cos(theta))
        spring = 0.5 * c * (r - l0) ** 2
        if self.W_ini_reading == "above_equilibrium":
            spring = spring - 0.5 * c * (p["r_eq"] - l0) ** 2
        return kinetic + gravity + spring
