"""The figures of a run, batched over robots: finite-time convergence (SPEC section 7) and
the measures of learning (the realised cost of (8), the actor-critic gap, the drift)."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def settling_time(t: Tensor, err: Tensor, delta: float) -> Tensor:
    r"""``t_s(delta) = inf{ t : |z(tau)| <= delta for all tau >= t }`` on the samples.

    ``t [K]`` (s), ``err [K]`` or ``[K, B]`` (the norm of the tracking error). Returns
    ``[]`` or ``[B]``: the first sample time after the last violation, ``t[0]`` if the
    error never exceeds delta, and NaN if it still exceeds delta at the last sample
    (never settled).  A sample that is not a number (a diverged robot's NaN) counts as a
    violation: only ``|z| <= delta`` is within the band.
    """
    squeeze = err.ndim == 1
    e = err.unsqueeze(-1) if squeeze else err
    K = e.shape[0]
    above = ~(e <= delta)  # NaN is not within the band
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


def energy_rate(u: Tensor, dim: int = -1) -> Tensor:
    """``|u|^2``, the integrand of :func:`control_energy`, over the inputs' axis ``dim``
    (``u [..., m]``, or ``[m, B]`` with ``dim=0`` in the robots-innermost layout)."""
    return (u * u).sum(dim)


def add_step_energy(acc: Tensor, u: Tensor, dt: float, dim: int = -1) -> None:
    r"""One step of :func:`control_energy`, in place: ``acc += dt |u_n|^2`` (the input
    held over the step), ``acc [B]``: the running form the trainer's loops use."""
    acc.add_(energy_rate(u, dim), alpha=dt)


def control_energy(t: Tensor, u: Tensor) -> Tensor:
    r"""``int |u|^2 dt`` by the left rule (the input is held over each step), ``u [K, B, m]``
    sampled at ``t [K]`` (s); ``[B]``, in (input unit)^2 s.  On every step of a run it
    equals the sum of :func:`add_step_energy`."""
    dt = (t[1:] - t[:-1]).to(u)
    return (energy_rate(u[:-1]) * dt.unsqueeze(-1)).sum(0)


def saturation_fraction(u: Tensor, eps: float, level: float = 0.95) -> Tensor:
    """Fraction of samples where any ``|u_i| > level * eps``; ``[B]``."""
    return (u.abs() > level * eps).any(-1).to(u.dtype).mean(0)


def add_step_cost(acc: Tensor, r: Tensor, t: float | Tensor, chi: float, dt: float) -> None:
    r"""One step of the realised discounted cost of (8)-(9), in place:
    ``acc += dt e^{-chi t_n} r(t_n)`` (the left rule: the input is held over the step), so
    that over a run ``acc = int_0^T e^{-chi t} (z^T Q1 z + z_del^T Q2 z_del + U(u)) dt``.
    ``acc [B]``, ``r [B]`` (the utility of the applied input), ``t`` the step's time (s,
    a number or a 0-d tensor).  Not scaled by kappa: the quantity the optimum ``J*``
    minimises (:mod:`ftadp_torch.optimum`)."""
    disc = math.exp(-chi * t) if isinstance(t, int | float) else torch.exp(t * (-chi))
    acc.add_(r * disc * dt)


def relative_gap(a: Tensor, b: Tensor) -> Tensor:
    """``|a - b| / |b|`` per row of ``[B, l]`` weights (``actor_critic_gap``: a = w_a,
    b = w_c); ``[B]``."""
    return (a - b).norm(dim=-1) / b.norm(dim=-1)


def drift(w: Tensor, fraction: float = 0.2) -> Tensor:
    """How far the weights ``w [K, B, l]`` (samples over time) moved over the last
    ``fraction`` of the samples, relative to where they end: ``|w_K - w_k0| / |w_K|``,
    ``[B]``.  Near 0: the law has settled."""
    k0 = min(int(w.shape[0] * (1 - fraction)), w.shape[0] - 1)
    return (w[-1] - w[k0]).norm(dim=-1) / w[-1].norm(dim=-1)
