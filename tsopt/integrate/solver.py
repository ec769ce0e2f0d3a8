"""Integrator settings: backend, method, tolerances."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

BACKENDS = ("auto", "numba", "scipy", "torchdiffeq")
#: methods of the compiled backend: scipy's DOP853, ported (tsopt.integrate.backends.numba.kernels), and
#: scipy's implicit Radau and BDF on the compiled right-hand side and Jacobian (tsopt.integrate.backends.numba.implicit)
NUMBA_METHODS = ("DOP853", "Radau", "BDF")
SCIPY_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
TORCHDIFFEQ_METHODS = (
    "dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun",
    "euler", "midpoint", "heun3", "rk4", "explicit_adams", "implicit_adams",
)
#: torchdiffeq methods with a compiled step (``compile=True``; tsopt.integrate.backends.torch_ode)
COMPILED_METHODS = ("dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun")
#: how the compiled DOP853 evaluates forward-sensitivity tangents (``Solver.tangents``)
TANGENTS = ("symbolic", "complex")
#: ``Solver.rtol`` must be below this: at 0.1 an adaptive method's steps keep no correct digit and
#: psi "converges" to whatever the first steps give (``solver.rtol=1e300`` did)
MAX_RTOL = 0.1


@dataclass(frozen=True)
class Solver:
    """Integrator settings.

    Args:
        backend: ``"auto"`` (default: ``"numba"`` where the model's right-hand side traces
            into scalar code, else ``"scipy"``), ``"numba"`` (scipy's DOP853 compiled, each
            batch member with its own steps, :mod:`tsopt.integrate.backends.numba.kernels`; or scipy's
            implicit ``Radau`` / ``BDF`` on the compiled right-hand side and its exact sparse
            Jacobian, members solved alone, :mod:`tsopt.integrate.backends.numba.implicit`), ``"scipy"``
            (``solve_ivp`` with the numpy right-hand side) or ``"torchdiffeq"`` (torch:
            backprop, adjoint, GPU).
        method: a method of that backend (``NUMBA_METHODS`` / ``SCIPY_METHODS`` /
            ``TORCHDIFFEQ_METHODS``; ``"auto"`` takes DOP853, or a scipy method).
        rtol, atol: relative and absolute tolerances (> 0; ``rtol`` < :data:`MAX_RTOL`).
        adjoint_grid: output points of the forward pass for ``sensitivity="adjoint"`` (>= 2).
        max_steps: step budget of one solve (per batch member with numba): a solve that
            needs more fails with that reason instead of running on (the shipped experiments
            take at most ~2 x 10^4: the n = 50 tether over three orbits). On the compiled
            backend the budget costs seconds; on scipy it can cost minutes (12-16 evaluations
            per step in Python): set ``max_wall_s`` for a hard limit.
        max_wall_s: optional wall-time budget of one solve (s; ``None``: none), checked every
            1024 steps (numba), 256 evaluations (scipy) or step (torchdiffeq). The adjoint's
            backward pass, a second integration, gets a budget of its own length where
            :func:`tsopt.optim.gradients.value_and_grad` (the optimizers) runs it.
        options: extra torchdiffeq options (e.g. ``{"step_size": 0.01}`` for fixed-step methods).
        compile: torchdiffeq backend, adaptive Runge-Kutta methods (``COMPILED_METHODS``):
            take each step as one ``torch.compile``'d function
            (:mod:`tsopt.integrate.backends.torch_ode`), the same method and step-size control as
            torchdiffeq at ~20x less time per solve, for values and ``sensitivity="backprop"``
            (the adjoint stays on torchdiffeq). Compiling costs ~5-40 s per model, batch shape
            and grad mode, so it pays over the many solves of an optimization. ``options``
            are torchdiffeq's and are refused with it.
        control_tangents: forward sensitivities on the compiled DOP853: hold the tangents to
            the tolerance too (default True: CVODES' ``errconS = True``, what the scipy backend
            does). False: the error norm controls the values only and the tangents ride on the
            values' steps, so value and gradient take fewer evaluations (31 % fewer on the
            20-bead tether over 800 s), psi equals the values solve's, and the directions of a
            single design are spread over idle threads (bit for bit the same); the gradients
            are then up to ~3x less accurate at the same rtol (pendulum, rtol 1e-10: 8.6e-7
            against 3.3e-7 relative; experiments/benchmarks/README.md, section 5).
        tangents: how the compiled DOP853 evaluates forward-sensitivity tangents: ``"symbolic"``
            (default: the traced model's generated forward-mode code, ``jvp``, or its one-pass
            form ``dual`` for members of one direction) or ``"complex"`` (the complex step of the
            values' code, one complex evaluation per direction: the reference ``"symbolic"`` is
            tested against). A model with an op that has no derivative rule runs the complex
            step either way (recorded in the trajectory's path).
        split_directions: with ``control_tangents=False``, solve the tangent directions of a
            batch smaller than the thread count in groups, one thread each (bit for bit the
            same values and tangents); False: one solve per member on one thread.
        key: how refusals name these settings (``"solver"``, the config group; the run's tight
            re-evaluation is ``"tight"``); not a setting (solvers that differ only in it are equal).
    """

    backend: str = "auto"
    method: str = "DOP853"
    rtol: float = 1e-10
    atol: float = 1e-12
    adjoint_grid: int = 201
    max_steps: int = 200_000
    max_wall_s: float | None = None
    options: Mapping = field(default_factory=dict)
    compile: bool = False
    control_tangents: bool = True
    tangents: str = "symbolic"
    split_directions: bool = True
    threads: int | None = None
    key: str = field(default="solver", compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"{self.key}.backend='{self.backend}' is unknown; allowed: {list(BACKENDS)}")
        allowed = {"auto": SCIPY_METHODS, "numba": NUMBA_METHODS, "scipy": SCIPY_METHODS}.get(
            self.backend, TORCHDIFFEQ_METHODS
        )
        if self.method not in allowed:
            raise ValueError(
                f"{self.key}.method='{self.method}' is not a {self.backend} method; allowed: {list(allowed)}"
            )
        for key in ("rtol", "atol"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{self.key}.{key}={v} must be a finite number > 0")
        if self.rtol >= MAX_RTOL:
            raise ValueError(f"{self.key}.rtol={self.rtol} must be < {MAX_RTOL}: a relative error of {self.rtol:g} per "
                             f"step leaves no correct digit (typical: 1e-6 to 1e-12)")
        if not (isinstance(self.max_steps, int) and not isinstance(self.max_steps, bool) and self.max_steps >= 1):
            raise ValueError(f"{self.key}.max_steps={self.max_steps!r} must be an integer >= 1")
        if self.max_wall_s is not None and not (
            isinstance(self.max_wall_s, (int, float)) and not isinstance(self.max_wall_s, bool)
            and math.isfinite(self.max_wall_s) and self.max_wall_s > 0
        ):
            raise ValueError(f"{self.key}.max_wall_s={self.max_wall_s!r} must be a number of seconds > 0, or null")
        if not isinstance(self.control_tangents, bool):
            raise ValueError(f"{self.key}.control_tangents={self.control_tangents!r} must be true or false")
        if self.tangents not in TANGENTS:
            raise ValueError(f"{self.key}.tangents={self.tangents!r} is unknown; allowed: {list(TANGENTS)}")
        if not isinstance(self.split_directions, bool):
            raise ValueError(f"{self.key}.split_directions={self.split_directions!r} must be true or false")
        if self.threads is not None and not (isinstance(self.threads, int) and not isinstance(self.threads, bool)
                                             and self.threads >= 1):
            raise ValueError(f"{self.key}.threads={self.threads!r} must be an integer >= 1, or null (numba's thread count)")
        if not isinstance(self.compile, bool):
            raise ValueError(f"{self.key}.compile={self.compile!r} must be true or false")
        if self.compile and (self.backend != "torchdiffeq" or self.method not in COMPILED_METHODS or self.options):
            raise ValueError(
                f"{self.key}.compile=true needs {self.key}.backend='torchdiffeq' with an adaptive Runge-Kutta method "
                f"{list(COMPILED_METHODS)} and no torchdiffeq options; got backend='{self.backend}', "
                f"method='{self.method}', options={dict(self.options)}"
            )
        if int(self.adjoint_grid) < 2:
            raise ValueError(f"{self.key}.adjoint_grid={self.adjoint_grid} must be >= 2")
