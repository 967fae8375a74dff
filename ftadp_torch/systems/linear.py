"""Linear delay plants and the closed-form benchmark plant of SPEC section 9."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .base import DelaySystem, as_matrix, math_of


class LinearSystem(DelaySystem):
    r"""``x' = A x + A_d x(t - delay) + B u`` with ``A, A_d`` ``[n, n]`` and ``B`` ``[n, m]``.

    With ``delay = 0`` (the default) and no ``A_delay`` it is the plain LTI plant of the
    discounted-LQR check (SPEC section 9). Units are the user's.
    """

    constant_input_matrix = True

    def __init__(
        self,
        A: Sequence | Tensor,
        B: Sequence | Tensor,
        delay: float = 0.0,
        A_delay: Sequence | Tensor | None = None,
    ):
        A_t = torch.as_tensor(A, dtype=torch.float64)
        if A_t.ndim != 2 or A_t.shape[0] != A_t.shape[1]:
            raise ValueError(f"A must be a square matrix, got shape {list(A_t.shape)}")
        n = A_t.shape[0]
        B_t = torch.as_tensor(B, dtype=torch.float64)
        if B_t.ndim == 1 and B_t.numel() == n:
            B_t = B_t.reshape(n, 1)
        if B_t.ndim != 2 or B_t.shape[0] != n:
            raise ValueError(f"B must be {n}xm to match A ({n}x{n}), got shape {list(B_t.shape)}")
        super().__init__(state_dim=n, input_dim=B_t.shape[1], delay=delay)
        self.register_buffer("A", A_t)
        self.register_buffer("B", B_t)
        Ad = (
            torch.zeros(n, n, dtype=torch.float64)
            if A_delay is None
            else as_matrix(A_delay, n, n, "A_delay")
        )
        self.register_buffer("A_delay", Ad)
        self.has_delayed_term = A_delay is not None
        self._fold()

    def _fold(self) -> None:
        """The matrices' forms that ``f`` reads, made from the buffers (at construction,
        after a move and after a loaded state, :class:`DelaySystem`): the coefficients as
        numbers for :meth:`f_rows` (a compiled step traces no tensor-to-list) and the
        contiguous transposes ``A^T, B^T, A_d^T`` for the eager products."""
        mats = (self.A, self.B) + ((self.A_delay,) if self.has_delayed_term else ())
        self._terms = [m.tolist() for m in mats]
        self._T = tuple(m.mT.contiguous() for m in (self.A, self.B, self.A_delay))

    def f(self, t: float, x: Tensor, x_delayed: Tensor, u: Tensor) -> Tensor:
        """``A x + A_d x_delayed + B u``, ``[B, n]``: two or three matrix products eagerly;
        :meth:`f_rows` stacked under :func:`torch.compile` (where the rows fuse into one
        pointwise loop and a tiny matmul would be an external kernel of its own)."""
        if torch.compiler.is_compiling():
            return torch.stack(self.f_rows(t, x.unbind(-1), x_delayed.unbind(-1), u.unbind(-1)), -1)
        A_T, B_T, Ad_T = self._T
        out = torch.mm(x, A_T).addmm_(u, B_T)
        return out.addmm_(x_delayed, Ad_T) if self.has_delayed_term else out

    def f_rows(self, t, x, x_delayed, u) -> list:
        """:meth:`f` on rows (see :meth:`DelaySystem.f_rows`); zero coefficients dropped."""
        terms = list(zip(self._terms, (x, u, x_delayed)))
        rows = []
        for i in range(self.state_dim):
            acc = x[0] * 0.0  # a zero of the rows' kind (tensor or symbol)
            for mat, vec in terms:
                for j, a in enumerate(mat[i]):
                    if a != 0.0:
                        acc = acc + a * vec[j]
            rows.append(acc)
        return rows

    def input_matrix(self, t: float, x: Tensor) -> Tensor:
        return self.B.expand(x.shape[0], *self.B.shape)


class VamvoudakisLewis2010(DelaySystem):
    r"""The nonlinear benchmark of Vamvoudakis & Lewis (Automatica 2010), SPEC section 9.

    .. math::
        x_1' = -x_1 + x_2, \qquad
        x_2' = -\tfrac12 x_1 - \tfrac12 x_2 \big(1 - (\cos 2x_1 + 2)^2\big) + (\cos 2x_1 + 2) u

    With ``Q = I``, ``R = 1`` and no discount, ``V*(x) = x_1^2/2 + x_2^2`` and
    ``u* = -(cos 2x_1 + 2) x_2``: with the basis ``[x1^2, x1 x2, x2^2]`` the optimal
    weights are ``[0.5, 0, 1]``.  Dimensionless; undelayed.
    """

    def __init__(self) -> None:
        super().__init__(state_dim=2, input_dim=1, delay=0.0)

    def _g(self, x: Tensor) -> Tensor:
        return torch.cos(2 * x[:, 0]) + 2

    def f(self, t: float, x: Tensor, x_delayed: Tensor, u: Tensor) -> Tensor:
        return torch.stack(self.f_rows(t, x.unbind(-1), x_delayed.unbind(-1), u.unbind(-1)), -1)

    def f_rows(self, t, x, x_delayed, u) -> list:
        """The two rates on rows (see :meth:`DelaySystem.f_rows`)."""
        x1, x2 = x
        g = math_of(x1).cos(2 * x1) + 2
        return [-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - g * g) + g * u[0]]

    def input_matrix(self, t: float, x: Tensor) -> Tensor:
        g = self._g(x)
        return torch.stack((torch.zeros_like(g), g), dim=-1).unsqueeze(-1)

    @staticmethod
    def optimal_weights() -> list[float]:
        return [0.5, 0.0, 1.0]
