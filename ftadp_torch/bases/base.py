"""The basis protocol: features, their Jacobian and the two products the step needs;
the registry of bases by name."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from ..registry import Registry

BASES: Registry[type[Basis]] = Registry("basis")


class Basis(nn.Module):
    """A fixed (or slowly trained) feature map ``phi(Gamma)``.

    ``forward(G [B, d]) -> [B, l]`` and ``jacobian(G) -> [B, l, d]``;
    ``features_and_jacobian`` returns both at the cost of one pass.
    """

    in_features: int
    n_features: int

    def jacobian(self, G: Tensor) -> Tensor:
        return self.features_and_jacobian(G)[1]

    def features_and_jacobian(self, G: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    # ------------------------------------------------ the products the step needs
    # The control (62), the actor's gradient (67) and the probing correction read the
    # z-block ``J_z = d phi / d z`` ``[B, l, n]`` of the Jacobian only through two
    # products, ``J_z^T w`` (``grad_z (w^T phi)``) and ``J_z v``; a basis gives them in
    # closed form, without the ``[B, l, d]`` Jacobian.  ``zpos``: where z sits among the
    # basis inputs.  A plan holds the constant tensors, made once per run.
    def plan(self, zpos: Sequence[int], dtype: torch.dtype, device) -> tuple:
        """The constants of :meth:`products` for the z positions ``zpos`` (made once)."""
        return (torch.tensor(list(zpos), dtype=torch.long, device=device),)

    def products(self, g: Tensor, plan: tuple) -> tuple[Tensor, Callable, Callable]:
        """``(phi [..., l], vjp, jvp)`` at the inputs ``g [..., d]``: ``vjp(w [..., l]) =
        J_z^T w [..., n]`` and ``jvp(v [..., n]) = J_z v [..., l]`` (``w`` and ``v`` may
        carry more leading axes: the critic's and actor's weights stacked, say).  This
        default forms the Jacobian (:meth:`features_and_jacobian`); the bases below
        override it with their closed forms."""
        (zidx,) = plan
        phi, J = self.features_and_jacobian(g)
        Jz = J.index_select(-1, zidx)  # [..., l, n]
        return (
            phi,
            lambda w: (w.unsqueeze(-2) @ Jz).squeeze(-2),
            lambda v: (Jz @ v.unsqueeze(-1)).squeeze(-1),
        )
