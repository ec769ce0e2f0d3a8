"""Generic pieces of multibody dynamics: the standard form and control laws.

Nothing here knows a concrete system; ``tsopt.systems`` builds on these.
"""

from tsopt.dynamics.base import AbstractStandardFormSystem, AbstractSystem, namespace
from tsopt.dynamics.control import sliding_mode_acceleration

__all__ = ["AbstractSystem", "AbstractStandardFormSystem", "namespace", "sliding_mode_acceleration"]
