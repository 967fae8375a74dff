"""History buffers, fixed-step DDE integrators and the simulation loop."""

from .history import HistoryBuffer
from .integrators import INTEGRATORS, RK4, Euler, Integrator, get_integrator
from .simulate import Simulator, Trajectory, n_steps, simulate

__all__ = [
    "HistoryBuffer",
    "INTEGRATORS",
    "Integrator",
    "Euler",
    "RK4",
    "get_integrator",
    "Simulator",
    "Trajectory",
    "simulate",
    "n_steps",
]
