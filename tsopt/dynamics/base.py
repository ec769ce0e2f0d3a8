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

from tsopt.params import design_parameters

Params = Mapping[str, torch.Tensor]


def namespace(x) -> ModuleType:
    """``numpy`` for numpy arrays, ``torch`` for tensors: the namespace a right-hand side uses."""
    return np if isinstance(x, np.ndarray) else torch


def scalar(v):
    """``v`` as a Python float where it is one real value for the whole batch on the CPU (a 0-d
    tensor or array: a constant not varied per member), a traced kernel input as its scalar node,
    else ``v`` itself (a per-member tensor, a CUDA tensor, or anything inside ``torch.compile``).

    Models read their constants (:meth:`AbstractSystem.constants`) through it where a Python
    number and a tensor would compute differently: torch evaluates ``float / tensor`` as
    ``reciprocal(tensor) * float`` but ``tensor / tensor`` as a true division, and ``math.cos``
    and a 0-d ``torch.cos`` may differ in the last bit. So a model written with attribute
    constants and rewritten to read them through ``p`` computes the same numbers bit for bit,
    while the constants stay run-time inputs of the compiled kernels.
    """
    if isinstance(v, torch.Tensor):
        if v.ndim or v.is_complex() or v.requires_grad or v.device.type != "cpu" or torch.compiler.is_compiling():
            return v
        return float(v)
    if isinstance(v, np.ndarray):
        if v.ndim == 0 and v.dtype.kind == "f":
            return float(v)
        if v.dtype == object and v.shape == (1,):  # a traced kernel input: its one scalar node
            return v[0]
    return v


def batch_shape(p: Mapping[str, object]) -> tuple[int, ...]:
    """``torch.broadcast_shapes`` of the tensors among ``p``'s values, each 0-d or ``(B,)`` (one
    number per member): ``(B,)``, or ``()`` where all are 0-d. A loop over the shapes, ~5x
    cheaper than torch's (~14 us, a few per cent of a short solve's Python); any other shapes, or
    sizes that do not broadcast, go to ``torch.broadcast_shapes`` itself (and its error)."""
    B, batched = 1, False
    for v in p.values():
        if not isinstance(v, torch.Tensor) or v.ndim == 0:
            continue
        n = v.shape[0]
        if v.ndim > 1 or (n != 1 and B != 1 and n != B):
            return tuple(torch.broadcast_shapes(*(x.shape for x in p.values() if isinstance(x, torch.Tensor))))
        batched = True
        if n != 1:
            B = n
    return (B,) if batched else ()


def per_member(fn, values: Mapping[str, object], device=None) -> dict:
    """``fn`` (a function of a ``{name: float}`` mapping returning ``{name: float}``) applied once
    where every value is a number, else member by member where some are ``(B,)`` tensors (one value
    per batch member): ``{name: float}`` or ``{name: (B,) float64 tensor}``.

    Models derive constants from constants this way (``W = sqrt(mu / R0^3)``, ``cos(theta0)``), in
    Python arithmetic on Python floats, so that a batch whose members differ in a constant computes
    each member exactly as a model built with that constant does."""
    batched = {k: v.detach().reshape(-1) for k, v in values.items() if isinstance(v, torch.Tensor)}
    if not batched:
        return fn(values)
    B = max(v.numel() for v in batched.values())
    rows = [fn({k: (float(batched[k][b if batched[k].numel() > 1 else 0]) if k in batched else v)
                for k, v in values.items()}) for b in range(B)]
    return {k: torch.tensor([r[k] for r in rows], dtype=torch.float64, device=device) for k in rows[0]}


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

    def constants(self) -> dict[str, float]:
        """The model's named constants (not design variables: masses, stiffnesses, start angles,
        offsets) that :meth:`prepare`, :meth:`rhs` and :meth:`initial_state` read from their
        parameters ``p`` instead of from attributes. They are run-time inputs of the compiled
        kernels, so a new value compiles nothing (only a new structure does), and each may be
        given per batch member: ``simulate(model, params={"k1": torch.tensor([0.9, 1.0, 1.1])})``.
        Default: none (a constant read from an attribute is compiled into the kernel)."""
        return {}

    def constant_names(self) -> tuple[str, ...]:
        """The names of :meth:`constants`."""
        return tuple(self.constants())

    def values(self, overrides: Params | None = None) -> dict[str, torch.Tensor]:
        """Physical values of all design parameters and constants (0-d float64 tensors on the
        parameters' device), ``overrides`` (each 0-d or ``(B,)``) taking precedence.

        Raises:
            KeyError: for an override that names neither a design parameter nor a constant.
        """
        values: dict[str, torch.Tensor] = dict(design_parameters(self))
        device = next(iter(values.values())).device if values else None
        for k, v in self.constants().items():
            if k in values:
                raise ValueError(f"{type(self).__name__}: constant '{k}' has the name of a design parameter")
            values[k] = torch.tensor(float(v), dtype=torch.float64, device=device)
        if overrides:
            unknown = set(overrides) - set(values)
            if unknown:
                raise KeyError(
                    f"unknown design parameter(s) or constant(s) {sorted(unknown)}; design parameters: "
                    f"{sorted(design_parameters(self))}, constants: {sorted(self.constants())}"
                )
            values.update(overrides)
        return values

    def prepare(self, p: Params) -> dict[str, torch.Tensor]:
        """Quantities derived from the design and the constants once per solve (e.g. a spring's
        rest length), each a tensor, 0-d or one value per batch member.

        The result is what :meth:`rhs` and :meth:`initial_state` receive. The default passes
        the design parameters and constants through.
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
