"""Adaptive finite-time neural optimal control of time-delayed nonlinear systems."""

from . import sim, systems

__all__ = ["sim", "systems"]
__version__ = "0.1.0"
