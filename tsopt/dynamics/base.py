"""The system contract and the multibody standard form, eqs. (1)-(2) of the paper.

Right-hand sides are written once against the array namespace of their input
(:func:`namespace`: ``numpy`` or ``torch``), with the functions both share (``sin``, ``cos``,
``sqrt``, ``exp``, ``stack``/``concatenate`` with ``axis=``, ``where``, indexing). Torch runs them
for the torchdiffeq backend, autograd and the GPU; numpy runs them in the CPU hot loop of the
scipy backend, where eager torch's ~3 us dispatch per op on tiny tensors, not arithmetic,
would dominate a simulation.

Every tensor carries a leading batch dimension ``B``: states are ``(B, n)`` and design
parameters are ``(B,)`` or 0-d (shared by the whole batch). A batch is a set of designs solved
together, e.g. one CMA-ES population. Right-hand sides must be written with complex-analytic
operations only (``+ - * /``, ``sin``, ``cos``, ``sqrt``, ``exp``; no ``abs``, ``max``,
``clamp``): the forward sensitivities evaluate them at complex arguments (complex step), and a
non-analytic operation would silently give wrong gradients there. Branches use
``torch.where`` on the real part.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from types import ModuleType

import numpy as np
import torch
from torch import nn

from tsopt.params import parameter_values

Params = Mapping[str, torch.Tensor]


def namespace(x) -> ModuleType:
    """``numpy`` for numpy arrays, ``torch`` for tensors: the namespace a right-hand side uses."""
    return np if isinstance(x, np.ndarray) else torch


def stack_last(xp: ModuleType, arrays):
    """``xp.stack(arrays, axis=-1)``; for numpy built as ``np.array(arrays)`` and a transpose.

    ``np.stack`` spends ~5 us in Python-level checks on the tiny arrays of the hot loop, four
    times what the copy costs; right-hand sides call this once per evaluation.
    """
    if xp is np:
        out = np.array(arrays)
        return out.T if out.ndim == 2 else np.moveaxis(out, 0, -1)
    return torch.stack(arrays, dim=-1)


class AbstractSystem(nn.Module, abc.ABC):
    """A dynamical system with its scenario, as a first-order ODE ``x' = f(t, x, p)``.

    Subclasses hold their design variables as :class:`tsopt.params.BoundedParameter` s and
    declare ``state_names`` (one per state component) and ``t_end`` (s).
    """

    state_names: tuple[str, ...] = ()
    t_end: float = 0.0

    @property
    def n_state(self) -> int:
        return len(self.state_names)

    def state_index(self, name: str) -> int:
        """Index of a named state component; raises ``KeyError`` listing the known names."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise KeyError(
                f"{type(self).__name__} has no state '{name}'; states: {list(self.state_names)}"
            ) from None

    def values(self, overrides: Params | None = None) -> dict[str, torch.Tensor]:
        """Physical values of all design parameters, ``overrides`` taking precedence."""
        return parameter_values(self, overrides)

    def prepare(self, p: Params) -> dict[str, torch.Tensor]:
        """Quantities derived from the design once per solve (e.g. spring rest length).

        The result is what :meth:`rhs` and :meth:`initial_state` receive. The default passes
        the design parameters through.
        """
        return dict(p)

    @abc.abstractmethod
    def initial_state(self, p: Params) -> torch.Tensor:
        """Initial state ``(B, n)`` for the prepared parameters ``p`` (may depend on them)."""

    @abc.abstractmethod
    def rhs(self, t: torch.Tensor | float, x: torch.Tensor, p: Params) -> torch.Tensor:
        """``dx/dt`` of shape ``(B, n)`` at time ``t`` (s) for states ``x`` ``(B, n)``."""

    def valid(self, x: torch.Tensor, p: Params) -> torch.Tensor | None:
        """``(B,)`` mask of states inside the model's domain, or ``None`` when all are.

        A batch member that leaves the domain is frozen (its derivative set to zero) so that
        it cannot shrink the step size of the others, and is reported as failed.
        """
        return None

    invalid_reason: str = "state left the model's domain"

    def forward(self, t: torch.Tensor | float, x: torch.Tensor) -> torch.Tensor:
        """``rhs`` at the module's own parameter values (for use as a plain ODE function)."""
        p = self.prepare(self.values())
        return self.rhs(t, x, p)


class AbstractStandardFormSystem(AbstractSystem):
    """A multibody system in the standard form of eqs. (1)-(2).

    ``y' = v(t, y, z)``, ``M(t, y) z' + k(t, y, z) = q(t, y, z)``. The state is ``x = [y, z]``
    (plus any extra controller or filter states that subclasses append via
    :meth:`extra_rhs`). Subclasses give the mass matrix either full ``(B, g, g)`` or, when
    ``diagonal_mass`` is true, as its diagonal ``(B, g)`` so that the solve is a division.
    """

    n_coordinates: int = 0
    diagonal_mass: bool = False

    def kinematics(self, t, y: torch.Tensor, z: torch.Tensor, p: Params) -> torch.Tensor:
        """``v(t, y, z)``, eq. (1); holonomic systems with ``z = y'`` keep the default."""
        return z

    @abc.abstractmethod
    def mass_matrix(self, t, y: torch.Tensor, p: Params) -> torch.Tensor:
        """``M(t, y)``: ``(B, g, g)``, or its diagonal ``(B, g)`` if ``diagonal_mass``."""

    @abc.abstractmethod
    def forces(self, t, y: torch.Tensor, z: torch.Tensor, p: Params) -> tuple[torch.Tensor, torch.Tensor]:
        """``(k, q)``: gyroscopic/centrifugal/Coriolis and applied generalized forces ``(B, g)``."""

    def rhs(self, t, x: torch.Tensor, p: Params) -> torch.Tensor:
        xp = namespace(x)
        f = self.n_coordinates
        y, z = x[..., :f], x[..., f : 2 * f]
        m = self.mass_matrix(t, y, p)
        k, q = self.forces(t, y, z, p)
        if self.diagonal_mass:
            zdot = (q - k) / m
        else:
            zdot = xp.linalg.solve(m, (q - k)[..., None])[..., 0]
        return xp.concatenate([self.kinematics(t, y, z, p), zdot], axis=-1)
