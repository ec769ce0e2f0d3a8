"""The compiled backend: the model's traced code (:mod:`tsopt.integrate.trace`) compiled by numba.

- :mod:`~tsopt.integrate.backends.numba.kernels`: the generated kernel modules and their cache;
- :mod:`~tsopt.integrate.backends.numba.dop853`: scipy's DOP853 ported, every member with its own
  steps (values, forward and second-order tangents);
- :mod:`~tsopt.integrate.backends.numba.implicit`: scipy's Radau and BDF on the compiled
  right-hand side and its exact sparse Jacobian.
"""

from tsopt.integrate.backends.numba.dop853 import NumbaDOP853
from tsopt.integrate.backends.numba.implicit import METHODS as IMPLICIT_METHODS
from tsopt.integrate.backends.numba.implicit import NumbaImplicit

__all__ = ["IMPLICIT_METHODS", "NumbaDOP853", "NumbaImplicit"]
