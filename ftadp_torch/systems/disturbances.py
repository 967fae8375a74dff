"""External disturbances ``w_ext(t)`` added to a plant's accelerations."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


class SinusoidDisturbance(nn.Module):
    r"""``w_ext,i(t) = amplitude_i sin(frequency_i t + phase_i) + bias_i``, ``[1, n]``.

    For the robot, in m/s^2 (speed row) and rad/s^2 (yaw row): an unmodelled force per
    unit mass, e.g. gusts or a varying slope.  ``frequency`` in rad/s, a scalar or one per
    state.  Evaluated at every stage time of the integrator (it is part of ``f``).
    """

    def __init__(
        self,
        amplitude: float | Sequence[float] = (0.5, 0.5),
        frequency: float | Sequence[float] = (1.0, 1.3),
        phase: float | Sequence[float] = 0.0,
        bias: float | Sequence[float] = 0.0,
        dim: int = 2,
    ):
        super().__init__()

        def vec(v, name: str) -> Tensor:
            t = torch.as_tensor(v, dtype=torch.float64).reshape(1, -1)
            if t.shape[1] not in (1, dim) or not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} needs 1 or {dim} finite values, got {v}")
            return t.expand(1, dim).clone()

        self.dim = int(dim)
        self.register_buffer("amplitude", vec(amplitude, "amplitude"))
        self.register_buffer("frequency", vec(frequency, "frequency"))
        self.register_buffer("phase", vec(phase, "phase"))
        self.register_buffer("bias", vec(bias, "bias"))

    def forward(self, t: float) -> Tensor:
        return torch.sin(self.frequency * t + self.phase).mul_(self.amplitude).add_(self.bias)
