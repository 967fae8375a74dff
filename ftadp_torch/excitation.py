"""Excitation for the IRL regression: the probing noise added inside the saturation."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


class ProbingNoise(nn.Module):
    r"""Excitation for the IRL regression: ``e(t) = amplitude * sum_k sin(w_k t + phi_{b,i,k})
    / sqrt(K)``, in input units, on for ``t < t_off`` and faded by ``exp(-t/decay)`` if
    ``decay`` is set.  Each robot has its own phases (seed + robot index), so runs resume
    exactly and a batch equals its robots run one by one.  The noise enters inside the
    saturation (``u = -eps tanh(A - e/eps)``), so ``|u| < eps`` holds with it.
    """

    def __init__(
        self,
        amplitude: float = 0.0,
        frequencies: Sequence[float] = (1.0, 3.7, 7.3, 11.1),
        t_off: float = math.inf,
        decay: float | None = None,
        seed: int = 0,
    ):
        super().__init__()
        if amplitude < 0:
            raise ValueError(f"probing amplitude must be >= 0, got {amplitude}")
        self.amplitude, self.t_off, self.decay, self.seed = (
            float(amplitude),
            float(t_off),
            decay,
            seed,
        )
        self.register_buffer("freqs", torch.as_tensor(frequencies, dtype=torch.float64))
        self.register_buffer("phases", torch.zeros(1, 1, len(frequencies), dtype=torch.float64))

    def _draw(self, batch: int, m: int, offset: int = 0) -> Tensor:
        """Each robot's phases ``[batch, m, K]``, from a generator seeded with the seed,
        the robot and ``offset``."""
        rows = []
        for i in range(batch):
            gen = torch.Generator().manual_seed(int(self.seed) + 7919 * i + 1 + offset)
            rows.append(
                2 * math.pi * torch.rand(m, self.freqs.numel(), generator=gen, dtype=torch.float64)
            )
        return torch.stack(rows).to(self.freqs)

    def reset(self, batch: int, m: int) -> None:
        self.phases = self._draw(batch, m)

    def redraw(self, episode: int) -> None:
        """New phases for ``episode`` (> 0; ``trainer.episode_probing=redraw``), written in
        place (a compiled loop reads the same tensor); episode 0's are :meth:`reset`'s."""
        B, m, _ = self.phases.shape
        self.phases.copy_(self._draw(B, m, 104729 * int(episode)))

    def active(self, t: float) -> bool:
        return self.amplitude > 0 and t < self.t_off

    def forward(self, t: float | Tensor, phases: Tensor | None = None) -> Tensor:
        """The noise ``[B, m]`` at ``t`` (s; a float, or a 0-d tensor in a compiled step),
        of the robots whose ``phases [B, m, K]`` are given (``None``: all of them)."""
        amp = self.amplitude / math.sqrt(self.freqs.numel())
        if self.decay:
            fade = torch.exp if isinstance(t, Tensor) else math.exp
            amp = amp * fade(-t / self.decay)
        ph = self.phases if phases is None else phases
        return amp * torch.sin(ph + self.freqs * t).sum(-1)

    def at(self, t: Tensor, phases: Tensor | None = None) -> Tensor:
        """:meth:`forward` where the noise is :meth:`active`, zeros elsewhere, at a 0-d
        tensor time ``t`` (no host read: the fused step's form)."""
        e = self.forward(t, phases)
        if not self.amplitude > 0:
            return torch.zeros_like(e)
        return torch.where(t < self.t_off, e, 0.0)
