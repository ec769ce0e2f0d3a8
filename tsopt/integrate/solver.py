"""Integrator settings: backend, method, tolerances."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

BACKENDS = ("scipy", "torchdiffeq")
SCIPY_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
TORCHDIFFEQ_METHODS = (
    "dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun",
    "euler", "midpoint", "heun3", "rk4", "explicit_adams", "implicit_adams",
)


@dataclass(frozen=True)
class Solver:
    """Integrator settings.

    Args:
        backend: ``"scipy"`` or ``"torchdiffeq"``.
        method: a method of that backend (``SCIPY_METHODS`` / ``TORCHDIFFEQ_METHODS``).
        rtol, atol: relative and absolute tolerances (> 0).
        adjoint_grid: output points of the forward pass for ``sensitivity="adjoint"`` (>= 2).
        options: extra torchdiffeq options (e.g. ``{"step_size": 0.01}`` for fixed-step methods).
    """

    backend: str = "scipy"
    method: str = "DOP853"
    rtol: float = 3e-8
    atol: float = 3e-10
    adjoint_grid: int = 201
    options: Mapping = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"solver.backend='{self.backend}' is unknown; allowed: {list(BACKENDS)}")
        allowed = SCIPY_METHODS if self.backend == "scipy" else TORCHDIFFEQ_METHODS
        if self.method not in allowed:
            raise ValueError(
                f"solver.method='{self.method}' is not a {self.backend} method; allowed: {list(allowed)}"
            )
        for key in ("rtol", "atol"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"solver.{key}={v} must be a finite number > 0")
        if int(self.adjoint_grid) < 2:
            raise ValueError(f"solver.adjoint_grid={self.adjoint_grid} must be >= 2")
