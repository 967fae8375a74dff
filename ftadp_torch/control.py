"""The pure functions of the control (62): ``sig(z)^p``, the value whose gradient the
finite-time term is, the clamped argument of tanh and its bound.  The one source of
each: the controller, the fused steps and the export call them."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .systems.base import rowsum, small_matmul


def sig(z: Tensor, p: float | Tensor) -> Tensor:
    r"""``sig(z)^p = sign(z) |z|^p`` elementwise, ``p > 0``.

    For ``p < 1`` the derivative is infinite at ``z = 0``; the value there is 0 and the
    autograd gradient is taken as 0 (no NaN or inf reaches a weight or a gradient).

    ``|z|^p`` is taken as ``exp(p log|z|)`` (equal to a few units in the last place:
    relative error about ``|p log|z|| * 2^-52``): with ``p`` a tensor (the fused steps
    read it from their ``hyper`` input), the compiled CPU kernel's vectorised ``pow``
    made the whole robots-innermost step at 256 robots 9 % slower than ``sqrt`` for
    ``p = 1/2``; ``exp`` and ``log`` run it as fast as ``sqrt`` (to 1 %; one process,
    the variants interleaved).
    """
    if not isinstance(p, Tensor) and p == 1.0:
        return z
    a = z.abs()
    nz = a > 0
    safe = torch.where(nz, a, 1.0)
    return torch.where(nz, torch.sign(z) * torch.exp(p * torch.log(safe)), 0.0)


def finite_time_value(z: Tensor, ft: Tensor, p: float | Tensor, robots: int = 0) -> Tensor:
    r"""``V_ft(z) = sum_i l1_i |z_i|^{2b} / (2b)``, the value whose gradient ``grad_z V_ft =
    l1 sig(z)^{2b-1}`` is the finite-time term of the control (62) (SPEC section 5: passed
    through Xi, that term acts as the gradient of a ``|z|^{2b}`` value term), in the
    critic's units (those of ``L_hat``, the value scaled by kappa).

    ``z`` and ``ft = l1 sig(z)^p`` (``p = 2b - 1``, as the step has it) ``[B, n]``, or
    robots-innermost ``[n, B]`` with ``robots=-1``; returns ``[B]``.  Since
    ``|z|^{2b} = z sig(z)^{2b-1}``, ``V_ft = sum_i z_i ft_i / (p + 1)`` needs no second
    power.  An extension beyond the paper (``FTADPController(ft_value=True)``), which
    adds no such term to the critic's value."""
    if robots == 0:
        return (z * ft).sum(-1) / (p + 1)
    return rowsum([a * b for a, b in zip(z.unbind(0), ft.unbind(0))]) / (p + 1)


def preactivation(
    Xi: Tensor, grad_z: Tensor, ft_term: Tensor, a_max: float, robots: int = 0
) -> Tensor:
    """The argument of tanh in the control (62), ``A = Xi (grad_z L + l1 sig(z)^{2b-1})``,
    clamped to ``[-a_max, a_max]`` (:func:`max_preactivation`): ``Xi [B or 1, m, n]``,
    ``grad_z`` and ``ft_term`` ``[..., B, n]`` (more leading axes broadcast); ``[..., B,
    m]``.  ``robots=-1``: the robots-innermost ``grad_z`` and ``ft_term [n, B]`` of the
    rows step, with ``Xi`` given as ``Xi^T [n, m]``; ``[m, B]``.  The one source of (62)'s
    argument: the controller, the fused steps and the export call it."""
    if robots == 0:
        A = torch.matmul(Xi, (grad_z + ft_term).unsqueeze(-1)).squeeze(-1)
    else:  # (summed row by row where compiled: small_matmul)
        A = small_matmul(grad_z + ft_term, Xi, dim=0)
    return A.clamp_(-a_max, a_max)


def max_preactivation(dtype: torch.dtype) -> float:
    """The largest ``|a|`` with ``tanh(a) < 1`` in ``dtype``: clamping the argument of the
    control there keeps ``|u| < eps`` strictly (then ``atanh(u/eps)`` stays finite)."""
    return math.atanh(1.0 - 4.0 * torch.finfo(dtype).eps)
