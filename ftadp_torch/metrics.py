"""Finite-time convergence figures of SPEC section 7, batched over robots."""

from __future__ import annotations

import torch
from torch import Tensor


def settling_time(t: Tensor, err: Tensor, delta: float) -> Tensor:
    r"""``t_s(delta) = inf{ t : |z(tau)| <= delta for all tau >= t }`` on the samples.

    ``t [K]`` (s), ``err [K]`` or ``[K, B]`` (the norm of the tracking error). Returns
    ``[]`` or ``[B]``: the first sample time after the last violation, ``t[0]`` if the
    error never exceeds delta, and NaN if it still exceeds delta at the last sample
    (never settled).
    """
    squeeze = err.ndim == 1
    e = err.unsqueeze(-1) if squeeze else err
    K = e.shape[0]
    above = e > delta
    idx = torch.arange(K, device=e.device).unsqueeze(-1).expand_as(e)
    last = torch.where(above, idx, torch.full_like(idx, -1)).amax(0)  # [B]
    ts = t.to(e)[(last + 1).clamp(max=K - 1)]
    ts = torch.where(last == K - 1, torch.full_like(ts, float("nan")), ts)
    ts = torch.where(last < 0, torch.full_like(ts, float(t[0])), ts)
    return ts[0] if squeeze else ts


def tail_rms(err: Tensor, fraction: float = 0.5) -> Tensor:
    """RMS of ``err [K, ...]`` over the last ``fraction`` of the samples."""
    k0 = int(err.shape[0] * (1 - fraction))
    return err[k0:].pow(2).mean(0).sqrt()


def tail_max(err: Tensor, fraction: float = 0.5) -> Tensor:
    k0 = int(err.shape[0] * (1 - fraction))
    return err[k0:].amax(0)


def control_energy(t: Tensor, u: Tensor) -> Tensor:
    r"""``int |u|^2 dt`` by the left rule (the input is held over each step), ``u [K, B, m]``."""
    dt = (t[1:] - t[:-1]).to(u)
    return ((u[:-1] ** 2).sum(-1) * dt.unsqueeze(-1)).sum(0)


def saturation_fraction(u: Tensor, eps: float, level: float = 0.95) -> Tensor:
    """Fraction of samples where any ``|u_i| > level * eps``; ``[B]``."""
    return (u.abs() > level * eps).any(-1).to(u.dtype).mean(0)
