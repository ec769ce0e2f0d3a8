"""Criteria of the tethered satellite system: the energy criterion of eqs. (30)-(31)."""

from __future__ import annotations

from tsopt.criteria import AbstractCriterion
from tsopt.dynamics.base import AbstractSystem, namespace, scalar
from tsopt.systems.tss.kinematics import Kinematics
from tsopt.systems.tss.model import TetheredSatelliteSystem


class _TSSCriterion(AbstractCriterion):
    """A criterion of the tether: :meth:`bind` copies the state's layout from the model (its
    :class:`~tsopt.systems.tss.kinematics.Kinematics`); the constants it reads (``M_P``, ``L_T``,
    the reference orbit) come with the prepared parameters ``p``, so one criterion object serves
    any model it is bound to (``simulate`` binds it before each solve) and every value of them."""

    def __init__(self) -> None:
        super().__init__()
        self._kinematics: Kinematics | None = None

    def bind(self, system: AbstractSystem) -> None:
        if not isinstance(system, TetheredSatelliteSystem):
            raise TypeError(f"{type(self).__name__} needs a TetheredSatelliteSystem, got {type(system).__name__}")
        self._kinematics = system.kinematics

    def _bound(self, p) -> Kinematics:
        if self._kinematics is None:
            raise RuntimeError(f"{type(self).__name__}: call bind(system) with a TetheredSatelliteSystem first (simulate does)")
        return self._kinematics.at(p)


class TSSEnergyCriterion(_TSSCriterion):
    """Energy criterion of eqs. (30)-(31): ``psi = int M_P (v_P - v_ref)^2 / 2 + c dl_P^2 / 2 dt``.

    ``v_P`` is the payload's inertial speed, ``v_ref = W R_P`` (``W`` the reference orbit rate,
    ``R_P`` the payload's distance from the Earth's centre), ``dl_P`` the overall stretch of
    the tether (sum of link lengths minus ``L_T``) and ``c = EA / L_T`` the stiffness of the
    whole tether (our reading of the paper's ``c``: then ``c dl^2 / 2`` is the energy stored in a
    uniformly stretched tether).

    The criterion holds no model: :meth:`bind` copies the state's layout, and ``EA``, ``M_P``,
    ``L_T`` and the reference orbit come with the prepared parameters ``p``, so one criterion
    object serves any model it is bound to (``simulate`` binds it before each solve).

    Args:
        weight_kinetic, weight_elastic: factors of the two terms.
    """

    n_integrands = 1

    def __init__(self, weight_kinetic: float = 1.0, weight_elastic: float = 1.0) -> None:
        super().__init__()
        self.weight_kinetic, self.weight_elastic = float(weight_kinetic), float(weight_elastic)

    def integrand(self, t, x, xdot, p):
        kin = self._bound(p)
        xp = namespace(x)
        L_T, M_P = scalar(p["L_T"]), scalar(p["M_P"])
        R_abs, V_abs = kin.absolute(t, x)
        RP, VP = R_abs[:, -1], V_abs[:, -1]
        speed = xp.sqrt((VP * VP).sum(-1))
        v_ref = kin.W * xp.sqrt((RP * RP).sum(-1))
        _, L, _, _ = kin.links(x, p["a_P"])
        dl = L.sum(-1) - L_T
        c_tot = p["EA"] / L_T
        f = self.weight_kinetic * 0.5 * M_P * (speed - v_ref) ** 2 + self.weight_elastic * 0.5 * c_tot * dl * dl
        return f[:, None]


class TSSAttitudeCriterion(_TSSCriterion):
    """Payload attitude and lateral motion: ``psi = int (1 - cos a) + w (u_P^2 + w_P^2) / L_T^2 dt`` (s).

    ``a`` is the payload's tilt from the tether line: the angle between its attachment axis (body
    x, towards the station at rest) and the direction of the last link (from the payload's
    attachment point to the lowest particle); ``1 - cos a ~ a^2 / 2`` for small tilts, 2 upside
    down, and analytic everywhere (complex step, compiled backend). ``u_P``, ``w_P`` are the
    payload's in-plane (along-track) and out-of-plane displacements from the station in the
    reference orbital frame, normalized by the tether length. Beyond the paper: the criterion for
    the question of its section 3.3.2, whether winch control can stop the payload tumbling.

    Args:
        weight_lateral: ``w``, the weight of the lateral displacement term.
    """

    n_integrands = 1

    def __init__(self, weight_lateral: float = 1.0) -> None:
        super().__init__()
        self.weight_lateral = float(weight_lateral)

    def integrand(self, t, x, xdot, p):
        kin = self._bound(p)
        xp = namespace(x)
        L_T = scalar(p["L_T"])
        cos_a = kin.payload_tether_cos(x, p["a_P"])
        r, _ = kin.split(x)
        rel = r[:, -1] - r[:, 0]  # payload minus station (a translation of the reference orbit cancels)
        co, si = kin.reference_phase(t, xp)
        u = -rel[:, 0] * si + rel[:, 1] * co
        w = rel[:, 2]
        lateral = (u * u + w * w) / (L_T * L_T)
        return (1.0 - cos_a + self.weight_lateral * lateral)[:, None]

    def describe(self) -> str:
        return f"int (1 - cos tilt from the tether) + {self.weight_lateral:g} (u_P^2 + w_P^2) / L_T^2 dt"
