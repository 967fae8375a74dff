"""Reference (command) generators ``x_d' = l(x_d)`` of Assumption 3, eq. (6)."""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn


class Reference(nn.Module):
    """A desired trajectory ``x_d(t)`` in the units of the controlled states.

    ``forward(t)`` returns ``[1, n]`` (broadcast over the batch), or ``[B, n]`` once
    :meth:`shift` has given each robot a time of its own; ``rate(t)`` is ``x_d'``.
    """

    dim: int

    @property
    def robots(self) -> int:
        """How many robots' references it gives: 1 (the batch's one reference, ``[1,
        n]``) unless :meth:`shift` gave each its own (``[B, n]``)."""
        return 1

    def shift(self, times: Tensor) -> None:
        """Robot ``b`` tracks ``x_d(t + times[b])`` from now on (``times [B, 1]``, s):
        the reference at spread points of its course (``trainer.reference_spread``).
        Only a reference evaluated in closed form at a tensor time can; this one cannot."""
        raise NotImplementedError(
            f"{type(self).__name__} cannot shift its time per robot (a closed form can)"
        )

    def forward(self, t: float) -> Tensor:
        raise NotImplementedError

    def rate(self, t: float) -> Tensor:
        raise NotImplementedError


def spread_times(batch: int, span: float) -> Tensor:
    """``T_b = b span / batch`` for ``b = 0 .. batch - 1`` ``[batch, 1]`` (s, float64): the
    shifts of :meth:`Reference.shift` that spread a batch over ``span`` seconds of the
    reference's course, robot 0 unshifted (``trainer.reference_spread``)."""
    return torch.arange(batch, dtype=torch.float64).unsqueeze(1) * (float(span) / batch)


class SinusoidReference(Reference):
    r"""``x_d,i(t) = offset_i + amplitude_i sin(frequency t + phase_i)``.

    The default is the paper's: ``x_d1 = 1.2 + 0.5 sin(0.05 t)`` (m/s) and
    ``x_d2 = 0.5 cos(0.05 t)`` (rad/s).  It is the solution of the autonomous command
    generator (6) ``s' = w c, c' = -w s`` with ``x_d = offset + amplitude * (s, c)``
    rotated by the phases, evaluated in closed form (exact at every t).
    ``frequency`` in rad/s.
    """

    def __init__(
        self,
        offset: Sequence[float] = (1.2, 0.0),
        amplitude: Sequence[float] = (0.5, 0.5),
        frequency: float = 0.05,
        phase: Sequence[float] = (0.0, 1.5707963267948966),
    ):
        super().__init__()
        off = torch.as_tensor(offset, dtype=torch.float64).reshape(1, -1)
        amp = torch.as_tensor(amplitude, dtype=torch.float64).reshape(1, -1)
        ph = torch.as_tensor(phase, dtype=torch.float64).reshape(1, -1)
        sizes = {"offset": off.shape[1], "amplitude": amp.shape[1], "phase": ph.shape[1]}
        if len(set(sizes.values())) > 1:  # name the one that differs from the two others
            odd = [k for k, v in sizes.items() if list(sizes.values()).count(v) == 1]
            given = ", ".join(f"{k} {v}" for k, v in sizes.items())
            raise ValueError(
                f"{odd[0] if len(odd) == 1 else 'amplitude'} must have one value per state, "
                f"as the others ({given})"
            )
        for key, v in (("offset", off), ("amplitude", amp), ("phase", ph)):
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{key} must be finite numbers, got {v.reshape(-1).tolist()}")
        if not math.isfinite(float(frequency)):
            raise ValueError(f"frequency must be a finite number (rad/s), got {frequency}")
        self.dim = off.shape[1]
        self.frequency = float(frequency)
        self.register_buffer("offset", off)
        self.register_buffer("amplitude", amp)
        self.register_buffer("phase", ph)
        self.register_buffer("phase0", ph.clone(), persistent=False)  # the unshifted phase

    @property
    def robots(self) -> int:
        return self.phase.shape[0]

    def shift(self, times: Tensor) -> None:
        """``x_d,i(t + T_b) = offset_i + amplitude_i sin(frequency t + phase_i +
        frequency T_b)``: the shift is a phase per robot, ``phase [B, n]`` (exact), from
        the configured (unshifted) ``phase`` whatever an earlier shift set."""
        T = torch.as_tensor(times, dtype=self.phase0.dtype, device=self.phase0.device)
        if T.ndim != 2 or T.shape[1] != 1:
            raise ValueError(f"times must be [B, 1] (s), got {tuple(T.shape)}")
        self.phase = self.phase0 + self.frequency * T

    def forward(self, t: float | Tensor) -> Tensor:
        """``[robots, n]`` at ``t`` (s); a tensor ``t [K, 1, 1]`` gives ``[K, robots, n]``."""
        return self.offset + self.amplitude * torch.sin(self.phase + self.frequency * t)

    def rate(self, t: float) -> Tensor:
        return self.amplitude * self.frequency * torch.cos(self.phase + self.frequency * t)


class ConstantReference(Reference):
    """``x_d(t) = value`` (``l = 0``); ``value`` a list, one entry per state. Zero is regulation."""

    def __init__(self, value: Sequence[float] = (0.0, 0.0)):
        super().__init__()
        v = torch.as_tensor(value, dtype=torch.float64).reshape(1, -1)
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"value must be finite numbers, got {v.reshape(-1).tolist()}")
        self.dim = v.shape[1]
        self.register_buffer("value", v)

    def shift(self, times: Tensor) -> None:
        """The same at every time: a shift changes nothing (one reference)."""

    def forward(self, t: float) -> Tensor:
        return self.value

    def rate(self, t: float) -> Tensor:
        return torch.zeros_like(self.value)


class FunctionReference(Reference):
    """A user function ``t -> sequence of n floats`` (or a dotted import path to one)."""

    def __init__(self, fn: Callable[[float], Sequence[float]] | str, dim: int, eps: float = 1e-6):
        super().__init__()
        if isinstance(fn, str):
            module, _, name = fn.rpartition(".")
            if not module:
                raise ValueError(f"fn must be a dotted path 'package.module.function', got {fn!r}")
            fn = getattr(importlib.import_module(module), name)
        self.fn = fn
        self.dim = int(dim)
        self.eps = float(eps)
        self.register_buffer("_proto", torch.zeros(1, self.dim, dtype=torch.float64))

    def forward(self, t: float) -> Tensor:
        val = torch.as_tensor(self.fn(t), dtype=self._proto.dtype, device=self._proto.device)
        return val.reshape(1, self.dim)

    def rate(self, t: float) -> Tensor:
        return (self.forward(t + self.eps) - self.forward(t - self.eps)) / (2 * self.eps)
