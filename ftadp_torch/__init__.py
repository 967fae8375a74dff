"""Adaptive finite-time neural optimal control of time-delayed nonlinear systems."""

from . import bases, controller, cost, metrics, networks, optim, sim, systems

__all__ = ["bases", "controller", "cost", "metrics", "networks", "optim", "sim", "systems"]
__version__ = "0.1.0"
