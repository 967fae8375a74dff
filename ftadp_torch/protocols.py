"""What the trainer reads of a controller, written down: :class:`TrainedController` for
every controller it runs (the baselines included), :class:`LearningController` for the
actor-critic ones (``critic is not None``).  ``runtime_checkable``: a controller that lacks
a member fails ``isinstance`` (the tests check every controller config against them)."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from torch import Tensor
from torch.optim import Optimizer

from .sim.simulate import Controller


@runtime_checkable
class TrainedController(Controller, Protocol):
    """A controller the trainer runs, logs, checkpoints and measures.

    ``n``, ``m``: the controlled states and inputs; ``eps``: the input bound (``|u| < eps``);
    ``R [m, m]``: the input weight (and the device of the run); ``reference``: ``x_d(t)``;
    ``kappa``, ``b``: the cost's scale and the finite-time exponent (``None`` for a
    baseline); ``last``: the step's ``z [B, n]``, ``u [B, m]``, ``r [B]`` (the utility) and,
    where it learns, ``z_B``, ``z_u``, ``value``; ``diverged_mask [B]``: the robots still
    learning (set by the divergence guard; ``None``: all); ``critic``/``actor`` and their
    optimizers (``None`` for a baseline)."""

    n: int
    m: int
    eps: float
    R: Tensor
    reference: Any
    kappa: float | None
    b: float | None
    last: dict[str, Tensor]
    diverged_mask: Tensor | None
    critic: Any
    actor: Any
    critic_opt: Optimizer | None
    actor_opt: Optimizer | None
    basis_opt: Optimizer | None

    def diagnostics(self) -> dict[str, Tensor | None]:
        """The computable Lyapunov terms of (69), ``[B]`` each (logged as ``lyapunov/``)."""
        ...

    def buffers_state(self) -> dict: ...

    def load_buffers_state(self, state: dict) -> None: ...

    def state_dict(self, *args, **kwargs) -> dict: ...

    def load_state_dict(self, state: dict, strict: bool = True) -> Any: ...


@runtime_checkable
class LearningController(TrainedController, Protocol):
    """An actor-critic the trainer also measures (the realised cost by its own weights,
    the actor-critic gap, the replay stack's rank, the SPEC section 9 optima):
    ``Q1 [n, n]``, ``chi`` (1/s), ``share_basis`` (actor and critic weigh the same
    features), ``replay_rank()`` (``[B]`` or ``None`` without replay)."""

    Q1: Tensor
    chi: float
    share_basis: bool

    def replay_rank(self) -> Tensor | None: ...
