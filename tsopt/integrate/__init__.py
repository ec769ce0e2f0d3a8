"""Integration: solver settings, backends, gradient methods and :func:`simulate`."""

from tsopt.integrate.backends import to_numpy
from tsopt.integrate.events import AbstractFinalCondition, FinalCondition, StateThreshold, UntilEvent, ZeroCrossing
from tsopt.integrate.forward import COMPLEX_STEP, ForwardSensitivity
from tsopt.integrate.methods import (
    AbstractGradientMethod,
    Adjoint,
    Backprop,
    NoGradient,
    get_gradient_method,
    gradient_method_names,
)
from tsopt.integrate.simulation import Trajectory, simulate
from tsopt.integrate.solver import BACKENDS, SCIPY_METHODS, TORCHDIFFEQ_METHODS, Solver

__all__ = [
    "AbstractFinalCondition", "FinalCondition", "StateThreshold", "UntilEvent", "ZeroCrossing",
    "BACKENDS", "COMPLEX_STEP", "SCIPY_METHODS", "TORCHDIFFEQ_METHODS", "AbstractGradientMethod", "Adjoint",
    "Backprop", "ForwardSensitivity", "NoGradient", "Solver", "Trajectory", "get_gradient_method",
    "gradient_method_names", "simulate", "to_numpy",
]
