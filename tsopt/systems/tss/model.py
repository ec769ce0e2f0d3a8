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

State layout: :mod:`tsopt.systems.tss.kinematics`; the filter states are the PT1-filtered
first-link stretch (m), its rate (m/s), the in-plane tether angle at the station (rad) and its
rate (rad/s); with ``control="none"`` nothing reads them and they are not integrated (they keep
their start).

Body frames: x along the tether attachment axis (at equilibrium the local vertical, pointing
away from the Earth), y along-track, z orbit normal; the orbit lies in the inertial x-y plane.

Scenarios (section 3.3): :mod:`tsopt.systems.tss.scenario`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from tsopt.dynamics.base import AbstractSystem, Params, namespace, per_member, scalar
from tsopt.dynamics.control import pt1_rate, winch_force
from tsopt.dynamics.gravity import MU_EARTH, R_EARTH, gravity_gradient_body, point_gravity, point_potential
from tsopt.dynamics.rigid_body import cardan_xyz, cross, euler_rate, quat_rate, rotate, rotate_transposed
from tsopt.dynamics.tether import chain_forces, elastic_energy, element_parameters, link_geometry, link_tension
from tsopt.params import ParamSpec, make_parameter, positive
from tsopt.systems.tss.kinematics import Kinematics
from tsopt.systems.tss.parameters import (
    CONTROL_LAWS,
    DEFAULTS,
    GAIN_UNITS,
    GAINS,
    NORMALIZED_DEFAULTS,
    NORMALIZED_GAIN_UNITS,
    spec_value,
    vec3,
)
from tsopt.systems.tss.scenario import equilibrium, expand_batch, start_state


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
            design parameters, each a number or ``{value, lower, upper}`` (defaults:
            :data:`tsopt.systems.tss.parameters.DEFAULTS`).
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
        winch_reference: what the longitudinal law's ``l`` is measured from. ``"rest"`` (the
            default): the first link's stretch, length minus rest length; the winch then acts
            as a spring in parallel with the first element, the equilibrium includes ``k1`` and
            so the start moves with ``k1``. ``"equilibrium"``: the first link's length minus its
            length in the uncontrolled equilibrium (a winch holding its set point there); the
            start is then the same for every gain, so its energy does not depend on them
            (section 3.4's advice), and ``F_act = 0`` at rest.
        normalized_gains: ``k1`` and ``k2`` are given and optimized in units of the first
            element's stiffness ``c_1 = EA / l0`` and damping ``d_1 = D / l0``, as Table 2 lists
            them (``k1 / c_1``, ``k2 / d_1``); :meth:`prepare` multiplies them out.
        offset_energy_fixed: scale the longitudinal offset as ``sqrt(EA_nominal / EA)``, so that
            the energy it stores in the tether, ``EA dl^2 / (2 L_T)``, is the same for every
            ``EA`` (section 3.4's advice for structural design variables; the swing's offset is
            a rotation and does not depend on ``EA``).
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
        EA: ParamSpec = DEFAULTS["EA"]["value"],
        D: ParamSpec = DEFAULTS["D"]["value"],
        a_P: ParamSpec = DEFAULTS["a_P"]["value"],
        control: str = "none",
        k1: ParamSpec = DEFAULTS["k1"]["value"],
        k2: ParamSpec = DEFAULTS["k2"]["value"],
        k3: ParamSpec = DEFAULTS["k3"]["value"],
        k4: ParamSpec = DEFAULTS["k4"]["value"],
        k5: ParamSpec = DEFAULTS["k5"]["value"],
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
        winch_reference: str = "rest",
        normalized_gains: bool = False,
        offset_energy_fixed: bool = False,
    ) -> None:
        super().__init__()
        if int(n) < 1:
            raise ValueError(f"tss: n={n} particles; need n >= 1")
        if winch_reference not in ("rest", "equilibrium"):
            raise ValueError(f"tss: winch_reference='{winch_reference}' is unknown; allowed: ['rest', 'equilibrium']")
        self.winch_reference, self.normalized_gains = winch_reference, bool(normalized_gains)
        self.offset_energy_fixed = bool(offset_energy_fixed)
        if control not in CONTROL_LAWS:
            raise ValueError(f"tss: control='{control}' is unknown; allowed: {list(CONTROL_LAWS)}")
        self.n = int(n)
        self.mu = positive("tss", "mu", mu)
        self.altitude = positive("tss", "altitude", altitude)  # m
        self.R0 = R_EARTH + self.altitude  # m, station radius at t = 0
        self.W = math.sqrt(self.mu / self.R0**3)  # rad/s, reference orbit rate
        self.M_S, self.M_P = positive("tss", "M_S", M_S), positive("tss", "M_P", M_P)  # kg
        self.I_S, self.I_P = vec3("I_S", I_S, True), vec3("I_P", I_P, True)  # kg m^2
        self.h_S = float(h_S)  # m
        self.L_T, self.rho_T = positive("tss", "L_T", L_T), positive("tss", "rho_T", rho_T)  # m, kg/m
        self.control, self.pt1, self.slack = control, bool(pt1), bool(slack)
        self.omega_E = positive("tss", "omega_E", omega_E)  # 1/s
        self.in_plane_deg, self.out_of_plane_deg = float(in_plane_deg), float(out_of_plane_deg)  # deg
        self.in_plane = math.radians(self.in_plane_deg)  # rad
        self.out_of_plane = math.radians(self.out_of_plane_deg)  # rad
        self.longitudinal = float(longitudinal_m)  # m
        self.payload_spin = vec3("payload_spin", payload_spin)  # rad/s
        self.t_end = positive("tss", "t_end", t_end)
        self.reference_offset = bool(reference_offset)
        self.max_strain = positive("tss", "max_strain", max_strain)
        self.EA = make_parameter(EA, DEFAULTS["EA"], name="EA", unit="N", group="structural")
        self.D = make_parameter(D, DEFAULTS["D"], name="D", unit="N s", group="structural")
        self.a_P = make_parameter(a_P, DEFAULTS["a_P"], name="a_P", unit="m", group="structural")
        gains = {"k1": k1, "k2": k2, "k3": k3, "k4": k4, "k5": k5}
        units = {**GAIN_UNITS, **(NORMALIZED_GAIN_UNITS if self.normalized_gains else {})}
        defaults = {**DEFAULTS, **(NORMALIZED_DEFAULTS if self.normalized_gains else {})}
        self._fixed_gains = {}
        for gain in GAINS:
            if gain in CONTROL_LAWS[control]:
                setattr(self, gain, make_parameter(gains[gain], defaults[gain], name=gain, unit=units[gain], group="control"))
            else:
                value = spec_value(gains[gain])
                if value != 0.0:
                    raise ValueError(
                        f"tss: gain {gain}={value} is not used by control='{control}'; set it to 0 or pick a law using it"
                    )
                self._fixed_gains[gain] = 0.0
        m, _, _, l0 = element_parameters(self.rho_T, 1.0, 1.0, self.L_T, self.n)
        self.m, self.l0 = float(m), float(l0)  # kg, m: particle mass and link rest length
        N = self.n + 2
        self.N = N
        self.kinematics = Kinematics(N=N, R0=self.R0, W=self.W, h_S=self.h_S, reference_offset=self.reference_offset)
        self._const_arrays: dict = {}
        names = []
        for comps in (("x", "y", "z"), ("vx", "vy", "vz")):
            for i in range(N):
                node = "S" if i == 0 else ("P" if i == N - 1 else f"p{i}")
                names += [f"{node}_{c}" for c in comps]
        names += [f"S_q{i}" for i in range(4)] + [f"P_q{i}" for i in range(4)]
        names += [f"S_w{c}" for c in "xyz"] + [f"P_w{c}" for c in "xyz"]
        names += ["f_stretch", "f_stretch_rate", "f_theta", "f_theta_rate"]
        self.state_names = tuple(names)
        kin = self.kinematics
        self.i_v, self.i_q, self.i_w, self.i_f = kin.i_v, kin.i_q, kin.i_w, kin.i_f

    # -- parameters -----------------------------------------------------------------------
    def constants(self) -> dict[str, float]:
        """The scalar constants, run-time inputs of the compiled kernels, each may be given per
        batch member: ``mu`` (m^3/s^2), ``altitude`` (m), ``M_S``, ``M_P`` (kg), ``h_S`` (m),
        ``L_T`` (m), ``rho_T`` (kg/m), ``omega_E`` (1/s), ``max_strain`` (-), the principal moments
        ``I_S_x .. I_P_z`` (kg m^2), the scenario's ``in_plane_deg``, ``out_of_plane_deg`` (deg),
        ``longitudinal_m`` (m) and ``payload_spin_x .. _z`` (rad/s). The particle count ``n``, the
        control law and the switches are structure: another value is another model."""
        out = {"mu": self.mu, "altitude": self.altitude, "M_S": self.M_S, "M_P": self.M_P, "h_S": self.h_S,
               "L_T": self.L_T, "rho_T": self.rho_T, "omega_E": self.omega_E, "max_strain": self.max_strain}
        for body, moments in (("S", self.I_S), ("P", self.I_P)):
            out.update({f"I_{body}_{axis}": v for axis, v in zip("xyz", moments)})
        out.update({"in_plane_deg": self.in_plane_deg, "out_of_plane_deg": self.out_of_plane_deg,
                    "longitudinal_m": self.longitudinal})
        out.update({f"payload_spin_{axis}": v for axis, v in zip("xyz", self.payload_spin)})
        return out

    def _derived(self, k: Mapping[str, float]) -> dict[str, float]:
        """The constants the equations read, from the model's constants, in Python floats as the
        constructor computes them (so a batch of scenarios equals their solo models bit for bit)."""
        R0 = R_EARTH + k["altitude"]
        m, _, _, l0 = element_parameters(k["rho_T"], 1.0, 1.0, k["L_T"], self.n)
        return {
            "R0": R0, "W": math.sqrt(k["mu"] / R0**3), "m": m, "l0": l0,
            "inv_M_S": 1.0 / k["M_S"], "inv_m": 1.0 / m, "inv_M_P": 1.0 / k["M_P"],
            # a link longer than this (centre-of-mass distance squared, m^2) blew up
            "max_link2": ((1.0 + k["max_strain"]) * l0 + k["h_S"] + 10.0) ** 2,
            # the equilibrium's orbit rate squared and the station's gravity and second-order force
            "mu_R0_3": k["mu"] / R0**3, "mu_R0_2": k["mu"] / R0**2,
            "F2S": -1.5 * k["mu"] * (k["I_S_y"] + k["I_S_z"] - 2.0 * k["I_S_x"]) / R0**4,
            "in_plane": math.radians(k["in_plane_deg"]), "out_of_plane": math.radians(k["out_of_plane_deg"]),
        }

    def prepare(self, p: Params) -> dict[str, torch.Tensor]:
        EA, D = p["EA"], p["D"]
        device = EA.device
        names = self.constant_names()
        const = per_member(self._derived, {k: scalar(p[k]) for k in names}, device)
        rho_T, L_T = scalar(p["rho_T"]), scalar(p["L_T"])
        _, c, d, _ = element_parameters(rho_T, EA, D, L_T, self.n)  # eqs. (9)-(12)
        out = {"EA": EA, "D": D, "a_P": p["a_P"], "c": c, "d": d}
        for gain in GAINS:
            out[gain] = p[gain] if gain in p else torch.zeros((), dtype=torch.float64, device=device)
        if self.normalized_gains:  # Table 2's units: k1 / c_1, k2 / d_1
            out["k1"], out["k2"] = out["k1"] * c, out["k2"] * d
        out.update({k: p[k] for k in names})
        out.update({k: torch.as_tensor(v, dtype=torch.float64, device=device) for k, v in const.items()})
        if self.winch_reference == "equilibrium":  # the first link's length in the uncontrolled equilibrium
            out["l_set"] = scalar(out["l0"]) + equilibrium(self, out)["stretch"][:, 0]
        else:
            out["l_set"] = out["l0"]
        return out

    def physical_values(self, params: Mapping[str, float]) -> dict[str, float]:
        """The gains of a design ``{name: value}`` (as optimized) in physical units, with their
        units: ``{"k1 (N/m)": ...}``; with ``normalized_gains`` ``k1 = (k1 / c_1) c_1``."""
        with torch.no_grad():
            prep = self.prepare(self.values({k: torch.tensor(float(v), dtype=torch.float64) for k, v in params.items()}))
        return {f"{g} ({GAIN_UNITS[g]})": float(prep[g]) for g in GAINS if g in CONTROL_LAWS[self.control]}

    # -- geometry (see tsopt.systems.tss.kinematics) --------------------------------------
    def absolute(self, t, x):
        """Absolute positions and velocities of the ``N`` centres of mass ``(B, N, 3)`` each (scalar ``t``)."""
        return self.kinematics.absolute(t, x)

    def links(self, t, x, p):
        """Link vectors ``(B, n+1, 3)``, lengths and length rates ``(B, n+1)`` (m, m/s)."""
        d, L, Ldot, _ = self.kinematics.at(p).links(x, p["a_P"])
        return d, L, Ldot

    # -- equations of motion --------------------------------------------------------------
    def _signals(self, cs, d0, dv0, L0, Ldot0, xp, l_set, W):
        """Sensor signals: first-link length minus ``l_set`` (its rest length, or its equilibrium
        length, see ``winch_reference``) and its rate, in-plane tether angle and rate (eq. 24).

        ``theta = atan(a / b)``: ``a`` the along-track and ``b`` the downward component of the
        first link in the reference orbital frame ``(e_r, e_t)`` that rotates at ``W`` (rad/s);
        ``cs = (cos W t, sin W t)``.
        """
        co, si = cs
        a = -d0[:, 0] * si + d0[:, 1] * co
        b = -(d0[:, 0] * co + d0[:, 1] * si)
        adot = -dv0[:, 0] * si + dv0[:, 1] * co + W * b
        bdot = -(dv0[:, 0] * co + dv0[:, 1] * si) - W * a
        theta = xp.arctan(a / b) if xp is np else torch.atan(a / b)
        theta_dot = (adot * b - a * bdot) / (a * a + b * b)
        return xp.stack([L0 - l_set, Ldot0, theta, theta_dot], axis=-1)

    def _consts(self, xp, x, p):
        """Inverse masses ``(N, 1)`` and ``(2, 1)`` and body inertias ``(2, 3)`` (with a leading
        batch dimension where a constant varies per member), as numpy or torch arrays on ``x``'s
        device, or object arrays of the traced kernel inputs."""
        keys = ("inv_M_S", "inv_m", "inv_M_P", "I_S_x", "I_S_y", "I_S_z", "I_P_x", "I_P_y", "I_P_z")
        v = [scalar(p[k]) for k in keys]
        if all(isinstance(a, float) for a in v):  # one value each: arrays of numbers, made once
            key = (xp is np, None if xp is np else x.device, tuple(v))
            if key not in self._const_arrays:
                arrays = {"inv_m": np.array([v[0]] + [v[1]] * self.n + [v[2]])[:, None], "I": np.array([v[3:6], v[6:9]]),
                          "inv_M": np.array([[v[0]], [v[2]]])}
                if xp is not np:
                    arrays = {k: torch.tensor(a, dtype=torch.float64, device=x.device) for k, a in arrays.items()}
                self._const_arrays = {key: arrays}  # the latest only: a sweep must not grow it
            return self._const_arrays[key]
        if not any(isinstance(a, (torch.Tensor, np.ndarray)) for a in v):  # traced: scalar nodes
            return {"inv_m": np.array([v[0]] + [v[1]] * self.n + [v[2]], dtype=object)[:, None],
                    "I": np.array([v[3:6], v[6:9]], dtype=object), "inv_M": np.array([[v[0]], [v[2]]], dtype=object)}
        # some per member (B,): stacked along the last axes, (B, ., .)
        B = max(int(np.prod(getattr(a, "shape", ()))) for a in v)
        if xp is np:
            col = [np.broadcast_to(np.asarray(a, dtype=np.float64), (B,)) for a in v]
            stack = np.stack
        else:
            col = [torch.as_tensor(a, dtype=torch.float64, device=x.device).expand(B) for a in v]
            stack = torch.stack
        return {"inv_m": stack([col[0]] + [col[1]] * self.n + [col[2]], -1)[..., None],
                "I": stack([stack(col[3:6], -1), stack(col[6:9], -1)], -2), "inv_M": stack([col[0], col[2]], -1)[..., None]}

    def rhs(self, t, x, p):
        xp = namespace(x)
        kin = self.kinematics.at(p)
        consts = self._consts(xp, x, p)
        mu, W = scalar(p["mu"]), scalar(p["W"])
        B, N = x.shape[0], self.N
        r, v = kin.split(x)
        q, R, omega_body = kin.bodies(x)
        off = kin.attachment_offsets(p["a_P"], xp)  # (2,) or (B, 2)
        nodes, nodes_vel = kin.nodes(r, v, R, omega_body, off)
        d, L, Ldot = link_geometry(nodes, nodes_vel)
        T = link_tension(L, Ldot, p["c"], p["d"], scalar(p["l0"]), self.slack)  # eqs. (20)-(21)
        cs = kin.reference_phase(t, xp)
        filt = x[:, self.i_f : self.i_f + 4]
        if self.control == "none":  # nothing reads the sensors: the filter states stay constant
            dfilt = 0.0 * filt
        else:
            signals = self._signals(cs, d[:, 0], nodes_vel[:, 1] - nodes_vel[:, 0], L[:, 0], Ldot[:, 0], xp, p["l_set"], W)
            dfilt = pt1_rate(filt, signals, scalar(p["omega_E"]))
            s = filt if self.pt1 else signals
            F_act = winch_force(p["k1"], p["k2"], p["k3"], p["k4"], p["k5"], s[:, 0], s[:, 1], s[:, 2], s[:, 3])
            # The winch pulls particle 1 towards the station with F_act (x_S - x_1) / l_S (eq. 23ff)
            # and the station towards particle 1: the same as adding F_act to the first link's tension.
            T = xp.concatenate([T[:, :1] + F_act[:, None], T[:, 1:]], axis=1)
        F = chain_forces(d, L, T)  # eq. (18) without gravity
        if self.reference_offset:
            Xref, _ = kin.reference_orbit(t, xp, cs)
            R_abs = r + Xref
        else:
            R_abs = r
        g = point_gravity(R_abs, mu)  # eq. (19)
        ends = slice(None, None, N - 1)
        Fatt = F[:, ends]  # (B, 2, 3) attachment forces on S and P
        tau, F2 = gravity_gradient_body(rotate_transposed(R, R_abs[:, ends]), consts["I"], mu, potential=False)
        acc = g + F * consts["inv_m"]
        F2w = rotate(R, F2) * consts["inv_M"]
        acc = xp.concatenate([acc[:, :1] + F2w[:, :1], acc[:, 1:-1], acc[:, -1:] + F2w[:, 1:]], axis=1)
        if self.reference_offset:  # minus the reference orbit's acceleration -W^2 X_ref
            acc = acc + (W * W) * Xref
        # torque of the attachment force about the centre of mass, body frame:
        # b x (R^T F) with b = (a, 0, 0) is (0, -a F_z, a F_y)
        Fb = rotate_transposed(R, Fatt)
        tau = tau + xp.stack([0.0 * Fb[..., 0], -off * Fb[..., 2], off * Fb[..., 1]], axis=-1)
        parts = [
            v.reshape(B, 3 * N), acc.reshape(B, 3 * N), quat_rate(q, omega_body).reshape(B, 8),
            euler_rate(consts["I"], omega_body, tau).reshape(B, 6), dfilt,
        ]
        return xp.concatenate(parts, axis=-1)

    def valid(self, x, p):
        xp = namespace(x)
        B, N = x.shape[0], self.N
        r = x[:, : 3 * N].reshape(B, N, 3)
        dd = r[:, 1:] - r[:, :-1]
        L2 = (dd * dd).sum(-1)
        # centre-of-mass distances; the end links also span the attachment offsets
        lim = scalar(p["max_link2"])
        if not isinstance(lim, float) and getattr(lim, "ndim", 0) == 1:  # one limit per member
            lim = lim[:, None]
        ok = (L2 < lim).all(-1) if xp is torch else np.all(L2 < lim, axis=-1)
        return ok

    # -- scenario (see tsopt.systems.tss.scenario) ----------------------------------------
    def equilibrium(self, p: Params) -> dict[str, torch.Tensor]:
        """Quasi-static equilibrium, eq. (22): :func:`tsopt.systems.tss.scenario.equilibrium`."""
        return equilibrium(self, p)

    def initial_state(self, p: Params) -> torch.Tensor:
        """The scenario's start: the equilibrium moved by this model's offsets, filter at rest."""
        longitudinal = scalar(p["longitudinal_m"])
        if self.offset_energy_fixed:  # the same offset energy EA dl^2 / (2 L_T) for every EA
            longitudinal = longitudinal * torch.sqrt(self.EA.nominal / p["EA"])
        spin = [scalar(p[f"payload_spin_{axis}"]) for axis in "xyz"]
        x0 = start_state(self, p, scalar(p["in_plane"]), scalar(p["out_of_plane"]), longitudinal, spin,
                         scaled=self.offset_energy_fixed)
        return self._filter_start(x0, p)

    def equilibrium_state(self, p: Params) -> torch.Tensor:
        """The equilibrium itself as a state (no scenario offsets), filter at rest: the fixed
        point of :mod:`tsopt.systems.tss.linear`."""
        return self._filter_start(start_state(self, p), p)

    def _filter_start(self, x0, p):
        """Set the filter states to the sensor signals of the initial state (filter at rest)."""
        B = x0.shape[0]
        a_P = expand_batch(p["a_P"], B).to(x0.dtype)
        kin = self.kinematics.at(p)
        d, L, Ldot, nodes_vel = kin.links(x0, a_P)
        cs = kin.reference_phase(torch.tensor(0.0, dtype=torch.float64), torch)
        sig = self._signals(cs, d[:, 0], nodes_vel[:, 1] - nodes_vel[:, 0], L[:, 0], Ldot[:, 0], torch, p["l_set"],
                            scalar(p["W"]))
        return torch.cat([x0[:, : self.i_f], sig.to(x0.dtype)], dim=-1)

    # -- diagnostics ----------------------------------------------------------------------
    def invariants(self, t, x, p):
        """Total energy (J) ``(B,)`` and angular momentum about the Earth's centre ``(B, 3)`` (kg m^2/s).

        Energy: kinetic (translation and spin) + point and second-order gravity + springs;
        both are conserved with ``D = 0`` and no actuator (the winch does work otherwise).
        Totals are ~1e13 J and ~1e16 kg m^2/s; float64 resolves them to ~1e-3 J and ~1 kg m^2/s.
        """
        xp = namespace(x)
        consts = self._consts(xp, x, p)
        kin = self.kinematics.at(p)
        mu = scalar(p["mu"])
        q, R, omega_body = kin.bodies(x)
        R_abs, V_abs = kin.absolute(t, x)
        mass = 1.0 / consts["inv_m"][..., 0]
        kinetic = 0.5 * (mass * (V_abs * V_abs).sum(-1)).sum(-1)
        kinetic = kinetic + 0.5 * (consts["I"] * omega_body * omega_body).sum(-1).sum(-1)
        pot = (mass * point_potential(R_abs, mu)).sum(-1)
        ends = slice(None, None, self.N - 1)
        _, _, V2 = gravity_gradient_body(rotate_transposed(R, R_abs[:, ends]), consts["I"], mu)
        _, L, _ = self.links(t, x, p)
        E = kinetic + pot + V2.sum(-1) + elastic_energy(L, p["c"], scalar(p["l0"]), self.slack)
        H = (mass[:, None] * cross(R_abs, V_abs)).sum(1) + rotate(R, consts["I"] * omega_body).sum(1)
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
        _, R, _ = self.kinematics.bodies(xs)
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
