"""The tuned mass damper benchmark: a linear system with a closed-form H2 optimum."""

from tsopt.systems.tmd.model import RELATIVE, TunedMassDamper, warburton_h2

__all__ = ["RELATIVE", "TunedMassDamper", "warburton_h2"]
