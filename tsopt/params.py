"""Bounded design parameters, parameter groups and the scaled design space.

The physical value of a design variable is an ``nn.Parameter``; its bounds are buffers beside
it. Optimizers never see physical values: they work on one float64 vector scaled to [0, 1] per
free parameter (pycma's advice on ``sigma0``: one standard deviation should mean the same in
every coordinate), and :class:`DesignSpace` maps between the two.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch
from torch import nn

#: Parameter groups known to the design space, and which groups each concept frees.
GROUPS = ("structural", "control")
CONCEPTS: dict[str, tuple[str, ...]] = {
    "controller": ("control",),
    "structural": ("structural",),
    "global": ("structural", "control"),
}


def _rebuild_bounded(data, requires_grad, nominal, bounds, unit, group, name):
    p = BoundedParameter(nominal, bounds[0], bounds[1], unit=unit, group=group, name=name)
    with torch.no_grad():
        p.data = data
    return p.requires_grad_(requires_grad)


class BoundedParameter(nn.Parameter):
    """A design variable: an ``nn.Parameter`` holding the physical value, with bounds, a unit
    and a group tag.

    It is the leaf of the gradient: ``simulate(model, ...).psi.sum().backward()`` leaves
    d psi / d value in ``model.<name>.grad``, and ``torch.optim`` optimizers take it like any
    parameter (:meth:`DesignSpace.clamp_` keeps it inside its bounds after a step).

    Args:
        value: nominal physical value (the start of an optimization).
        lower: lower bound, same unit as ``value``.
        upper: upper bound, same unit as ``value``.
        unit: SI unit, for tables and plots (e.g. ``"N/m"``).
        group: ``"structural"`` or ``"control"``; selects the concept that frees it.
        name: display name (attribute ``label``: tensors reserve ``name``); the owning
            module's attribute path is used when empty.

    Attributes:
        lower, upper, nominal: 0-d float64 tensors on the parameter's device.
        value: the parameter itself (kept for readability: ``p.value`` is the physical value).

    Raises:
        ValueError: if ``lower >= upper``, the value lies outside the bounds, or the group is
            unknown. The message names the parameter.
    """

    def __new__(
        cls,
        value: float,
        lower: float,
        upper: float,
        unit: str = "",
        group: str = "structural",
        name: str = "",
    ) -> BoundedParameter:
        label = name or "<unnamed>"
        for what, v in (("value", value), ("lower", lower), ("upper", upper)):
            if not math.isfinite(float(v)):
                raise ValueError(f"design parameter '{label}': {what}={v} must be finite")
        if not float(lower) < float(upper):
            raise ValueError(
                f"design parameter '{label}': lower bound {lower} must be < upper bound {upper}"
            )
        if not float(lower) <= float(value) <= float(upper):
            raise ValueError(
                f"design parameter '{label}': nominal value {value} lies outside its bounds "
                f"[{lower}, {upper}]"
            )
        if group not in GROUPS:
            raise ValueError(
                f"design parameter '{label}': group '{group}' is unknown; allowed: {list(GROUPS)}"
            )
        # physics is float64 whatever the default dtype
        self = super().__new__(cls, torch.tensor(float(value), dtype=torch.float64), requires_grad=True)
        # bounds are constants of the design space, kept as floats and materialized on the
        # parameter's device on access, so that module.to(device) needs no extra buffers
        self._bounds = (float(lower), float(upper))
        self._nominal = float(value)
        self.unit, self.group, self.label = unit, group, name
        return self

    def __init__(self, *args, **kwargs) -> None:  # everything happens in __new__
        pass

    def _constant(self, v: float) -> torch.Tensor:
        return torch.tensor(v, dtype=torch.float64, device=self.device)

    @property
    def lower(self) -> torch.Tensor:
        return self._constant(self._bounds[0])

    @property
    def upper(self) -> torch.Tensor:
        return self._constant(self._bounds[1])

    @property
    def nominal(self) -> torch.Tensor:
        return self._constant(self._nominal)

    @property
    def value(self) -> BoundedParameter:
        return self

    def __deepcopy__(self, memo):
        new = _rebuild_bounded(self.data.clone(memory_format=torch.preserve_format), self.requires_grad,
                               self._nominal, self._bounds, self.unit, self.group, self.label)
        memo[id(self)] = new
        return new

    def __reduce_ex__(self, protocol):
        return (_rebuild_bounded, (self.data, self.requires_grad, self._nominal, self._bounds, self.unit,
                                   self.group, self.label))

    def __repr__(self) -> str:
        return (
            f"BoundedParameter(value={self.item():g}, bounds=[{self._bounds[0]:g}, {self._bounds[1]:g}], "
            f"unit='{self.unit}', group='{self.group}')"
        )


ParamSpec = float | Mapping[str, float | None] | None


def make_parameter(spec: ParamSpec, default: Mapping[str, float], *, name: str, unit: str = "",
                   group: str = "structural") -> BoundedParameter:
    """A design parameter from a system's constructor argument.

    Args:
        spec: ``None`` (the default), a number (the nominal value, default bounds) or a partial
            ``{value, lower, upper}`` mapping (missing or ``None`` entries take the default).
        default: ``{value, lower, upper}``, the system's own defaults (stated once, there).
        name, unit, group: as :class:`BoundedParameter`.

    Raises:
        ValueError: for keys other than value, lower, upper, and everything BoundedParameter
            refuses; the message names the parameter.
    """
    if spec is None:
        merged = dict(default)
    elif isinstance(spec, Mapping):
        unknown = set(spec) - {"value", "lower", "upper"}
        if unknown:
            raise ValueError(f"design parameter '{name}': unknown key(s) {sorted(unknown)}; allowed: value, lower, upper")
        merged = {**default, **{k: v for k, v in spec.items() if v is not None}}
    else:
        merged = {**default, "value": float(spec)}
    return BoundedParameter(float(merged["value"]), float(merged["lower"]), float(merged["upper"]),
                            unit=unit, group=group, name=name)


def positive(owner: str, key: str, value) -> float:
    """``float(value)``, refused with a message naming ``owner.key`` unless finite and > 0."""
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{owner}: {key}={value} must be a finite number > 0")
    return value


def design_parameters(module: nn.Module) -> dict[str, BoundedParameter]:
    """All design parameters of ``module``, keyed by their attribute path (e.g. ``"c"``)."""
    out = {}
    for path, prm in module.named_parameters():
        if isinstance(prm, BoundedParameter):
            if not prm.label:
                prm.label = path
            out[path] = prm
    return out


def parameter_values(
    module: nn.Module, overrides: Mapping[str, torch.Tensor] | None = None
) -> dict[str, torch.Tensor]:
    """Physical values of every design parameter, with ``overrides`` taking precedence.

    Overrides may carry a leading batch dimension ``(B,)``; the others are 0-d tensors that
    broadcast against it.
    """
    values = dict(design_parameters(module))
    if overrides:
        unknown = set(overrides) - set(values)
        if unknown:
            raise KeyError(
                f"unknown design parameter(s) {sorted(unknown)}; known: {sorted(values)}"
            )
        values.update(overrides)
    return values


class DesignSpace:
    """The free design parameters of a module for one concept, scaled to the unit box.

    ``u = (p - lower) / (upper - lower)`` per free parameter, so the unit box ``[0, 1]^h`` is
    the feasible set and L-BFGS-B's and CMA-ES's bound handling act on the same coordinates.
    Parameters outside the concept's groups are frozen: they keep their nominal values and get
    ``requires_grad_(False)``.

    Args:
        module: the system holding :class:`BoundedParameter` s.
        groups: the free groups, e.g. ``("structural", "control")``; or use :meth:`for_concept`.
    """

    def __init__(self, module: nn.Module, groups: Iterable[str]) -> None:
        groups = tuple(groups)
        for g in groups:
            if g not in GROUPS:
                raise ValueError(f"unknown parameter group '{g}'; allowed: {list(GROUPS)}")
        self.module = module
        self.groups = groups
        self.all = design_parameters(module)
        self.free = {k: p for k, p in self.all.items() if p.group in groups}
        self.frozen = {k: p for k, p in self.all.items() if p.group not in groups}
        if not self.free:
            raise ValueError(
                f"concept with groups {list(groups)} frees no parameter of "
                f"{type(module).__name__}; its parameters are "
                f"{ {k: p.group for k, p in self.all.items()} }"
            )
        for p in self.frozen.values():
            with torch.no_grad():
                p.copy_(p.nominal)
            p.requires_grad_(False)
        for p in self.free.values():
            p.requires_grad_(True)

    @classmethod
    def for_concept(cls, module: nn.Module, concept: str) -> DesignSpace:
        """Design space of a named concept: ``controller``, ``structural`` or ``global``."""
        if concept not in CONCEPTS:
            raise ValueError(f"unknown concept '{concept}'; allowed: {list(CONCEPTS)}")
        return cls(module, CONCEPTS[concept])

    @property
    def names(self) -> list[str]:
        return list(self.free)

    @property
    def dim(self) -> int:
        return len(self.free)

    def _lu(self) -> tuple[torch.Tensor, torch.Tensor]:
        lower = torch.stack([p.lower for p in self.free.values()])
        upper = torch.stack([p.upper for p in self.free.values()])
        return lower, upper

    def bounds(self) -> list[tuple[float, float]]:
        """Physical bounds ``[(lower, upper), ...]`` of the free parameters."""
        return [(p.lower.item(), p.upper.item()) for p in self.free.values()]

    def unit_bounds(self) -> list[tuple[float, float]]:
        """Bounds in the scaled coordinates: ``[(0, 1)] * dim``."""
        return [(0.0, 1.0)] * self.dim

    def scale(self) -> np.ndarray:
        """``upper - lower`` per free parameter: ``dpsi/du = dpsi/dp * scale``."""
        lower, upper = self._lu()
        return (upper - lower).detach().cpu().numpy().astype(np.float64)

    def to_unit(self, physical: Mapping[str, float | torch.Tensor]) -> np.ndarray:
        """Physical values of the free parameters -> scaled float64 vector(s).

        Returns ``(h,)`` for scalar values, ``(B, h)`` for batched ones.
        """
        lower, upper = self._lu()
        cols = [torch.as_tensor(physical[k], dtype=lower.dtype) for k in self.free]
        p = torch.stack(torch.broadcast_tensors(*cols), dim=-1)
        return ((p - lower) / (upper - lower)).detach().cpu().numpy().astype(np.float64)

    def start(self) -> np.ndarray:
        """The nominal design in scaled coordinates."""
        return self.to_unit({k: p.nominal for k, p in self.free.items()})

    def random_start(self, seed: int) -> np.ndarray:
        """A design drawn uniformly from the unit box, in scaled coordinates, for studies over
        starting points. One draw per design parameter of the system (free or frozen, in the
        model's order) and the free ones kept, so that the concepts of one seed start from the
        same values of the parameters they share."""
        u = np.random.default_rng(int(seed)).uniform(0.0, 1.0, len(self.all))
        return np.array([u[i] for i, k in enumerate(self.all) if k in self.free], dtype=np.float64)

    def from_unit(self, u: np.ndarray | torch.Tensor | Sequence[float]) -> dict[str, torch.Tensor]:
        """Scaled vector(s) ``(h,)`` or ``(B, h)`` -> physical values of the free parameters.

        The values are fresh tensors on the module's device and dtype, each ``()`` or ``(B,)``.
        Raises:
            ValueError: if the last dimension is not ``dim``.
        """
        lower, upper = self._lu()
        u = torch.as_tensor(np.asarray(u) if not torch.is_tensor(u) else u)
        u = u.to(device=lower.device, dtype=lower.dtype)
        if u.shape[-1:] != (self.dim,):
            raise ValueError(
                f"design vector has shape {tuple(u.shape)}; expected (..., {self.dim}) for the "
                f"free parameters {self.names}"
            )
        p = lower + u * (upper - lower)
        return {k: p[..., i] for i, k in enumerate(self.free)}

    def physical(self, u: np.ndarray | Sequence[float]) -> dict[str, float]:
        """All design parameters (free and frozen) as plain floats for one scaled vector."""
        out = {k: p.nominal.item() for k, p in self.all.items()}
        out.update({k: v.item() for k, v in self.from_unit(np.asarray(u, dtype=float)).items()})
        return out

    def load(self, u: np.ndarray | Sequence[float]) -> None:
        """Write one scaled design into the module's ``nn.Parameter`` s."""
        with torch.no_grad():
            for k, v in self.from_unit(np.asarray(u, dtype=float)).items():
                self.free[k].copy_(v)

    def parameters(self) -> list[BoundedParameter]:
        """The free parameters, e.g. for ``torch.optim.Adam(space.parameters())``."""
        return list(self.free.values())

    def clamp_(self) -> None:
        """Project the free parameters back into their bounds (after a ``torch.optim`` step)."""
        with torch.no_grad():
            for p in self.free.values():
                p.clamp_(p._bounds[0], p._bounds[1])

    def unit_values(self) -> np.ndarray:
        """The module's current values of the free parameters in scaled coordinates."""
        return self.to_unit({k: p.detach() for k, p in self.free.items()})

    def __repr__(self) -> str:
        return f"DesignSpace(groups={list(self.groups)}, free={self.names}, frozen={list(self.frozen)})"
