"""Fixed-step integrators for delay differential equations (SPEC section 8).

Each integrator advances ``x_n -> x_{n+1}`` given ``k1 = f(t_n, x_n, ...)``, already
computed by the caller (it is also the derivative that the history buffer stores at
``t_n``), and a right-hand side ``rhs(t, x, c)`` that evaluates the plant at the stage
time ``t = t_n + c dt``, looking the delayed state up in the history buffer.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor

from ..registry import Registry

RHS = Callable[[float, Tensor, float], Tensor]

INTEGRATORS: Registry[type[Integrator]] = Registry("integrator")


class Integrator:
    """A one-step method of global order ``order``."""

    order: int
    #: stage offsets ``c`` (fractions of dt) at which ``rhs`` is evaluated after k1
    stages: tuple[float, ...] = ()

    def step(self, rhs: RHS, t: float, x: Tensor, dt: float, k1: Tensor) -> Tensor:
        raise NotImplementedError


@INTEGRATORS.register("euler")
class Euler(Integrator):
    """Forward Euler, ``x_{n+1} = x_n + dt k1`` (order 1; for checks)."""

    order = 1

    def step(self, rhs: RHS, t: float, x: Tensor, dt: float, k1: Tensor) -> Tensor:
        return x + dt * k1


@INTEGRATORS.register("rk4")
class RK4(Integrator):
    """The classic Runge-Kutta method of order 4 (delayed values from the Hermite buffer)."""

    order = 4
    stages = (0.5, 0.5, 1.0)

    def step(self, rhs: RHS, t: float, x: Tensor, dt: float, k1: Tensor) -> Tensor:
        h = 0.5 * dt
        k2 = rhs(t + h, x + h * k1, 0.5)
        k3 = rhs(t + h, x + h * k2, 0.5)
        k4 = rhs(t + dt, x + dt * k3, 1.0)
        acc = k2 + k3
        acc.mul_(2.0).add_(k1).add_(k4)
        return x + (dt / 6.0) * acc


def get_integrator(method: str | Integrator) -> Integrator:
    """An integrator instance by name (``"euler"``, ``"rk4"``) or as given."""
    if isinstance(method, Integrator):
        return method
    return INTEGRATORS[method]()
