"""State layout, reference orbit and chain geometry of the tethered satellite system.

:class:`Kinematics` is a frozen value: the numbers that turn a state vector into positions,
attitudes and link geometry. The model builds one (``TetheredSatelliteSystem.kinematics``) and
uses it in its right-hand side; a criterion binds to it instead of to the model (see
:class:`tsopt.systems.tss.criteria.TSSEnergyCriterion`).

State layout, ``N = n + 2`` nodes in the order S, particles 1..n, P::

    [xi (N, 3) | xi' (N, 3) | q_S (4) | q_P (4) | omega_S (3) | omega_P (3) | filter (4)]

``xi`` are centre-of-mass offsets from the reference circular orbit
``X_ref(t) = R0 (cos W t, sin W t, 0)`` (or absolute positions with ``reference_offset=False``),
``q`` quaternions body -> inertial (scalar first), ``omega`` body angular velocities (rad/s,
state names ``S_wx`` ...), and the PT1 filter states of the winch's sensor signals.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from tsopt.dynamics.base import namespace, scalar
from tsopt.dynamics.rigid_body import quat_to_matrix
from tsopt.dynamics.tether import link_geometry


@dataclass(frozen=True)
class Kinematics:
    """Args:
    N: nodes (station, ``n`` particles, payload).
    R0: radius of the reference orbit (m), the station's initial radius.
    W: rate of the reference orbit ``sqrt(mu / R0^3)`` (rad/s).
    h_S: tether attachment below the station's centre of mass (m).
    reference_offset: positions and velocities are offsets from the reference orbit.
    """

    N: int
    R0: float
    W: float
    h_S: float
    reference_offset: bool

    def at(self, p) -> Kinematics:
        """This layout with the reference orbit and attachment of the prepared parameters ``p``
        (``R0``, ``W``, ``h_S``: numbers, one value per batch member, or traced kernel inputs)."""
        return dataclasses.replace(self, R0=scalar(p["R0"]), W=scalar(p["W"]), h_S=scalar(p["h_S"]))

    @property
    def i_v(self) -> int:  # first velocity component
        return 3 * self.N

    @property
    def i_q(self) -> int:  # first quaternion component (S, then P)
        return 6 * self.N

    @property
    def i_w(self) -> int:  # first body angular velocity component (S, then P)
        return 6 * self.N + 8

    @property
    def i_f(self) -> int:  # first filter state
        return 6 * self.N + 14

    # -- reference orbit ------------------------------------------------------------------
    def reference_phase(self, t, xp):
        """``(cos W t, sin W t)`` of the reference orbit at ``t`` (s)."""
        if xp is torch and not torch.is_tensor(t):
            t = torch.tensor(float(t), dtype=torch.float64)
        if xp is np and isinstance(t, torch.Tensor):
            t = float(t)
        phase = self.W * t
        return xp.cos(phase), xp.sin(phase)

    def reference_orbit(self, t, xp, cs=None):
        """Position (m) and velocity (m/s) of the reference orbit at ``t``, each ``(3,)``; at one
        time per member, ``t`` ``(B,)``, each ``(B, 1, 3)`` (against positions ``(B, N, 3)``)."""
        co, si = self.reference_phase(t, xp) if cs is None else cs
        zero = 0.0 * co
        Xref = xp.stack([self.R0 * co, self.R0 * si, zero], axis=-1)
        Vref = xp.stack([-self.R0 * self.W * si, self.R0 * self.W * co, zero], axis=-1)
        if getattr(co, "ndim", 0) == 1:  # one time per member (a final condition's rescaled time): (B, 1, 3)
            Xref, Vref = Xref[:, None, :], Vref[:, None, :]
        return Xref, Vref

    def absolute(self, t, x):
        """Absolute positions and velocities of the ``N`` centres of mass ``(B, N, 3)`` each, at scalar ``t``."""
        xp = namespace(x)
        r, v = self.split(x)
        if not self.reference_offset:
            return r, v
        Xref, Vref = self.reference_orbit(t, xp)
        return r + Xref, v + Vref

    # -- bodies and chain -----------------------------------------------------------------
    def split(self, x):
        """Centre-of-mass positions and velocities ``(B, N, 3)`` each, as stored."""
        B, N = x.shape[0], self.N
        return x[:, : 3 * N].reshape(B, N, 3), x[:, 3 * N : 6 * N].reshape(B, N, 3)

    # The two rigid bodies are processed together along an axis of length 2 (S, P): one set of
    # array operations for both halves the eager-op count of the hot loop.
    def bodies(self, x):
        """Quaternions ``(B, 2, 4)``, rotation matrices ``(B, 2, 3, 3)``, body rates ``(B, 2, 3)``."""
        B = x.shape[0]
        q = x[:, self.i_q : self.i_q + 8].reshape(B, 2, 4)
        omega_body = x[:, self.i_w : self.i_w + 6].reshape(B, 2, 3)
        return q, quat_to_matrix(q), omega_body

    def attachment_offsets(self, a_P, xp):
        """Attachment offsets along the body x-axes: ``(-h_S, a_P)``, ``(2,)`` or ``(B, 2)``."""
        top = 0.0 * a_P - self.h_S
        if getattr(top, "shape", ()) != getattr(a_P, "shape", ()):  # h_S per member, a_P shared
            a_P = a_P + 0.0 * top
        return xp.stack([top, a_P], axis=-1)

    def nodes(self, r, v, R, omega_body, off):
        """Chain nodes: station attachment, particles, payload attachment (positions, velocities)."""
        xp = namespace(r)
        # Attachment offset b = (a, 0, 0) in the body frame: R b = a R[:, :, 0]; the attachment
        # velocity adds R (omega x b) = a (omega_3 R[:, :, 1] - omega_2 R[:, :, 2]).
        o = off[..., None]
        ends = slice(None, None, self.N - 1)  # nodes 0 and N-1: the two bodies
        att_pos = r[:, ends] + o * R[..., :, 0]
        att_vel = v[:, ends] + o * (omega_body[..., 2:3] * R[..., :, 1] - omega_body[..., 1:2] * R[..., :, 2])
        nodes = xp.concatenate([att_pos[:, :1], r[:, 1:-1], att_pos[:, 1:]], axis=1)
        nodes_vel = xp.concatenate([att_vel[:, :1], v[:, 1:-1], att_vel[:, 1:]], axis=1)
        return nodes, nodes_vel

    def links(self, x, a_P):
        """Link vectors ``(B, n+1, 3)``, lengths, length rates ``(B, n+1)`` and node velocities."""
        xp = namespace(x)
        r, v = self.split(x)
        _, R, omega_body = self.bodies(x)
        nodes, nodes_vel = self.nodes(r, v, R, omega_body, self.attachment_offsets(a_P, xp))
        d, L, Ldot = link_geometry(nodes, nodes_vel)
        return d, L, Ldot, nodes_vel

    def payload_tether_cos(self, x, a_P):
        """``cos`` of the payload's tilt from the tether line ``(B,)``: its attachment axis (body x)
        against the unit vector from its attachment point up the last link."""
        d, L, _, _ = self.links(x, a_P)
        _, R, _ = self.bodies(x)
        up = -d[:, -1] / L[:, -1][:, None]
        return (R[:, 1, :, 0] * up).sum(-1)
