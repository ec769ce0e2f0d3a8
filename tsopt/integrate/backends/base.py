"""The contract of an integration backend: one object, one ``solve``."""

from __future__ import annotations

import abc

from tsopt.integrate.ode import Outcome, Task
from tsopt.integrate.solver import Solver


class AbstractBackend(abc.ABC):
    """An integrator with what it can carry: it solves a :class:`~tsopt.integrate.ode.Task`
    (values, forward or second-order tangents, autograd through the solver) under the task's
    budget and returns an :class:`~tsopt.integrate.ode.Outcome`: the extended states, a reason
    per failed member and the path that ran.

    Args:
        solver: the integrator settings (method, tolerances, budgets).
        note: why :func:`tsopt.integrate.backends.resolve` chose this backend, for the path.
    """

    #: the backend's name, as ``Solver.backend`` spells it
    name: str = ""
    #: the task kinds :meth:`solve` takes
    kinds: tuple[str, ...] = ("values",)

    def __init__(self, solver: Solver, note: str = "") -> None:
        self.solver, self.note = solver, note

    @abc.abstractmethod
    def solve(self, task: Task) -> Outcome:
        """Integrate ``task`` from ``task.s0`` over ``task.t``."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(method={self.solver.method!r})"
