"""Control laws for actuators (written once, batched)."""

from __future__ import annotations

import torch


def sliding_mode_acceleration(
    gain: torch.Tensor, angle: torch.Tensor, angle_rate: torch.Tensor
) -> torch.Tensor:
    """Suspension acceleration of eq. (34): ``u'' = -k theta theta'``.

    Args:
        gain: ``k`` in m/(s^2 rad^2), ``()`` or ``(B,)``.
        angle: ``theta`` (rad), ``(B,)``.
        angle_rate: ``theta'`` (rad/s), ``(B,)``.

    Returns:
        ``u''`` in m/s^2, ``(B,)``.
    """
    return -gain * angle * angle_rate
