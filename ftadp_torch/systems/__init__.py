"""Plants (delay differential equations, batched over robots) and reference generators."""

from .base import DelaySystem
from .disturbances import SinusoidDisturbance
from .linear import LinearSystem, VamvoudakisLewis2010
from .references import (
    ConstantReference,
    FunctionReference,
    Reference,
    SinusoidReference,
    spread_times,
)
from .wmr import WheeledMobileRobot

__all__ = [
    "DelaySystem",
    "WheeledMobileRobot",
    "LinearSystem",
    "VamvoudakisLewis2010",
    "Reference",
    "SinusoidReference",
    "ConstantReference",
    "spread_times",
    "FunctionReference",
    "SinusoidDisturbance",
]
