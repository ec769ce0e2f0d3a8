"""Generic pieces of multibody dynamics: the standard form and control laws.

Nothing here knows a concrete system; ``tsopt.systems`` builds on these.
"""

from tsopt.dynamics.base import AbstractStandardFormSystem, AbstractSystem, namespace
from tsopt.dynamics.control import pt1_rate, sliding_mode_acceleration, winch_force
from tsopt.dynamics.gravity import MU_EARTH, R_EARTH, gravity_gradient_body, point_gravity, point_potential
from tsopt.dynamics.rigid_body import cross, euler_rate, quat_rate, quat_to_matrix
from tsopt.dynamics.tether import chain_forces, element_parameters, link_geometry, link_tension

__all__ = [
    "AbstractSystem", "AbstractStandardFormSystem", "MU_EARTH", "R_EARTH", "chain_forces", "cross",
    "element_parameters", "euler_rate", "gravity_gradient_body", "link_geometry", "link_tension", "namespace",
    "point_gravity", "point_potential", "pt1_rate", "quat_rate", "quat_to_matrix", "sliding_mode_acceleration",
    "winch_force",
]
