"""Linearization of the tethered satellite system about its stationkeeping equilibrium.

The equilibrium is a rigid rotation at the rate ``w_e``: a fixed point only in the frame that
rotates with it. :func:`rotating_rhs` writes the model's own right-hand side in that frame
(positions and velocities relative to the rotating frame, attitudes and body rates relative to
it), so its Jacobian at the equilibrium, taken by autograd, is the linear system whose
eigenvalues ``+-i omega`` give the eigenfrequencies of Table 1 (eq. 27: ``omega / omega_orbit``).
In this module ``omega_e`` is the frame's (the equilibrium's) rate, ``omega_body`` the bodies'
angular velocities in the model's state and ``omega_rel`` those relative to the frame.
"""

from __future__ import annotations

import numpy as np
import torch

from tsopt.dynamics.rigid_body import cross, quat_mul, quat_to_matrix, rotate_transposed
from tsopt.systems.tss.model import TetheredSatelliteSystem

MODE_KEYS = ("libration_in_plane", "libration_out_of_plane", "longitudinal_1", "transversal_in_plane_1", "transversal_out_of_plane_1")
#: Table 1 of the paper (normalized eigenfrequencies, eq. 27), and Modi et al.'s values it cites.
TABLE1_PAPER = {"libration_in_plane": 1.758, "longitudinal_1": 55.7, "transversal_in_plane_1": 57.7}
TABLE1_MODI = {"libration_in_plane": 1.732, "longitudinal_1": 54.3, "transversal_in_plane_1": 59.6}


def _frame_maps(system: TetheredSatelliteSystem):
    """Node count, orbit normal, and the reference orbit's position and velocity at ``t = 0``."""
    N = system.N
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    Xref0 = torch.tensor([system.R0, 0.0, 0.0], dtype=torch.float64) if system.reference_offset else torch.zeros(3)
    Vref0 = torch.tensor([0.0, system.R0 * system.W, 0.0], dtype=torch.float64) if system.reference_offset else torch.zeros(3)
    return N, ez, Xref0, Vref0


def to_inertial(system: TetheredSatelliteSystem, y: torch.Tensor, omega_e) -> torch.Tensor:
    """Model state at ``t = 0`` from a rotating-frame state ``y`` ``(B, n_state)`` (frame rate ``omega_e``, rad/s)."""
    N, ez, Xref0, Vref0 = _frame_maps(system)
    B = y.shape[0]
    xi = y[:, : 3 * N].reshape(B, N, 3)
    u = y[:, 3 * N : 6 * N].reshape(B, N, 3)
    P = xi + Xref0
    v = u + omega_e * cross(ez.expand_as(P), P) - Vref0
    q = y[:, system.i_q : system.i_q + 8].reshape(B, 2, 4)
    omega_rel = y[:, system.i_w : system.i_w + 6].reshape(B, 2, 3)
    R = quat_to_matrix(q)
    omega_body = omega_rel + omega_e * rotate_transposed(R, ez.expand(B, 2, 3))
    return torch.cat([xi.reshape(B, -1), v.reshape(B, -1), q.reshape(B, 8), omega_body.reshape(B, 6), y[:, system.i_f :]], dim=-1)


def to_rotating(system: TetheredSatelliteSystem, x: torch.Tensor, omega_e) -> torch.Tensor:
    """Inverse of :func:`to_inertial` at ``t = 0``."""
    N, ez, Xref0, Vref0 = _frame_maps(system)
    B = x.shape[0]
    xi = x[:, : 3 * N].reshape(B, N, 3)
    v = x[:, 3 * N : 6 * N].reshape(B, N, 3)
    P = xi + Xref0
    u = v + Vref0 - omega_e * cross(ez.expand_as(P), P)
    q = x[:, system.i_q : system.i_q + 8].reshape(B, 2, 4)
    omega_body = x[:, system.i_w : system.i_w + 6].reshape(B, 2, 3)
    omega_rel = omega_body - omega_e * rotate_transposed(quat_to_matrix(q), ez.expand(B, 2, 3))
    return torch.cat([xi.reshape(B, -1), u.reshape(B, -1), q.reshape(B, 8), omega_rel.reshape(B, 6), x[:, system.i_f :]], dim=-1)


def rotating_rhs(system: TetheredSatelliteSystem, y: torch.Tensor, p, omega_e) -> torch.Tensor:
    """``dy/dt`` in the frame rotating at ``omega_e`` about the orbit normal, at ``t = 0``.

    Positions: ``xi' = u``; velocities: ``u' = a - 2 w_e e_z x u - w_e e_z x (w_e e_z x X)``;
    attitudes relative to the frame: ``q' = (0, -w_e e_z / 2) (x) q + q'_body``; body rates
    relative to the frame: ``omega_rel' = omega_body' + omega_body x (R^T w_e e_z)``.
    """
    N, ez, Xref0, Vref0 = _frame_maps(system)
    B = y.shape[0]
    x = to_inertial(system, y, omega_e)
    f = system.rhs(torch.tensor(0.0, dtype=torch.float64), x, p)
    u = y[:, 3 * N : 6 * N].reshape(B, N, 3)
    P = y[:, : 3 * N].reshape(B, N, 3) + Xref0
    a = f[:, 3 * N : 6 * N].reshape(B, N, 3)
    if system.reference_offset:
        a = a - system.W**2 * Xref0
    e = ez.expand_as(P)
    du = a - 2.0 * omega_e * cross(e, u) - omega_e * cross(e, omega_e * cross(e, P))
    q = x[:, system.i_q : system.i_q + 8].reshape(B, 2, 4)
    zero = torch.zeros_like(omega_e)
    frame = torch.stack([zero, zero, zero, -0.5 * omega_e]).expand(B, 2, 4)
    dq = quat_mul(frame, q) + f[:, system.i_q : system.i_q + 8].reshape(B, 2, 4)
    omega_body = x[:, system.i_w : system.i_w + 6].reshape(B, 2, 3)
    R = quat_to_matrix(q)
    domega_rel = f[:, system.i_w : system.i_w + 6].reshape(B, 2, 3) + cross(omega_body, omega_e * rotate_transposed(R, ez.expand(B, 2, 3)))
    return torch.cat([u.reshape(B, -1), du.reshape(B, -1), dq.reshape(B, 8), domega_rel.reshape(B, 6), f[:, system.i_f :]], dim=-1)


def linearize(system: TetheredSatelliteSystem, params=None):
    """Jacobian of :func:`rotating_rhs` at the equilibrium.

    The fixed point is the model's solved equilibrium without its scenario's offsets
    (:meth:`TetheredSatelliteSystem.equilibrium_state`); the model itself is not changed.

    Returns:
        ``(J, y_eq, residual, w_e, p)``: ``J`` ``(n_state, n_state)`` numpy, the rotating-frame
        equilibrium state, ``|rotating_rhs(y_eq)|`` per component (a check that it *is* a fixed
        point), the equilibrium rate (rad/s) and the prepared parameters.
    """
    with torch.no_grad():
        vals = {name: v.detach() for name, v in system.values(params).items()}
        p = system.prepare(vals)
        x_eq = system.equilibrium_state(p)[:1]
        omega_e = system.equilibrium(p)["w"][0]
        y_eq = to_rotating(system, x_eq, omega_e)
        residual = rotating_rhs(system, y_eq, p, omega_e)[0].abs().numpy()
    J = torch.autograd.functional.jacobian(lambda y: rotating_rhs(system, y[None], p, omega_e)[0], y_eq[0], vectorize=True)
    return J.numpy(), y_eq[0].numpy(), residual, float(omega_e), p


def modes(system: TetheredSatelliteSystem, params=None) -> dict:
    """Eigenfrequencies of the linearized system, each mode classified.

    Classification of a mode (eigenvector of the velocity block): the share of modal kinetic
    energy in body rotations (> 1/2: an attitude mode of S or P); the station's share (> 1/2:
    an orbit mode, the whole system's Keplerian epicycle at ``~w_e``); otherwise the dominant
    translation direction in the orbital frame (radial: longitudinal, along-track: in-plane,
    normal: out-of-plane), and for the lateral ones libration (the payload moves at least half
    as much as the most-moving particle: the tether swings as a whole) or transversal (string
    modes: the heavy payload is nearly a node).

    Returns:
        ``{"omega_orbit", "w_e", "residual_max", "frequencies": {MODE_KEYS...}, "all": [...]}``,
        frequencies normalized by ``w_e`` (eq. 27); ``omega_orbit`` and ``w_e`` are both the
        equilibrium rate (rad/s).
    """
    J, y_eq, residual, omega_e, _ = linearize(system, params)
    lam, V = np.linalg.eig(J)
    N = system.N
    mass = np.array([system.M_S] + [system.m] * system.n + [system.M_P])
    inertia = np.array([system.I_S, system.I_P])
    out = []
    for i_mode in np.nonzero(lam.imag > 1e-9)[0]:
        vec = V[:, i_mode]
        u = vec[3 * N : 6 * N].reshape(N, 3)
        domega = vec[system.i_w : system.i_w + 6].reshape(2, 3)
        ke_dir = (mass[:, None] * np.abs(u) ** 2).sum(0)
        ke_rot = float((inertia * np.abs(domega) ** 2).sum())
        total = ke_dir.sum() + ke_rot
        disp = vec[: 3 * N].reshape(N, 3)
        omega = float(lam[i_mode].imag)
        entry = {"omega": omega, "normalized": omega / omega_e, "damping": float(-lam[i_mode].real), "rotation_share": ke_rot / total}
        if ke_rot / total > 0.5:
            entry["kind"] = "attitude"
        elif mass[0] * np.abs(u[0]) @ np.abs(u[0]) > 0.5 * total:
            entry["kind"] = "orbit"  # the whole system moves with the station: Kepler's modes
        else:
            axis = int(np.argmax(ke_dir))
            lat = np.abs(disp[1:, axis])  # particles and payload
            if axis == 0:
                entry["kind"] = "longitudinal"
            else:
                plane = "in_plane" if axis == 1 else "out_of_plane"
                libr = lat[-1] >= 0.5 * lat[:-1].max()
                entry["kind"] = ("libration_" if libr else "transversal_") + plane
        out.append(entry)
    out.sort(key=lambda e: e["omega"])
    freqs = {}
    firsts = {"libration_in_plane": "libration_in_plane", "libration_out_of_plane": "libration_out_of_plane",
              "longitudinal_1": "longitudinal", "transversal_in_plane_1": "transversal_in_plane",
              "transversal_out_of_plane_1": "transversal_out_of_plane"}
    for key, kind in firsts.items():
        cand = [e["normalized"] for e in out if e["kind"] == kind]
        freqs[key] = cand[0] if cand else None
    return {"omega_orbit": omega_e, "w_e": omega_e, "residual_max": float(residual.max()), "frequencies": freqs, "all": out}


def analytic_longitudinal(EA: float, rho: float, L: float, M_P: float, omega_orbit: float) -> float:
    """First longitudinal frequency (normalized by ``omega_orbit``) of a massive elastic rod with a tip mass.

    Fixed at the (heavy) station, tip mass ``M_P``: ``x tan x = rho L / M_P`` with
    ``x = omega L / c_w``, ``c_w = sqrt(EA / rho)``; the gravity gradient adds the stiffness
    ``3 omega_orbit^2`` per unit mass: ``omega^2 -> omega^2 + 3 omega_orbit^2``.
    """
    from scipy.optimize import brentq

    ratio = rho * L / M_P
    x = brentq(lambda x: x * np.tan(x) - ratio, 1e-9, np.pi / 2 - 1e-9)
    omega = x * np.sqrt(EA / rho) / L
    return float(np.sqrt(omega**2 + 3 * omega_orbit**2) / omega_orbit)


def analytic_transversal(rho: float, L: float, M_P: float, omega_orbit: float, mode: int = 1) -> float:
    """WKB estimate of the ``mode``-th transversal (string) frequency, normalized by ``omega_orbit``.

    Tension from the gravity gradient, ``T(s) = 3 omega_orbit^2 (M_P L + rho (L^2 - s^2) / 2)`` at
    the distance ``s`` from the station; wave speed ``c(s) = sqrt(T / rho)``; both ends nearly
    nodes (heavy station, heavy payload): ``omega_k = k pi / int_0^L ds / c(s)``, ``k = mode``.
    """
    s = np.linspace(0.0, L, 20001)
    T = 3 * omega_orbit**2 * (M_P * L + rho * (L**2 - s**2) / 2)
    tt = np.trapezoid(1.0 / np.sqrt(T / rho), s)
    return float(mode * np.pi / tt / omega_orbit)
