"""Bead model of an elastic tether: spring (eq. 20) and damper (eq. 21) forces along links.

A chain of ``K`` nodes (the two attachment points and the particles between them) joined by
``K - 1`` links. Vectorized over links: no Python loop over particles. Array-generic and
complex-analytic (see :mod:`tsopt.dynamics.base`).
"""

from __future__ import annotations

from tsopt.dynamics.base import namespace


def element_parameters(rho: float, EA, D, length: float, n: int):
    """Element values of eqs. (9)-(12) for a tether of ``n`` particles and ``n + 1`` links.

    The particles carry the whole tether mass, ``m = rho L_T / n`` (eqs. 9, 12). The ``n + 1``
    links between station, particles and payload have the rest length ``l0 = L_T / (n + 1)``
    so that the unstretched tether is ``L_T`` long, and ``c = EA / l0``, ``d = D / l0``
    (eqs. 10-11 applied to the link's own length), so the links in series have the stiffness
    ``EA / L_T`` and damping ``D / L_T`` of the continuous tether.

    Args:
        rho: linear density (kg/m). EA: axial stiffness (N). D: damping constant (N s).
        length: ``L_T`` (m). n: number of particles.

    Returns:
        ``(m, c, d, l0)`` in kg, N/m, N s/m, m.
    """
    l0 = length / (n + 1)
    return rho * length / n, EA / l0, D / l0, l0


def link_geometry(nodes, nodes_vel):
    """Link vectors, lengths and length rates of a chain.

    Args:
        nodes: node positions ``(B, K, 3)`` (m), in order along the chain.
        nodes_vel: node velocities ``(B, K, 3)`` (m/s).

    Returns:
        ``(d, L, Ldot)``: ``d = x_{i+1} - x_i`` ``(B, K-1, 3)``, ``L = |d|`` and
        ``L' = d . d' / L`` ``(B, K-1)``.
    """
    xp = namespace(nodes)
    d = nodes[:, 1:] - nodes[:, :-1]
    dv = nodes_vel[:, 1:] - nodes_vel[:, :-1]
    L = xp.sqrt((d * d).sum(-1))
    Ldot = (d * dv).sum(-1) / L
    return d, L, Ldot


def link_tension(L, Ldot, c, d, l0: float, slack: bool = False):
    """Axial force of each link (N, tension positive): ``c (L - l0) + d L'``, eqs. (20)-(21).

    Eq. (21)'s damper force ``d (l' . l / l^2) l`` has the magnitude ``d L'`` along the link.
    With ``slack=True`` a link shorter than ``l0`` carries no force at all (a tether cannot
    push); the paper's bilateral spring is the default. The switch is ``where`` on the real
    part, so complex-step tangents stay exact away from the switching instant.

    Args:
        L, Ldot: lengths (m) and length rates (m/s) ``(B, K-1)``.
        c: link stiffness (N/m), ``()`` or ``(B,)``. d: link damping (N s/m), same shapes.
        l0: rest length (m).
        slack: links carry no compression.
    """
    c = c[:, None] if c.ndim == 1 else c  # a batch of designs, (B,) -> (B, 1)
    d = d[:, None] if d.ndim == 1 else d
    stretch = L - l0
    T = c * stretch + d * Ldot
    if slack:
        xp = namespace(L)
        T = xp.where(stretch.real > 0, T, 0.0 * T)
    return T


def chain_forces(d, L, T):
    """Forces on the nodes from link tensions ``T`` ``(B, K-1)``: ``(B, K, 3)`` (N).

    Link ``i`` pulls node ``i`` towards node ``i + 1`` with ``T_i d_i / L_i`` (eq. 20's
    direction ``(x_{i+1} - x_i) / l_i``) and node ``i + 1`` back with the opposite force: the
    ``F_C,i - F_C,i-1`` structure of eq. (18).
    """
    xp = namespace(d)
    f = (T / L)[..., None] * d
    zero = 0.0 * f[:, :1]
    return xp.concatenate([f, zero], axis=1) - xp.concatenate([zero, f], axis=1)


def elastic_energy(L, c, l0: float, slack: bool = False):
    """Spring energy ``sum c (L - l0)^2 / 2`` of a chain ``(B,)`` (J)."""
    if c.ndim == 1:
        c = c[:, None]
    s = L - l0
    e = 0.5 * c * s * s
    if slack:
        e = namespace(L).where(s.real > 0, e, 0.0 * e)
    return e.sum(-1)
