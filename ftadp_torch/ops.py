"""Elementwise functions for one formula in two worlds: torch tensors and CasADi symbols."""

from __future__ import annotations

import torch
from torch import Tensor


def math_of(a):
    """The namespace of elementwise functions (``tanh``, ``cos``, ``sin``, ``exp``,
    ``log1p``) for ``a``: ``torch`` for a tensor or a number, ``casadi`` for a CasADi
    symbol, so that a formula written with it evaluates in either (the plants' ``f_rows``,
    the saturation penalty (9); the numerical optimum of :mod:`ftadp_torch.optimum`
    evaluates them on symbols)."""
    if isinstance(a, Tensor | int | float):
        return torch
    import casadi

    return casadi
