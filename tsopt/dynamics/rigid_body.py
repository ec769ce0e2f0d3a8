"""Rigid bodies in free space: quaternion attitude and the Newton-Euler equations.

Attitude is a quaternion ``q = (q0, q1, q2, q3)`` (scalar first) that rotates body components
into inertial ones. Quaternions have no gimbal lock, so a tumbling or overturning body
integrates like any other motion. The rotation matrix is built from the *unnormalized*
quaternion divided by ``q . q``: it is an exact rotation whatever norm drift the integrator
leaves, so the drift never feeds back into the physics (and no renormalization, which is
not smooth in time, is needed). All functions are array-generic and complex-analytic
(see :mod:`tsopt.dynamics.base`); the body angular velocity ``w`` is in body components
(rad/s); inertia tensors are principal (diagonal in the body frame).
"""

from __future__ import annotations

import math

import numpy as np

from tsopt.dynamics.base import namespace
from tsopt.dynamics.gravity import moments


def cross(a, b):
    """``a x b`` for ``(..., 3)`` arrays (written out: analytic, numpy/torch alike)."""
    xp = namespace(b) if isinstance(a, np.ndarray) else namespace(a)
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], axis=-1)


def quat_to_matrix(q):
    """Rotation matrix ``(..., 3, 3)`` (body -> inertial) of quaternions ``(..., 4)``.

    Exact rotation for any non-zero ``q`` (divided by ``q . q``).
    """
    xp = namespace(q)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / (q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    r00 = 1.0 - s * (q2 * q2 + q3 * q3)
    r11 = 1.0 - s * (q1 * q1 + q3 * q3)
    r22 = 1.0 - s * (q1 * q1 + q2 * q2)
    r01 = s * (q1 * q2 - q0 * q3)
    r10 = s * (q1 * q2 + q0 * q3)
    r02 = s * (q1 * q3 + q0 * q2)
    r20 = s * (q1 * q3 - q0 * q2)
    r12 = s * (q2 * q3 - q0 * q1)
    r21 = s * (q2 * q3 + q0 * q1)
    R = xp.stack([r00, r01, r02, r10, r11, r12, r20, r21, r22], axis=-1)
    return R.reshape(tuple(q.shape[:-1]) + (3, 3))


def rotate(R, v):
    """``R v`` for ``R (..., 3, 3)`` and ``v (..., 3)`` or ``(3,)``."""
    return (R * v[..., None, :]).sum(-1)


def rotate_transposed(R, v):
    """``R^T v`` for ``R (..., 3, 3)`` and ``v (..., 3)``."""
    return (R * v[..., :, None]).sum(-2)


def quat_mul(a, b):
    """Hamilton product ``a (x) b`` of quaternions ``(..., 4)``."""
    xp = namespace(b) if isinstance(a, np.ndarray) else namespace(a)
    a0, a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    b0, b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack(
        [
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
        ],
        axis=-1,
    )


def quat_rate(q, w):
    """``q' = q (x) (0, w) / 2`` for body angular velocities ``w (..., 3)`` (rad/s)."""
    xp = namespace(q)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    w1, w2, w3 = w[..., 0], w[..., 1], w[..., 2]
    return 0.5 * xp.stack(
        [
            -q1 * w1 - q2 * w2 - q3 * w3,
            q0 * w1 + q2 * w3 - q3 * w2,
            q0 * w2 - q1 * w3 + q3 * w1,
            q0 * w3 + q1 * w2 - q2 * w1,
        ],
        axis=-1,
    )


def euler_rate(inertia, w, torque):
    """Euler's equations with the gyroscopic term, ``J w' = tau - w x J w`` (principal axes).

    Args:
        inertia: principal moments ``(3,)`` (kg m^2), or ``(..., 3)`` broadcasting against ``w``.
        w: body angular velocity ``(..., 3)`` (rad/s).
        torque: body-frame torque ``(..., 3)`` (N m).

    Returns:
        ``w'`` ``(..., 3)`` (rad/s^2).
    """
    xp = namespace(w)
    I1, I2, I3 = moments(inertia)
    w1, w2, w3 = w[..., 0], w[..., 1], w[..., 2]
    return xp.stack(
        [
            (torque[..., 0] - (I3 - I2) * w2 * w3) / I1,
            (torque[..., 1] - (I1 - I3) * w3 * w1) / I2,
            (torque[..., 2] - (I2 - I1) * w1 * w2) / I3,
        ],
        axis=-1,
    )


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    """Unit quaternion ``(4,)`` of a rotation by ``angle`` (rad) about ``axis`` (3,)."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.sqrt(axis @ axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def cardan_xyz(R: np.ndarray) -> np.ndarray:
    """Cardan angles ``(alpha, beta, gamma)`` (rad) with ``R = Rx(alpha) Ry(beta) Rz(gamma)``.

    Post-processing only (numpy, real): reports the paper's body angles. Singular at
    ``beta = +-90 deg``, which is why they are never used as states.
    """
    beta = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    gamma = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    alpha = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    return np.stack([alpha, beta, gamma], axis=-1)
