"""Tethered satellite system, paper section 3: station, bead tether, payload, winch control.

Model (section 3.2). Two rigid bodies in free space, the station S and the payload P, each with
6 degrees of freedom (Newton-Euler with gyroscopic terms, quaternion attitude, gravity-gradient
torque and the matching second-order force, :mod:`tsopt.dynamics.gravity`), joined by a bead
tether of ``n`` particles and ``n + 1`` spring-damper links (eqs. 9-12, 18-21,
:mod:`tsopt.dynamics.tether`) attached at points offset from the bodies' centres of mass along
their body x-axes. A winch force ``F_act`` (eqs. 23-25) acts along the first link; its sensor
signals pass a PT1 filter (extra ODE states).

Coordinates. Absolute, Earth-centred, non-rotating, as in eq. (13); but the *state* holds every
node's position and velocity minus those of a known reference circular orbit
``X_ref(t) = R0 (cos W t, sin W t, 0)``, ``W = sqrt(mu / R0^3)`` with ``R0`` the station's initial
radius. The reference is a pure translation of the origin (no rotation: no Coriolis or
centrifugal terms), its acceleration ``-W^2 X_ref`` is subtracted exactly, and the gravity
itself is evaluated at ``X_ref + xi``. Why: the solver's error test is
``|err| < atol + rtol |y|``; with absolute states ``|y| ~ 6.8e6 m`` and ``rtol = 1e-8`` the
positions would be controlled only to ~7 cm and velocities to ~8e-5 m/s, whereas the offsets are
at most the tether length (``1e5 m``), so the same ``rtol`` resolves ~1 mm everywhere and the
station itself (offset ~0) to ``atol``. ``reference_offset=False`` gives the plain absolute state
for comparison (``experiments/tss/README.md``: convergence study).

State layout (per design), ``N = n + 2`` nodes in the order S, particles 1..n, P::

    [xi (N, 3) | xi' (N, 3) | q_S (4) | q_P (4) | w_S (3) | w_P (3) | filter (4)]

``xi`` are centre-of-mass offsets (m), ``q`` quaternions body -> inertial (scalar first), ``w``
body angular velocities (rad/s), and the filter states are the PT1-filtered first-link stretch
(m), its rate (m/s), the in-plane tether angle at the station (rad) and its rate (rad/s);
with ``control="none"`` nothing reads them and they are not integrated (they keep their start).

Body frames: x along the tether attachment axis (at equilibrium the local vertical, pointing
away from the Earth), y along-track, z orbit normal; the orbit lies in the inertial x-y plane.

Scenarios (section 3.3): the quasi-static equilibrium of the system rotating rigidly with the
orbit (:meth:`TetheredSatelliteSystem.equilibrium`, solved, not guessed), then the straight
tether rotated rigidly about the station attachment by ``in_plane_deg`` (towards +along-track)
and ``out_of_plane_deg`` (towards +orbit normal), and a longitudinal displacement
``longitudinal_m`` of the payload with the particles displaced in proportion to their distance
from the station (the quasi-static shape of the first longitudinal mode). Velocities are the
rigid rotation of the equilibrium, so the start is at rest in the orbital frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from tsopt.criteria import AbstractCriterion
from tsopt.dynamics.base import AbstractSystem, Params, namespace
from tsopt.dynamics.control import pt1_rate, winch_force
from tsopt.dynamics.gravity import MU_EARTH, R_EARTH, gravity_gradient_body, point_gravity, point_potential
from tsopt.dynamics.rigid_body import (
    cardan_xyz,
    cross,
    euler_rate,
    quat_from_axis_angle,
    quat_mul,
    quat_rate,
    quat_to_matrix,
    rotate,
    rotate_transposed,
)
from tsopt.dynamics.tether import chain_forces, elastic_energy, element_parameters, link_geometry, link_tension
from tsopt.params import BoundedParameter

ParamLike = float | Mapping[str, float]

#: Control laws and the gains each frees: eqs. (23), (24), (25) and their sum.
CONTROL_LAWS: dict[str, tuple[str, ...]] = {
    "none": (),
    "longitudinal": ("k1", "k2"),
    "lateral": ("k3", "k4"),
    "nonlinear": ("k5",),
    "sum": ("k1", "k2", "k3", "k4", "k5"),
}
GAINS = ("k1", "k2", "k3", "k4", "k5")
GAIN_UNITS = {"k1": "N/m", "k2": "N s/m", "k3": "N/rad", "k4": "N s/rad", "k5": "N s^2/rad^2"}
#: Default design-parameter bounds (value, lower, upper); configs override them.
DEFAULTS = {
    "EA": dict(value=2.8e5, lower=1.0e4, upper=1.0e6),  # N
    "D": dict(value=2500.0, lower=0.0, upper=2.0e4),  # N s
    "a_P": dict(value=0.4, lower=0.05, upper=1.0),  # m
    "k1": dict(value=0.0, lower=-1.0e3, upper=1.0e4),
    "k2": dict(value=0.0, lower=0.0, upper=1.0e6),
    "k3": dict(value=0.0, lower=-1.0e3, upper=1.0e3),
    "k4": dict(value=0.0, lower=-1.0e5, upper=1.0e5),
    "k5": dict(value=0.0, lower=-1.0e8, upper=1.0e8),
}
EQUILIBRIUM_SWEEPS = 12  # contraction ~3 W^2 m_total L / EA ~ 1e-3 per sweep: 12 reach rounding


def _param(spec: ParamLike, name: str, **meta) -> BoundedParameter:
    default = DEFAULTS[name]
    if isinstance(spec, Mapping):
        unknown = set(spec) - {"value", "lower", "upper"}
        if unknown:
            raise ValueError(f"tss design parameter '{name}': unknown key(s) {sorted(unknown)}; allowed: value, lower, upper")
        merged = {**default, **spec}
    else:
        merged = {**default, "value": float(spec)}
    return BoundedParameter(float(merged["value"]), float(merged["lower"]), float(merged["upper"]), name=name, **meta)


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"tss: {name}={value} must be a finite number > 0")
    return value


def _vec3(name: str, value: Sequence[float], positive: bool = False) -> tuple[float, float, float]:
    v = tuple(float(a) for a in value)
    if len(v) != 3 or not all(math.isfinite(a) for a in v) or (positive and min(v) <= 0):
        raise ValueError(f"tss: {name}={list(value)} must be 3 finite numbers" + (" > 0" if positive else ""))
    if positive and not (v[0] + v[1] >= v[2] and v[1] + v[2] >= v[0] and v[0] + v[2] >= v[1]):
        raise ValueError(f"tss: principal moments {name}={list(v)} violate the triangle inequality of a rigid body")
    return v


class TetheredSatelliteSystem(AbstractSystem):
    """The tethered satellite system of section 3 (see the module docstring for the model).

    Args:
        n: number of tether particles (20 for optimization, 50 for validation).
        altitude: initial station altitude above ``R_EARTH`` (m).
        mu: gravitational parameter (m^3/s^2).
        M_S: station mass (kg). I_S: station principal moments (kg m^2) about body x, y, z.
        h_S: distance of the tether attachment from the station's centre of mass, on its
            nadir side (m).
        M_P: payload mass (kg). I_P: payload principal moments (kg m^2).
        L_T: unstretched tether length (m). rho_T: linear density (kg/m).
        EA: axial stiffness (N), D: damping constant (N s), a_P: attachment offset of the
            tether on the payload, along its body x-axis towards the station (m): structural
            design parameters, each a number or ``{value, lower, upper}``.
        control: winch law, one of ``CONTROL_LAWS``; its gains ``k1..k5`` are control design
            parameters (the gains of inactive laws are zero and not design variables).
        k1..k5: gains, numbers or ``{value, lower, upper}`` (units in ``GAIN_UNITS``).
        pt1: filter the sensor signals with a PT1 filter (cutoff ``omega_E``, 1/s); off, the
            law sees the raw signals (the filter states still integrate).
        slack: links carry no compression (default: the paper's bilateral spring).
        in_plane_deg, out_of_plane_deg: rigid rotation of the straight tether about the
            station attachment (deg). longitudinal_m: payload displacement along the tether (m).
        payload_spin: extra initial payload body angular velocity (rad/s), e.g. for tumbling.
        t_end: final time (s).
        reference_offset: state relative to the reference circular orbit (default; see module).
        max_strain: a link longer than ``(1 + max_strain)`` times its rest length marks the
            design failed (a blown-up simulation).
    """

    invalid_reason = "tether blew up: a link exceeded (1 + max_strain) times its rest length"

    def __init__(
        self,
        n: int = 20,
        altitude: float = 400.0e3,
        mu: float = MU_EARTH,
        M_S: float = 415.0e3,
        I_S: Sequence[float] = (1.0e8, 2.0e8, 2.8e8),
        h_S: float = 10.0,
        M_P: float = 170.0,
        I_P: Sequence[float] = (17.0, 14.0, 14.0),
        L_T: float = 20.0e3,
        rho_T: float = 0.3e-3,
        EA: ParamLike = 31548.6,
        D: ParamLike = 2500.0,
        a_P: ParamLike = 0.4,
        control: str = "none",
        k1: ParamLike = 0.0,
        k2: ParamLike = 0.0,
        k3: ParamLike = 0.0,
        k4: ParamLike = 0.0,
        k5: ParamLike = 0.0,
        pt1: bool = True,
        omega_E: float = 1.0,
        slack: bool = False,
        in_plane_deg: float = 0.0,
        out_of_plane_deg: float = 0.0,
        longitudinal_m: float = 0.0,
        payload_spin: Sequence[float] = (0.0, 0.0, 0.0),
        t_end: float = 800.0,
        reference_offset: bool = True,
        max_strain: float = 2.0,
    ) -> None:
        super().__init__()
        if int(n) < 1:
            raise ValueError(f"tss: n={n} particles; need n >= 1")
        if control not in CONTROL_LAWS:
            raise ValueError(f"tss: control='{control}' is unknown; allowed: {list(CONTROL_LAWS)}")
        self.n = int(n)
        self.mu = _positive("mu", mu)
        self.R0 = R_EARTH + _positive("altitude", altitude)  # m, station radius at t = 0
        self.W = math.sqrt(self.mu / self.R0**3)  # rad/s, reference orbit rate
        self.M_S, self.M_P = _positive("M_S", M_S), _positive("M_P", M_P)  # kg
        self.I_S, self.I_P = _vec3("I_S", I_S, True), _vec3("I_P", I_P, True)  # kg m^2
        self.h_S = float(h_S)  # m
        self.L_T, self.rho_T = _positive("L_T", L_T), _positive("rho_T", rho_T)  # m, kg/m
        self.control, self.pt1, self.slack = control, bool(pt1), bool(slack)
        self.omega_E = _positive("omega_E", omega_E)  # 1/s
        self.in_plane = math.radians(float(in_plane_deg))
        self.out_of_plane = math.radians(float(out_of_plane_deg))
        self.longitudinal = float(longitudinal_m)  # m
        self.payload_spin = _vec3("payload_spin", payload_spin)
        self.t_end = _positive("t_end", t_end)
        self.reference_offset = bool(reference_offset)
        self.max_strain = _positive("max_strain", max_strain)
        self.EA = _param(EA, "EA", unit="N", group="structural")
        self.D = _param(D, "D", unit="N s", group="structural")
        self.a_P = _param(a_P, "a_P", unit="m", group="structural")
        gains = {"k1": k1, "k2": k2, "k3": k3, "k4": k4, "k5": k5}
        self._fixed_gains = {}
        for k in GAINS:
            if k in CONTROL_LAWS[control]:
                setattr(self, k, _param(gains[k], k, unit=GAIN_UNITS[k], group="control"))
            else:
                v = gains[k]["value"] if isinstance(gains[k], Mapping) else float(gains[k])
                if v != 0.0:
                    raise ValueError(f"tss: gain {k}={v} is not used by control='{control}'; set it to 0 or pick a law using it")
                self._fixed_gains[k] = 0.0
        m, _, _, l0 = element_parameters(self.rho_T, 1.0, 1.0, self.L_T, self.n)
        self.m, self.l0 = float(m), float(l0)  # kg, m: particle mass and link rest length
        N = self.n + 2
        self.N = N
        inv_m = np.array([1.0 / self.M_S] + [1.0 / self.m] * self.n + [1.0 / self.M_P])[:, None]  # 1/kg
        I2 = np.array([self.I_S, self.I_P])  # kg m^2, (2, 3)
        inv_M = np.array([[1.0 / self.M_S], [1.0 / self.M_P]])
        self._np = {"inv_m": inv_m, "I": I2, "inv_M": inv_M}
        self._torch = {k: torch.tensor(v, dtype=torch.float64) for k, v in self._np.items()}
        names = []
        for comps in (("x", "y", "z"), ("vx", "vy", "vz")):
            for i in range(N):
                node = "S" if i == 0 else ("P" if i == N - 1 else f"p{i}")
                names += [f"{node}_{c}" for c in comps]
        names += [f"S_q{i}" for i in range(4)] + [f"P_q{i}" for i in range(4)]
        names += [f"S_w{c}" for c in "xyz"] + [f"P_w{c}" for c in "xyz"]
        names += ["f_stretch", "f_stretch_rate", "f_theta", "f_theta_rate"]
        self.state_names = tuple(names)
        self.i_v, self.i_q, self.i_w, self.i_f = 3 * N, 6 * N, 6 * N + 8, 6 * N + 14

    # -- parameters -----------------------------------------------------------------------
    def prepare(self, p: Params) -> dict[str, torch.Tensor]:
        EA, D = p["EA"], p["D"]
        _, c, d, _ = element_parameters(self.rho_T, EA, D, self.L_T, self.n)  # eqs. (9)-(12)
        out = {"EA": EA, "D": D, "a_P": p["a_P"], "c": c, "d": d}
        for k in GAINS:
            out[k] = p[k] if k in p else torch.zeros((), dtype=torch.float64, device=EA.device)
        return out

    # -- reference orbit ------------------------------------------------------------------
    def _reference(self, t, xp):
        """``(cos W t, sin W t)`` and the scale of the offset (1, or 0 for absolute states)."""
        if xp is torch and not torch.is_tensor(t):
            t = torch.tensor(float(t), dtype=torch.float64)
        if xp is np:
            t = float(t)
        wt = self.W * t
        return xp.cos(wt), xp.sin(wt)

    def _ref_vectors(self, t, xp, cs=None):
        """Position (m) and velocity (m/s) of the reference orbit at ``t``, each ``(3,)``."""
        co, si = self._reference(t, xp) if cs is None else cs
        zero = 0.0 * co
        Xref = xp.stack([self.R0 * co, self.R0 * si, zero], axis=-1)
        Vref = xp.stack([-self.R0 * self.W * si, self.R0 * self.W * co, zero], axis=-1)
        return Xref, Vref

    def absolute(self, t, x):
        """Absolute positions and velocities of the ``N`` centres of mass ``(B, N, 3)`` each.

        ``t`` is a scalar; for a trajectory use :meth:`absolute_trajectory`.
        """
        xp = namespace(x)
        B, N = x.shape[0], self.N
        r = x[:, : 3 * N].reshape(B, N, 3)
        v = x[:, 3 * N : 6 * N].reshape(B, N, 3)
        if not self.reference_offset:
            return r, v
        Xref, Vref = self._ref_vectors(t, xp)
        return r + Xref, v + Vref

    # -- equations of motion --------------------------------------------------------------
    # The two rigid bodies are processed together along an axis of length 2 (S, P): one set of
    # array operations for both halves the eager-op count of the hot loop.
    def _bodies(self, x):
        B = x.shape[0]
        q = x[:, self.i_q : self.i_q + 8].reshape(B, 2, 4)
        w = x[:, self.i_w : self.i_w + 6].reshape(B, 2, 3)
        return q, quat_to_matrix(q), w

    def _offsets(self, aP, xp):
        """Attachment offsets along the body x-axes: ``(-h_S, a_P)``, ``(2,)`` or ``(B, 2)``."""
        return xp.stack([0.0 * aP - self.h_S, aP], axis=-1)

    def _nodes(self, r, v, R, w, off):
        """Chain nodes: station attachment, particles, payload attachment (offset frame)."""
        xp = namespace(r)
        # Attachment offset b = (a, 0, 0) in the body frame: R b = a R[:, :, 0]; the attachment
        # velocity adds R (w x b) = a (w3 R[:, :, 1] - w2 R[:, :, 2]).
        o = off[..., None]
        ends = slice(None, None, self.N - 1)  # nodes 0 and N-1: the two bodies
        att_pos = r[:, ends] + o * R[..., :, 0]
        att_vel = v[:, ends] + o * (w[..., 2:3] * R[..., :, 1] - w[..., 1:2] * R[..., :, 2])
        nodes = xp.concatenate([att_pos[:, :1], r[:, 1:-1], att_pos[:, 1:]], axis=1)
        nodes_vel = xp.concatenate([att_vel[:, :1], v[:, 1:-1], att_vel[:, 1:]], axis=1)
        return nodes, nodes_vel

    def _signals(self, cs, d0, dv0, L0, Ldot0, xp):
        """Sensor signals: first-link stretch and rate, in-plane tether angle and rate (eq. 24).

        ``theta = atan(a / b)``: ``a`` the along-track and ``b`` the downward component of the
        first link in the reference orbital frame ``(e_r, e_t)`` that rotates at ``W``;
        ``cs = (cos W t, sin W t)``.
        """
        co, si = cs
        a = -d0[:, 0] * si + d0[:, 1] * co
        b = -(d0[:, 0] * co + d0[:, 1] * si)
        adot = -dv0[:, 0] * si + dv0[:, 1] * co + self.W * b
        bdot = -(dv0[:, 0] * co + dv0[:, 1] * si) - self.W * a
        theta = xp.arctan(a / b) if xp is np else torch.atan(a / b)
        theta_dot = (adot * b - a * bdot) / (a * a + b * b)
        return xp.stack([L0 - self.l0, Ldot0, theta, theta_dot], axis=-1)

    def _consts(self, xp, x):
        if xp is np:
            return self._np
        if self._torch["I"].device != x.device:
            self._torch = {k: v.to(x.device) for k, v in self._torch.items()}
        return self._torch

    def _split(self, x):
        B, N = x.shape[0], self.N
        return x[:, : 3 * N].reshape(B, N, 3), x[:, 3 * N : 6 * N].reshape(B, N, 3)

    def rhs(self, t, x, p):
        xp = namespace(x)
        k = self._consts(xp, x)
        B, N = x.shape[0], self.N
        r, v = self._split(x)
        q, R, w = self._bodies(x)
        aP = p["a_P"]
        off = self._offsets(aP, xp)  # (2,) or (B, 2)
        nodes, nodes_vel = self._nodes(r, v, R, w, off)
        d, L, Ldot = link_geometry(nodes, nodes_vel)
        T = link_tension(L, Ldot, p["c"], p["d"], self.l0, self.slack)  # eqs. (20)-(21)
        cs = self._reference(t, xp)
        filt = x[:, self.i_f : self.i_f + 4]
        if self.control == "none":  # nothing reads the sensors: the filter states stay constant
            dfilt = 0.0 * filt
        else:
            signals = self._signals(cs, d[:, 0], nodes_vel[:, 1] - nodes_vel[:, 0], L[:, 0], Ldot[:, 0], xp)
            dfilt = pt1_rate(filt, signals, self.omega_E)
            s = filt if self.pt1 else signals
            F_act = winch_force(p["k1"], p["k2"], p["k3"], p["k4"], p["k5"], s[:, 0], s[:, 1], s[:, 2], s[:, 3])
            # The winch pulls particle 1 towards the station with F_act (x_S - x_1) / l_S (eq. 23ff)
            # and the station towards particle 1: the same as adding F_act to the first link's tension.
            T = xp.concatenate([T[:, :1] + F_act[:, None], T[:, 1:]], axis=1)
        F = chain_forces(d, L, T)  # eq. (18) without gravity
        if self.reference_offset:
            Xref, _ = self._ref_vectors(t, xp, cs)
            R_abs = r + Xref
        else:
            R_abs = r
        g = point_gravity(R_abs, self.mu)  # eq. (19)
        ends = slice(None, None, N - 1)
        Fatt = F[:, ends]  # (B, 2, 3) attachment forces on S and P
        tau, F2 = gravity_gradient_body(rotate_transposed(R, R_abs[:, ends]), k["I"], self.mu, potential=False)
        acc = g + F * k["inv_m"]
        F2w = rotate(R, F2) * k["inv_M"]
        acc = xp.concatenate([acc[:, :1] + F2w[:, :1], acc[:, 1:-1], acc[:, -1:] + F2w[:, 1:]], axis=1)
        if self.reference_offset:  # minus the reference orbit's acceleration -W^2 X_ref
            acc = acc + (self.W * self.W) * Xref
        # torque of the attachment force about the centre of mass, body frame:
        # b x (R^T F) with b = (a, 0, 0) is (0, -a F_z, a F_y)
        Fb = rotate_transposed(R, Fatt)
        tau = tau + xp.stack([0.0 * Fb[..., 0], -off * Fb[..., 2], off * Fb[..., 1]], axis=-1)
        parts = [
            v.reshape(B, 3 * N), acc.reshape(B, 3 * N), quat_rate(q, w).reshape(B, 8),
            euler_rate(k["I"], w, tau).reshape(B, 6), dfilt,
        ]
        return xp.concatenate(parts, axis=-1)

    def valid(self, x, p):
        xp = namespace(x)
        B, N = x.shape[0], self.N
        r = x[:, : 3 * N].reshape(B, N, 3)
        dd = r[:, 1:] - r[:, :-1]
        L2 = (dd * dd).sum(-1)
        # centre-of-mass distances; the end links also span the attachment offsets
        lim = ((1.0 + self.max_strain) * self.l0 + self.h_S + 10.0) ** 2
        ok = (L2 < lim).all(-1) if xp is torch else np.all(L2 < lim, axis=-1)
        return ok

    # -- the quasi-static equilibrium -----------------------------------------------------
    def equilibrium(self, p: Params) -> dict[str, torch.Tensor]:
        """Quasi-static equilibrium: the system rotating rigidly on a radial line, eq. (22).

        Unknowns: the radial positions of the particles and the payload and the common
        angular rate ``w_e``; the station's centre of mass stays at ``R0``. Each node balances
        gravity minus the centripetal force ``mu/r^2 - w_e^2 r`` (the gravity-gradient excess)
        against the link tensions; the station's balance fixes ``w_e``; the bodies' second-order
        gravity forces are included. Solved by sweeps (tensions bottom-up, then ``w_e``, then
        positions top-down), a contraction of ratio ~``3 w^2 m_total L_T / EA`` (~1e-3),
        ``EQUILIBRIUM_SWEEPS`` times: differentiable and complex-analytic, so gradients (and
        complex-step tangents) see how the start moves with ``EA`` and the gains.

        Returns:
            ``rho`` (B, N) radial offsets from ``R0`` of the centres of mass (m), ``T`` (B, n+1)
            link tensions (N), ``w`` (B,) the angular rate (rad/s), ``stretch`` (B, n+1).
        """
        c, k1, aP = p["c"], p["k1"], p["a_P"]
        B = _batch(p)
        ref = c
        c = _expand(c, B)
        k1 = _expand(k1, B).to(c.dtype)
        aP = _expand(aP, B).to(c.dtype)
        n, mu, R0, l0, m = self.n, self.mu, self.R0, self.l0, self.m
        cw = torch.cat([(c + k1)[:, None], c[:, None].expand(B, n)], dim=1)  # link stiffness incl. k1
        idx = torch.arange(1, n + 2, dtype=torch.float64, device=ref.device)
        top = -self.h_S  # offset of the station attachment
        rho_att = top - idx * l0  # unstretched node offsets: particles 1..n, payload attachment
        rho_att = rho_att.to(c.dtype).expand(B, n + 1)
        w2 = torch.full((B,), mu / R0**3, dtype=c.dtype, device=ref.device)
        IS, IP = self.I_S, self.I_P
        for _ in range(EQUILIBRIUM_SWEEPS):
            r_part = R0 + rho_att[:, :n]
            rP = R0 + rho_att[:, n] - aP
            g_part = mu / (r_part * r_part) - w2[:, None] * r_part  # inward excess (m/s^2)
            F2P = -1.5 * mu * (IP[1] + IP[2] - 2.0 * IP[0]) / rP**4  # radial, outward positive
            T_n = self.M_P * (mu / (rP * rP) - w2 * rP) - F2P
            # T_{i-1} = T_i + m g_i: reversed cumulative sum
            acc = torch.flip(torch.cumsum(torch.flip(m * g_part, [1]), 1), [1])
            T = torch.cat([T_n[:, None] + acc, T_n[:, None]], dim=1)  # links 0..n
            F2S = -1.5 * mu * (IS[1] + IS[2] - 2.0 * IS[0]) / R0**4
            w2 = (mu / R0**2 + (T[:, 0] - F2S) / self.M_S) / R0
            stretch = T / cw
            rho_att = top - torch.cumsum(l0 + stretch, dim=1)
        rho = torch.cat([torch.zeros_like(rho_att[:, :1]), rho_att[:, :n], (rho_att[:, n] - aP)[:, None]], dim=1)
        return {"rho": rho, "T": T, "w": torch.sqrt(w2), "stretch": stretch, "attach_P": rho_att[:, n]}

    def _offset_rotation(self) -> np.ndarray:
        """Quaternion of the rigid rotation of the straight tether (scenario offsets)."""
        q_ip = quat_from_axis_angle([0.0, 0.0, 1.0], -self.in_plane)  # -x -> (-cos, sin, 0)
        u_ip = np.array([-math.cos(self.in_plane), math.sin(self.in_plane), 0.0])
        axis = np.cross(u_ip, [0.0, 0.0, 1.0])
        q_op = quat_from_axis_angle(axis, self.out_of_plane)
        return quat_mul(q_op, q_ip)

    def initial_state(self, p: Params) -> torch.Tensor:
        eq = self.equilibrium(p)
        rho, w = eq["rho"], eq["w"]
        B, N = rho.shape[0], self.N
        dt = rho.dtype
        dev = rho.device
        q_off = self._offset_rotation()
        R_off = quat_to_matrix(q_off)
        u = torch.tensor(R_off @ np.array([-1.0, 0.0, 0.0]), dtype=torch.float64, device=dev)  # tether direction
        # distance along the tether from the station attachment, then the longitudinal field
        s = (-self.h_S) - rho[:, 1:]  # (B, n+1) particles and payload CM
        s_att = (-self.h_S) - eq["attach_P"]
        s = s * (1.0 + self.longitudinal / s_att[:, None])
        base = torch.tensor([-self.h_S, 0.0, 0.0], dtype=torch.float64, device=dev)
        pos_t = base + s[..., None] * u  # (B, n+1, 3)
        pos = torch.cat([torch.zeros(B, 1, 3, dtype=dt, device=dev), pos_t.to(dt)], dim=1)  # offsets from (R0, 0, 0)
        # rigid rotation at w about z: V = w z x X_abs, minus the reference velocity (0, R0 W, 0)
        wc = w[:, None]
        vel = torch.stack(
            [-wc * pos[..., 1], wc * pos[..., 0] + self.R0 * (w - self.W)[:, None], 0.0 * pos[..., 2]], dim=-1
        )
        if not self.reference_offset:
            pos = pos + torch.tensor([self.R0, 0.0, 0.0], dtype=torch.float64, device=dev)
            vel = vel + torch.tensor([0.0, self.R0 * self.W, 0.0], dtype=torch.float64, device=dev)
        qS = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64, device=dev).expand(B, 4)
        qP = torch.tensor(q_off, dtype=torch.float64, device=dev).expand(B, 4)
        zero = torch.zeros_like(w)
        wS = torch.stack([zero, zero, w], dim=-1)
        # payload body rate: the orbital rate about the inertial z in body components, plus spin
        zb = torch.tensor(R_off.T @ np.array([0.0, 0.0, 1.0]), dtype=torch.float64, device=dev)
        wP = w[:, None] * zb + torch.tensor(self.payload_spin, dtype=torch.float64, device=dev)
        filt = torch.zeros(B, 4, dtype=dt, device=dev)  # set below to the signals of x0
        parts = [pos.reshape(B, 3 * N), vel.reshape(B, 3 * N), qS.to(dt), qP.to(dt), wS, wP.to(dt), filt]
        x0 = torch.cat([t.to(dt) for t in parts], dim=-1)
        # exact filter start: the signals of x0 itself
        x0 = self._filter_start(x0, p)
        return x0

    def _filter_start(self, x0, p):
        """Set the filter states to the sensor signals of the initial state (filter at rest)."""
        B = x0.shape[0]
        aP = _expand(p["a_P"], B).to(x0.dtype)
        d, L, Ldot, nodes_vel = self._links(x0, aP)
        cs = self._reference(torch.tensor(0.0, dtype=torch.float64), torch)
        sig = self._signals(cs, d[:, 0], nodes_vel[:, 1] - nodes_vel[:, 0], L[:, 0], Ldot[:, 0], torch)
        return torch.cat([x0[:, : self.i_f], sig.to(x0.dtype)], dim=-1)

    # -- diagnostics ----------------------------------------------------------------------
    def _links(self, x, aP):
        xp = namespace(x)
        r, v = self._split(x)
        q, R, w = self._bodies(x)
        nodes, nodes_vel = self._nodes(r, v, R, w, self._offsets(aP, xp))
        d, L, Ldot = link_geometry(nodes, nodes_vel)
        return d, L, Ldot, nodes_vel

    def links(self, t, x, p):
        """Link vectors ``(B, n+1, 3)``, lengths and length rates ``(B, n+1)`` (m, m/s)."""
        d, L, Ldot, _ = self._links(x, p["a_P"])
        return d, L, Ldot

    def invariants(self, t, x, p):
        """Total energy (J) ``(B,)`` and angular momentum about the Earth's centre ``(B, 3)`` (kg m^2/s).

        Energy: kinetic (translation and spin) + point and second-order gravity + springs;
        both are conserved with ``D = 0`` and no actuator (the winch does work otherwise).
        Totals are ~1e13 J and ~1e16 kg m^2/s; float64 resolves them to ~1e-3 J and ~1 kg m^2/s.
        """
        xp = namespace(x)
        k = self._consts(xp, x)
        q, R, w = self._bodies(x)
        R_abs, V_abs = self.absolute(t, x)
        mass = 1.0 / k["inv_m"][:, 0]
        kin = 0.5 * (mass * (V_abs * V_abs).sum(-1)).sum(-1)
        kin = kin + 0.5 * (k["I"] * w * w).sum(-1).sum(-1)
        pot = (mass * point_potential(R_abs, self.mu)).sum(-1)
        ends = slice(None, None, self.N - 1)
        _, _, V2 = gravity_gradient_body(rotate_transposed(R, R_abs[:, ends]), k["I"], self.mu)
        _, L, _ = self.links(t, x, p)
        E = kin + pot + V2.sum(-1) + elastic_energy(L, p["c"], self.l0, self.slack)
        H = (mass[:, None] * cross(R_abs, V_abs)).sum(1) + rotate(R, k["I"] * w).sum(1)
        return E, H

    def payload_attitude(self, t: np.ndarray, x: np.ndarray) -> dict[str, np.ndarray]:
        """The payload's attitude relative to the reference orbital frame (numpy, post-processing).

        Returns ``alpha, beta, gamma`` (rad): Cardan x-y-z angles of the body frame in the
        orbital frame (the paper's beta_P, gamma_P about the body y- and z-axes), and ``tilt``
        (rad, 0..pi): the angle between the body x-axis (attachment axis) and the local
        vertical, free of any singularity; ``tilt > pi/2`` means the payload is upside down.
        Args: t ``(T,)``, x ``(T, B, n_state)``.
        """
        T, B = x.shape[:2]
        xs = x.reshape(T * B, -1)
        _, R, _ = self._bodies(xs)
        RP = R[:, 1].reshape(T, B, 3, 3)
        co, si = np.cos(self.W * t)[:, None], np.sin(self.W * t)[:, None]
        # orbital frame (e_r, e_t, e_n) as columns; R_rel = F^T R_P
        er = np.stack([co, si, 0 * co], -1)
        et = np.stack([-si, co, 0 * co], -1)
        en = np.stack([0 * co, 0 * co, 1 + 0 * co], -1)
        Fm = np.stack([er, et, en], axis=-1)  # (T, B, 3, 3) columns
        Rrel = np.einsum("tbji,tbjk->tbik", Fm, RP)
        ang = cardan_xyz(Rrel)
        tilt = np.arccos(np.clip(Rrel[..., 0, 0], -1.0, 1.0))
        return {"alpha": ang[..., 0], "beta": ang[..., 1], "gamma": ang[..., 2], "tilt": tilt}

    def orbital_frame(self, t: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Components in the reference orbital frame ``(e_r, e_t, e_n)`` of inertial vectors.

        Args:
            t: times ``(T,)`` (s). X: ``(T, ..., 3)`` inertial vectors.
        """
        co, si = np.cos(self.W * t), np.sin(self.W * t)
        sh = (len(t),) + (1,) * (X.ndim - 2)
        co, si = co.reshape(sh), si.reshape(sh)
        return np.stack([X[..., 0] * co + X[..., 1] * si, -X[..., 0] * si + X[..., 1] * co, X[..., 2]], axis=-1)


def _batch(p) -> int:
    shape = torch.broadcast_shapes(*(v.shape for v in p.values() if torch.is_tensor(v)))
    return shape[0] if shape else 1


def _expand(v, B):
    return v.expand(B) if v.ndim == 1 else v.reshape(1).expand(B)


class TSSEnergyCriterion(AbstractCriterion):
    """Energy criterion of eqs. (30)-(31): ``psi = int M_P (v_P - v_ref)^2 / 2 + c dl_P^2 / 2 dt``.

    ``v_P`` is the payload's inertial speed, ``v_ref = W R_P`` (``W`` the reference orbit rate,
    ``R_P`` the payload's distance from the Earth's centre), ``dl_P`` the overall stretch of
    the tether (sum of link lengths minus ``L_T``) and ``c = EA / L_T`` the stiffness of the
    whole tether (our reading of the paper's ``c``: then ``c dl^2 / 2`` is the energy stored in a
    uniformly stretched tether).

    Args:
        weight_kinetic, weight_elastic: factors of the two terms.
    """

    n_integrands = 1

    def __init__(self, weight_kinetic: float = 1.0, weight_elastic: float = 1.0) -> None:
        super().__init__()
        self.weight_kinetic, self.weight_elastic = float(weight_kinetic), float(weight_elastic)
        self._system: list[TetheredSatelliteSystem] = []

    def bind(self, system) -> None:
        if not isinstance(system, TetheredSatelliteSystem):
            raise TypeError(f"TSSEnergyCriterion needs a TetheredSatelliteSystem, got {type(system).__name__}")
        self._system = [system]

    def integrand(self, t, x, xdot, p):
        sys = self._system[0]
        xp = namespace(x)
        R_abs, V_abs = sys.absolute(t, x)
        RP, VP = R_abs[:, -1], V_abs[:, -1]
        speed = xp.sqrt((VP * VP).sum(-1))
        v_ref = sys.W * xp.sqrt((RP * RP).sum(-1))
        _, L, _ = sys.links(t, x, p)
        dl = L.sum(-1) - sys.L_T
        c_tot = p["EA"] / sys.L_T
        f = self.weight_kinetic * 0.5 * sys.M_P * (speed - v_ref) ** 2 + self.weight_elastic * 0.5 * c_tot * dl * dl
        return f[:, None]
