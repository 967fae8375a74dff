"""Exact solutions used as references by the tests."""

from __future__ import annotations

import numpy as np
from numpy.polynomial import Polynomial as P


def method_of_steps_neg_unit_delay(t_end: int) -> list[P]:
    """Pieces of the solution of x' = -x(t - 1), x = 1 on [-1, 0]: piece k holds on [k, k+1]."""
    pieces = [P([1.0])]  # on [-1, 0]
    value = 1.0
    for k in range(t_end):
        prev = pieces[-1]  # valid on [k-1, k]
        shifted = prev(P([-1.0, 1.0]))  # prev(t - 1)
        integral = shifted.integ()
        piece = value - (integral - integral(k))
        pieces.append(piece)
        value = piece(k + 1)
    return pieces[1:]


def x_neg_unit_delay(t: float | np.ndarray, pieces: list[P]) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    k = np.clip(np.ceil(t).astype(int) - 1, 0, len(pieces) - 1)  # piece k holds on [k, k+1]
    return np.array([pieces[int(i)](float(s)) for i, s in zip(np.ravel(k), np.ravel(t))]).reshape(
        t.shape
    )
