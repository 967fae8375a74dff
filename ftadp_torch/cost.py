"""The cost: the saturation penalty (9), the utility of (8), the IRL window integral of (63),
and the scale kappa of (43)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .ops import math_of
from .systems.base import linear_rows, rowsum


def _diag(R: Tensor | float, m: int, like: Tensor) -> Tensor:
    R = torch.as_tensor(R, dtype=like.dtype, device=like.device)
    if R.ndim == 2:
        return torch.diagonal(R)
    return R.expand(m) if R.ndim == 0 else R


def saturation_cost(u: Tensor, eps: float | Tensor, R: Tensor | float = 1.0) -> Tensor:
    r"""The nonquadratic input penalty (9), in closed form, ``[...]`` from ``u [..., m]``:

    .. math::
        U(u) = 2\int_0^u (\varepsilon \tanh^{-1}(v/\varepsilon))^T R\,dv
             = \sum_i R_i\big[2\varepsilon u_i \tanh^{-1}(u_i/\varepsilon)
               + \varepsilon^2 \ln(1 - u_i^2/\varepsilon^2)\big]
             = \varepsilon^2 \sum_i R_i\big[(1+x_i)\ln(1+x_i) + (1-x_i)\ln(1-x_i)\big]

    with ``x = u / eps``.  The last form is what is evaluated: it is finite on the closed
    interval (``U(+-eps) = 2 eps^2 R ln 2``), so the cost never overflows at the bound.
    For ``|x| < 1e-3`` the series ``x^2 + x^4/6 + x^6/15`` avoids cancellation.  ``U >= 0``
    and ``U(0) = 0``; for ``eps -> inf`` it tends to ``u^T R u``.

    ``R`` is diagonal (the integral (9) is taken per input; a full R would make it path
    dependent): a scalar, the ``[m]`` diagonal, or a diagonal ``[m, m]`` matrix.  Inputs
    outside ``[-eps, eps]`` are clamped to the bound (the actuator saturates).  ``eps``
    may be a 0-d tensor (a compiled step's input; its caller has checked it).
    """
    if not isinstance(eps, Tensor) and not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    x = (u / eps).clamp(-1.0, 1.0)
    ax = x.abs()
    big = saturation_terms(x)
    big = torch.where(ax == 1.0, 2 * math.log(2.0), big)
    x2 = x * x
    small = x2 * (1 + x2 * (1.0 / 6.0 + x2 / 15.0))
    per = torch.where(ax < 1e-3, small, big)
    return (eps * eps) * (per * _diag(R, u.shape[-1], u)).sum(-1)


def saturation_terms(x):
    r"""The closed form of (9) per input in units of ``eps^2 R_i``:
    ``(1 + x) ln(1 + x) + (1 - x) ln(1 - x)`` at ``x = u / eps``, ``|x| < 1``.  Elementwise
    on a tensor or on a CasADi symbol (:func:`~ftadp_torch.ops.math_of`): the one source of
    the penalty for :func:`saturation_cost` and the numerical optimum."""
    ops = math_of(x)
    return ops.log1p(x) * (1 + x) + ops.log1p(-x) * (1 - x)


def quadratic(z: Tensor, Q: Tensor, robots: int = 0) -> Tensor:
    """``z^T Q z`` for ``z [B, n]`` and ``Q [n, n]``; ``[B]``.  ``robots=-1``: the
    robots-innermost ``z`` (``[n, B]``, or its ``n`` rows ``[B]``), summed row by row
    (:func:`~ftadp_torch.systems.base.linear_rows`: one pointwise loop over the robots
    where compiled); ``[B]``.  The one source of the quadratic forms of (8)."""
    if robots == 0:
        return ((z @ Q) * z).sum(-1)
    rows = z.unbind(0) if isinstance(z, Tensor) else z
    Qz = linear_rows(rows, Q)  # (Q^T z)_j
    return rowsum([Qz[j] * rows[j] for j in range(len(rows))])  # type: ignore[return-value]


def utility(
    z: Tensor, z_delayed: Tensor, u: Tensor, Q1: Tensor, Q2: Tensor, eps: float, R: Tensor
) -> Tensor:
    r"""The running cost of (8), ``r = Gamma^T Q Gamma + U(u)`` with the block structure of
    SPEC section 3: ``z^T Q1 z + z(t - t1hat)^T Q2 z(t - t1hat) + U(u)``; ``[B]``.

    The reference blocks of Gamma carry no penalty (the paper's Q penalises the tracking
    error only).
    """
    return quadratic(z, Q1) + quadratic(z_delayed, Q2) + saturation_cost(u, eps, R)


def kappa(chi: float, t0: float) -> float:
    r"""``kappa = 1 - e^{-chi t0}``, the scale of the reward in (43).

    The paper's learning equation (43) is the infinite-horizon discounted Bellman
    recursion with the reward scaled by kappa; ``t0`` (the finite horizon of (8)) enters
    only through it.
    """
    if chi < 0 or t0 < 0:
        raise ValueError(f"chi and t0 must be >= 0, got chi={chi}, t0={t0}")
    return -math.expm1(-chi * t0)


def resolve_kappa(chi: float, t0: float, given: float | None) -> float:
    """kappa as configured: ``given`` if not None, else derived from chi and t0 (SPEC 3)."""
    if given is not None:
        if not given > 0:
            raise ValueError(f"kappa must be > 0, got {given}")
        return float(given)
    k = kappa(chi, t0)
    if k <= 0:
        raise ValueError(
            f"kappa = 1 - exp(-chi t0) = 0 with chi={chi}, t0={t0}: give kappa (usually 1)"
        )
    return k


def window_weights(steps: int, dt: float, chi: float) -> Tensor:
    r"""Trapezoid weights ``[steps + 1]`` of the discounted window integral of (63),

    .. math:: \int_{t-T}^{t} e^{-\chi(\tau - t + T)} r(\tau)\,d\tau
              \approx \sum_{j=0}^{M} c_j\, r(t - T + j\,dt), \quad T = M\,dt,

    ``c_j = dt e^{-chi j dt}`` halved at both ends.  Index ``j`` counts from the window
    start (the oldest sample).
    """
    j = torch.arange(steps + 1, dtype=torch.float64)
    c = dt * torch.exp(-chi * dt * j)
    c[0] *= 0.5
    c[-1] *= 0.5
    return c


def window_integral(samples: Tensor, dt: float, chi: float) -> Tensor:
    """The discounted window integral of (63) from samples ``[M + 1, ...]``, oldest first."""
    c = window_weights(samples.shape[0] - 1, dt, chi).to(samples)
    return torch.tensordot(c, samples, dims=1)
