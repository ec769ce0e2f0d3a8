"""Central gravity of the Earth: point masses (eq. 19) and extended bodies to second order.

All functions are array-generic (numpy or torch, see :mod:`tsopt.dynamics.base`) and
complex-analytic (no ``abs``/``norm``): ``|X|`` is written ``sqrt(x x + y y + z z)``.
Positions are Earth-centred, non-rotating (inertial), in m.

Extended bodies use MacCullagh's second-order expansion of the potential of a rigid body with
inertia tensor ``J`` (inertial components, kg m^2) at ``X``:

    V = -mu M / r - mu / (2 r^3) (tr J - 3 X^T J X / r^2).

The gravity-gradient torque and the second-order force both derive from this one potential,
which is invariant under a common rotation of ``X`` and the body. That is why the total angular
momentum about the Earth's centre is conserved *exactly* by the model: the torque on the spin,
``3 mu / r^5 X x J X``, is balanced by the moment ``X x F2`` of the second-order force on the
orbit. (A model with the torque but only the point-mass force would leak angular momentum at
the rate of the torque; the force ``F2`` is ~1e-5 N for the station, physically negligible,
but it makes the invariant exact and therefore testable.)
"""

from __future__ import annotations

from tsopt.dynamics.base import namespace

#: Gravitational parameter of the Earth, G m_E (m^3/s^2), WGS-84 / EGM-96.
MU_EARTH = 3.986004418e14
#: Equatorial radius of the Earth (m), WGS-84.
R_EARTH = 6378137.0


def point_gravity(X, mu: float = MU_EARTH):
    """Gravitational acceleration of a point mass, eq. (19) divided by the mass.

    Args:
        X: positions ``(..., 3)`` (m).
        mu: gravitational parameter (m^3/s^2).

    Returns:
        ``-mu X / |X|^3``, ``(..., 3)`` (m/s^2).
    """
    r2 = (X * X).sum(-1)
    inv_r3 = 1.0 / (r2 * namespace(X).sqrt(r2))
    return -mu * X * inv_r3[..., None]


def point_potential(X, mu: float = MU_EARTH):
    """Potential per unit mass of eq. (19), ``-mu / |X|`` ``(...)`` (J/kg)."""
    return -mu / namespace(X).sqrt((X * X).sum(-1))


def moments(inertia):
    """Principal moments as three floats (a sequence) or three arrays (``inertia[..., k]``)."""
    if isinstance(inertia, (tuple, list)):
        return float(inertia[0]), float(inertia[1]), float(inertia[2])
    return inertia[..., 0], inertia[..., 1], inertia[..., 2]


def gravity_gradient_body(Xb, inertia, mu: float = MU_EARTH, potential: bool = True):
    """Second-order gravity of a rigid body, in its principal body frame.

    Args:
        Xb: body-frame components of the position of the centre of mass ``(..., 3)`` (m).
        inertia: principal moments ``(3,)`` (kg m^2), about the body axes, or an array
            ``(..., 3)`` of several bodies that broadcasts against ``Xb``.
        mu: gravitational parameter (m^3/s^2).
        potential: also return the potential (off in right-hand sides: fewer operations).

    Returns:
        ``(torque, force2, potential2)`` (``(torque, force2)`` with ``potential=False``): the
        gravity-gradient torque ``3 mu / r^5 Xb x J Xb``
        (N m) and the second-order force (N), both in body components ``(..., 3)``, and the
        second-order potential energy (J) ``(...)``. The point-mass part is not included.
    """
    xp = namespace(Xb)
    I1, I2, I3 = moments(inertia)
    x, y, z = Xb[..., 0], Xb[..., 1], Xb[..., 2]
    r2 = x * x + y * y + z * z
    r = xp.sqrt(r2)
    inv_r5 = 1.0 / (r2 * r2 * r)
    k = 3.0 * mu * inv_r5
    torque = xp.stack([k * (I3 - I2) * y * z, k * (I1 - I3) * z * x, k * (I2 - I1) * x * y], axis=-1)
    trace = I1 + I2 + I3
    xjx = I1 * x * x + I2 * y * y + I3 * z * z  # X^T J X
    # F2 = -grad V2 = -3 mu / (2 r^5) [tr J X + 2 J X - 5 (X^T J X / r^2) X]
    s = trace - 5.0 * xjx / r2
    h = -1.5 * mu * inv_r5
    force = xp.stack([h * (s + 2.0 * I1) * x, h * (s + 2.0 * I2) * y, h * (s + 2.0 * I3) * z], axis=-1)
    if not potential:
        return torque, force
    V2 = -0.5 * mu * (trace - 3.0 * xjx / r2) / (r2 * r)
    return torque, force, V2
