"""Scenarios of the tethered satellite system (section 3.3): the solved equilibrium and the offsets.

The start of every scenario is the quasi-static equilibrium of the system rotating rigidly with
the orbit (:func:`equilibrium`, solved, not guessed), then the straight tether rotated rigidly
about the station attachment by ``in_plane`` (towards +along-track) and ``out_of_plane``
(towards +orbit normal), and a longitudinal displacement ``longitudinal`` of the payload with
the particles displaced in proportion to their distance from the station (the quasi-static
shape of the first longitudinal mode). Velocities are the rigid rotation of the equilibrium,
so the start is at rest in the orbital frame. The offsets are arguments of
:func:`start_state`, not state of the model: the equilibrium itself is ``start_state(system, p)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from tsopt.dynamics.base import Params, batch_shape, per_member, scalar
from tsopt.dynamics.rigid_body import quat_from_axis_angle, quat_mul, quat_to_matrix

if TYPE_CHECKING:
    from tsopt.systems.tss.model import TetheredSatelliteSystem

EQUILIBRIUM_SWEEPS = 12  # contraction ~3 W^2 m_total L / EA ~ 1e-3 per sweep: 12 reach rounding


def batch_size(p) -> int:
    shape = batch_shape(p)
    return shape[0] if shape else 1


def expand_batch(v, B):
    return v.expand(B) if v.ndim == 1 else v.reshape(1).expand(B)


def _col(v):
    """A per-member ``(B,)`` value as a column ``(B, 1)`` against ``(B, k)`` arrays; numbers as they are."""
    return v[:, None] if isinstance(v, torch.Tensor) and v.ndim == 1 else v


def equilibrium(system: TetheredSatelliteSystem, p: Params) -> dict[str, torch.Tensor]:
    """Quasi-static equilibrium: the system rotating rigidly on a radial line, eq. (22).

    Unknowns: the radial positions of the particles and the payload and the common
    angular rate ``w_e``; the station's centre of mass stays at ``R0``. Each node balances
    gravity minus the centripetal force ``mu/r^2 - w_e^2 r`` (the gravity-gradient excess)
    against the link tensions; the station's balance fixes ``w_e``; the bodies' second-order
    gravity forces are included. Solved by sweeps (tensions bottom-up, then ``w_e``, then
    positions top-down), a contraction of ratio ~``3 w_e^2 m_total L_T / EA`` (~1e-3),
    ``EQUILIBRIUM_SWEEPS`` times: differentiable and complex-analytic, so gradients (and
    complex-step tangents) see how the start moves with ``EA`` and the gains.

    Args:
        system: the model (masses, inertias, tether discretization).
        p: prepared parameters (:meth:`TetheredSatelliteSystem.prepare`), 0-d or ``(B,)``.

    Returns:
        ``rho`` (B, N) radial offsets from ``R0`` of the centres of mass (m), ``T`` (B, n+1)
        link tensions (N), ``w`` (B,) the equilibrium angular rate ``w_e`` (rad/s),
        ``stretch`` (B, n+1) (m) and ``attach_P`` (B,) the payload attachment's offset (m).
    """
    c, k1, a_P = p["c"], p["k1"], p["a_P"]
    if system.winch_reference == "equilibrium":  # the winch holds its set point: no force at rest
        k1 = 0.0 * k1
    B = batch_size(p)
    ref = c
    # one dtype for all: complex as soon as one of them carries a complex-step tangent
    # (casting a complex k1 or a_P to a real c's dtype would drop their tangents)
    dt = torch.promote_types(torch.promote_types(c.dtype, torch.as_tensor(k1).dtype), torch.as_tensor(a_P).dtype)
    c = expand_batch(c, B).to(dt)
    k1 = expand_batch(k1, B).to(dt)
    a_P = expand_batch(a_P, B).to(dt)
    n = system.n
    mu, R0, l0, m = (scalar(p[k]) for k in ("mu", "R0", "l0", "m"))
    M_S, M_P, h_S = scalar(p["M_S"]), scalar(p["M_P"]), scalar(p["h_S"])
    IP = [scalar(p[f"I_P_{a}"]) for a in "xyz"]
    link_stiffness = torch.cat([(c + k1)[:, None], c[:, None].expand(B, n)], dim=1)  # N/m, incl. k1
    idx = torch.arange(1, n + 2, dtype=torch.float64, device=ref.device)
    top = -h_S  # offset of the station attachment
    rho_att = _col(top) - idx * _col(l0)  # unstretched node offsets: particles 1..n, payload attachment
    rho_att = rho_att.to(c.dtype).expand(B, n + 1)
    mu_R0_3, mu_R0_2, F2S = scalar(p["mu_R0_3"]), scalar(p["mu_R0_2"]), scalar(p["F2S"])
    if isinstance(mu_R0_3, float):
        omega2 = torch.full((B,), mu_R0_3, dtype=c.dtype, device=ref.device)  # w_e^2, 1/s^2
    else:
        omega2 = mu_R0_3.to(c.dtype).expand(B)
    for _ in range(EQUILIBRIUM_SWEEPS):
        r_part = _col(R0) + rho_att[:, :n]
        rP = R0 + rho_att[:, n] - a_P
        # a constant over a tensor as torch computes a number over one, 1 / tensor times the
        # number, so that members with their own constants are computed as their own models
        g_part = torch.reciprocal(r_part * r_part) * _col(mu) - omega2[:, None] * r_part  # inward excess (m/s^2)
        F2P = torch.reciprocal(rP**4) * (-1.5 * mu * (IP[1] + IP[2] - 2.0 * IP[0]))  # radial, outward positive
        T_n = M_P * (torch.reciprocal(rP * rP) * mu - omega2 * rP) - F2P
        # T_{i-1} = T_i + m g_i: reversed cumulative sum
        weight_below = torch.flip(torch.cumsum(torch.flip(_col(m) * g_part, [1]), 1), [1])
        T = torch.cat([T_n[:, None] + weight_below, T_n[:, None]], dim=1)  # links 0..n
        omega2 = (mu_R0_2 + (T[:, 0] - F2S) / M_S) / R0
        stretch = T / link_stiffness
        rho_att = _col(top) - torch.cumsum(_col(l0) + stretch, dim=1)
    rho = torch.cat([torch.zeros_like(rho_att[:, :1]), rho_att[:, :n], (rho_att[:, n] - a_P)[:, None]], dim=1)
    return {"rho": rho, "T": T, "w": torch.sqrt(omega2), "stretch": stretch, "attach_P": rho_att[:, n]}


def offset_rotation(in_plane: float, out_of_plane: float) -> np.ndarray:
    """Quaternion of the rigid rotation of the straight tether by the two angles (rad)."""
    q_ip = quat_from_axis_angle([0.0, 0.0, 1.0], -in_plane)  # -x -> (-cos, sin, 0)
    u_ip = np.array([-math.cos(in_plane), math.sin(in_plane), 0.0])
    axis = np.cross(u_ip, [0.0, 0.0, 1.0])
    q_op = quat_from_axis_angle(axis, out_of_plane)
    return quat_mul(q_op, q_ip)


def start_state(
    system: TetheredSatelliteSystem,
    p: Params,
    in_plane=0.0,
    out_of_plane=0.0,
    longitudinal=0.0,
    payload_spin: Sequence = (0.0, 0.0, 0.0),
    scaled: bool = False,
) -> torch.Tensor:
    """The equilibrium moved by the scenario's offsets, filter states zero, ``(B, n_state)``.

    Args:
        system: the model. p: prepared parameters.
        in_plane, out_of_plane: rigid rotation of the straight tether (rad): numbers, or
            ``(B,)`` tensors (one per member).
        longitudinal: payload displacement along the tether (m): a number, or a tensor ``()`` /
            ``(B,)`` (per design, e.g. scaled with EA).
        payload_spin: extra payload body angular velocity (rad/s), three numbers or ``(B,)``.
        scaled: ``longitudinal`` is a function of the design (a tensor scaled with EA), not a
            constant of the scenario.
    """
    eq = equilibrium(system, p)
    rho, omega_e = eq["rho"], eq["w"]
    B, N = rho.shape[0], system.N
    dt = rho.dtype
    dev = rho.device
    h_S, R0, W = scalar(p["h_S"]), scalar(p["R0"]), scalar(p["W"])
    angles = per_member(lambda a: {"ip": a["ip"], "op": a["op"]}, {"ip": in_plane, "op": out_of_plane})
    if isinstance(angles["ip"], float):
        q_off = offset_rotation(in_plane, out_of_plane)
        R_off = quat_to_matrix(q_off)
        tether_dir = torch.tensor(R_off @ np.array([-1.0, 0.0, 0.0]), dtype=torch.float64, device=dev)
        zb = torch.tensor(R_off.T @ np.array([0.0, 0.0, 1.0]), dtype=torch.float64, device=dev)
        qP = torch.tensor(q_off, dtype=torch.float64, device=dev).expand(B, 4)
    else:  # one rotation per member
        ip, op = (angles[k].expand(B) if angles[k].numel() == 1 else angles[k] for k in ("ip", "op"))
        q_all = np.stack([offset_rotation(float(a), float(b)) for a, b in zip(ip, op)])
        R_all = quat_to_matrix(q_all)
        tether_dir = torch.tensor(R_all @ np.array([-1.0, 0.0, 0.0]), dtype=torch.float64, device=dev)[:, None, :]
        zb = torch.tensor(np.einsum("bji,j->bi", R_all, np.array([0.0, 0.0, 1.0])), dtype=torch.float64, device=dev)
        qP = torch.tensor(q_all, dtype=torch.float64, device=dev)
    # distance along the tether from the station attachment, then the longitudinal field
    s = _col(-h_S) - rho[:, 1:]  # (B, n+1) particles and payload CM
    s_att = (-h_S) - eq["attach_P"]
    if torch.is_tensor(longitudinal) and longitudinal.ndim == 1:  # per design (B,)
        longitudinal = longitudinal[:, None]
    if scaled:
        s = s * (1.0 + longitudinal / s_att[:, None])
    else:  # a constant over a tensor as torch computes a number over one (see equilibrium)
        s = s * (1.0 + torch.reciprocal(s_att[:, None]) * longitudinal)
    if isinstance(h_S, float):
        base = torch.tensor([-h_S, 0.0, 0.0], dtype=torch.float64, device=dev)
    else:
        base = torch.stack([-h_S, 0.0 * h_S, 0.0 * h_S], dim=-1)[:, None, :]
    pos_t = base + s[..., None] * tether_dir  # (B, n+1, 3)
    pos = torch.cat([torch.zeros(B, 1, 3, dtype=dt, device=dev), pos_t.to(dt)], dim=1)  # offsets from (R0, 0, 0)
    # rigid rotation at w_e about z: V = w_e z x X_abs, minus the reference velocity (0, R0 W, 0)
    rate = omega_e[:, None]
    vel = torch.stack(
        [-rate * pos[..., 1], rate * pos[..., 0] + _col(R0 * (omega_e - W)), 0.0 * pos[..., 2]], dim=-1
    )
    if not system.reference_offset:
        if isinstance(R0, float):
            pos = pos + torch.tensor([R0, 0.0, 0.0], dtype=torch.float64, device=dev)
            vel = vel + torch.tensor([0.0, R0 * W, 0.0], dtype=torch.float64, device=dev)
        else:
            zero = 0.0 * R0
            pos = pos + torch.stack([R0, zero, zero], dim=-1)[:, None, :]
            vel = vel + torch.stack([zero, R0 * W, zero], dim=-1)[:, None, :]
    qS = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64, device=dev).expand(B, 4)
    zero = torch.zeros_like(omega_e)
    omega_S = torch.stack([zero, zero, omega_e], dim=-1)
    # payload body rate: the orbital rate about the inertial z in body components, plus spin
    if all(isinstance(w, float) for w in payload_spin):
        spin = torch.tensor(payload_spin, dtype=torch.float64, device=dev)
    else:
        spin = torch.stack([torch.as_tensor(w, dtype=torch.float64, device=dev).expand(B) for w in payload_spin], dim=-1)
    omega_P = omega_e[:, None] * zb + spin
    filt = torch.zeros(B, 4, dtype=dt, device=dev)  # the model sets them to the signals of this state
    parts = [pos.reshape(B, 3 * N), vel.reshape(B, 3 * N), qS.to(dt), qP.to(dt), omega_S, omega_P.to(dt), filt]
    return torch.cat([t.to(dt) for t in parts], dim=-1)
