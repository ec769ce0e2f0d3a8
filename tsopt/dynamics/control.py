"""Control laws for actuators (written once, batched)."""

from __future__ import annotations

import torch


def sliding_mode_acceleration(
    gain: torch.Tensor, angle: torch.Tensor, angle_rate: torch.Tensor
) -> torch.Tensor:
    """Suspension acceleration of eq. (34): ``u'' = -k theta theta'``.

    Args:
        gain: ``k`` in m/(s rad^2) (m/s^2 from rad times rad/s), ``()`` or ``(B,)``.
        angle: ``theta`` (rad), ``(B,)``.
        angle_rate: ``theta'`` (rad/s), ``(B,)``.

    Returns:
        ``u''`` in m/s^2, ``(B,)``.
    """
    return -gain * angle * angle_rate


def pt1_rate(filtered, signal, omega):
    """PT1 (first-order low-pass) filter, ``y' = omega_E (u - y)``.

    Args:
        filtered: filter states ``y`` ``(B, k)``. signal: sensor signals ``u`` ``(B, k)``.
        omega: cutoff ``omega_E`` (1/s).

    Returns:
        ``y'`` ``(B, k)``.
    """
    return omega * (signal - filtered)


def winch_force(k1, k2, k3, k4, k5, stretch, stretch_rate, angle, angle_rate):
    """Winch actuator force (N) of the control laws (23)-(25) and their sum.

    ``F = k1 l + k2 l' + k3 theta + k4 theta' + k5 theta'^2``: eq. (23) is ``(k1, k2)``,
    eq. (24) is ``(k3, k4)``, eq. (25) is ``k5``; an inactive law has zero gains. ``l`` is the
    stretch of the link from the station to the first particle (its length minus the rest
    length), so ``(k1, k2)`` act like an extra spring-damper in parallel to that link; that is
    why the paper normalizes them by that element's ``c`` and ``d`` (Table 2).

    Args:
        k1 (N/m), k2 (N s/m), k3 (N/rad), k4 (N s/rad), k5 (N s^2/rad^2): ``()`` or ``(B,)``.
        stretch (m), stretch_rate (m/s), angle (rad), angle_rate (rad/s): ``(B,)``
            (sensor signals, after the PT1 filter where one is used).

    Returns:
        ``F_act`` ``(B,)``, positive pulling the tether towards the station.
    """
    return k1 * stretch + k2 * stretch_rate + k3 * angle + k4 * angle_rate + k5 * angle_rate * angle_rate
