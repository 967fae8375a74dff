"""A batched ring buffer of past states with cubic Hermite look-up (SPEC section 8)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

History = Callable[[float], Tensor] | Tensor


def hermite_weights(theta: float, dt: float) -> tuple[float, float, float, float]:
    r"""The cubic Hermite basis at the fraction ``theta`` of a step ``dt`` (s):
    ``x(t_k + theta dt) ~ h00 x_k + h10 x'_k + h01 x_{k+1} + h11 x'_{k+1}``, the rates'
    weights carrying ``dt``.  The one source of the interpolant the simulator's history
    look-ups use (:class:`HistoryBuffer`, the fused step's
    :meth:`~ftadp_torch.plant_step.PlantStep._delayed`)."""
    th2, th3 = theta * theta, theta * theta * theta
    return (
        2 * th3 - 3 * th2 + 1,
        (th3 - 2 * th2 + theta) * dt,
        -2 * th3 + 3 * th2,
        (th3 - th2) * dt,
    )


class HistoryBuffer:
    r"""Values (and optionally derivatives) of a ``[B, d]`` signal on the grid
    ``t_k = t_start + k dt``, kept in a ring of ``capacity`` slots.

    ``buffer(s)`` returns the signal at time ``s`` as ``[B, d]``:

    * ``s < t_start``: the history function (a callable ``s -> [B, d]`` or a constant
      ``[B, d]`` / ``[d]`` tensor), exactly;
    * between two stored points: cubic Hermite interpolation of the values and
      derivatives (``derivatives=True``; local error ``O(dt^4)``, so RK4 keeps its order
      on a delay equation) or linear interpolation of the values;
    * after the newest stored point (a delay shorter than a step): the cubic of the
      newest interval, extrapolated (linear with one point stored).

    Memory is ``capacity * B * d`` values (twice with derivatives), constant in the run
    length: size it with :meth:`capacity_for`.  A look-up older than the oldest slot
    raises ``IndexError``.
    """

    def __init__(
        self,
        batch: int,
        dim: int,
        dt: float,
        capacity: int,
        history: History | None = None,
        *,
        derivatives: bool = True,
        t_start: float = 0.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2 slots, got {capacity}")
        self.batch, self.dim, self.dt, self.capacity = (
            int(batch),
            int(dim),
            float(dt),
            int(capacity),
        )
        self.t_start = float(t_start)
        self.derivatives = bool(derivatives)
        self.values = torch.zeros(capacity, batch, dim, dtype=dtype, device=device)
        self.rates = torch.zeros_like(self.values) if derivatives else None
        self.count = 0  # points pushed so far; the newest has grid index count - 1
        self.history = history

    @staticmethod
    def capacity_for(max_lag: float, dt: float) -> int:
        """Slots needed to look up ``max_lag`` seconds behind the newest point."""
        return int(math.ceil(max_lag / dt - 1e-9)) + 3

    def push(self, value: Tensor, rate: Tensor | None = None) -> None:
        """Store the value (and derivative) at the next grid time ``t_start + count dt``."""
        slot = self.count % self.capacity
        self.values[slot].copy_(value)
        if self.derivatives:
            if rate is None:
                raise ValueError("this buffer stores derivatives: push(value, rate)")
            self.rates[slot].copy_(rate)
        self.count += 1

    def set_rate(self, rate: Tensor) -> None:
        """Replace the derivative of the newest point."""
        self.rates[(self.count - 1) % self.capacity].copy_(rate)

    @property
    def t_newest(self) -> float:
        return self.t_start + (self.count - 1) * self.dt

    def _history(self, s: float) -> Tensor:
        h = self.history
        if h is None:
            if self.count == 0:
                raise ValueError("no history given and nothing stored yet")
            return self.values[0].expand(self.batch, self.dim)  # constant = first value
        if callable(h):
            return h(s)
        return h.expand(self.batch, self.dim) if h.ndim == 1 else h

    def __call__(self, s: float) -> Tensor:
        pos = (s - self.t_start) / self.dt
        near = round(pos)
        if abs(pos - near) < 1e-9:
            pos = float(near)
        if pos < 0:
            return self._history(s)
        last = self.count - 1
        if last < 0:
            raise IndexError(f"look-up at t={s} before anything was stored")
        if math.floor(pos) < last - (self.capacity - 1):
            raise IndexError(
                f"look-up at t={s} is older than the buffer holds ({self.capacity} slots of "
                f"dt={self.dt}); give a larger capacity"
            )
        if last == 0:
            x0 = self.values[0]
            if pos == 0 or not self.derivatives:
                return x0
            return x0 + (pos * self.dt) * self.rates[0]
        k = min(int(math.floor(pos)), last - 1)
        theta = pos - k
        i0, i1 = k % self.capacity, (k + 1) % self.capacity
        x0, x1 = self.values[i0], self.values[i1]
        if theta == 0.0:
            return x0
        if theta == 1.0:
            return x1
        if not self.derivatives:
            return torch.lerp(x0, x1, theta)
        h00, h10, h01, h11 = hermite_weights(theta, self.dt)
        out = x0 * h00
        out.add_(self.rates[i0], alpha=h10).add_(x1, alpha=h01).add_(self.rates[i1], alpha=h11)
        return out

    def lag(self, steps: int) -> Tensor:
        """The stored value ``steps`` grid points behind the newest (``0`` = newest)."""
        if not 0 <= steps < min(self.count, self.capacity):
            raise IndexError(f"lag {steps} not stored (have {min(self.count, self.capacity)})")
        return self.values[(self.count - 1 - steps) % self.capacity]

    def state_dict(self) -> dict:
        return {
            "values": self.values.clone(),
            "rates": None if self.rates is None else self.rates.clone(),
            "count": self.count,
            "t_start": self.t_start,
        }

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["values"].shape) != tuple(self.values.shape):
            raise ValueError(
                f"history buffer shape {list(state['values'].shape)} does not match "
                f"{list(self.values.shape)}"
            )
        self.values.copy_(state["values"])
        if self.rates is not None:
            self.rates.copy_(state["rates"])
        self.count = int(state["count"])
        self.t_start = float(state["t_start"])
