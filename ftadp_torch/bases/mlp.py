"""An MLP's last hidden layer as the basis, with its closed-form products."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from .base import BASES, Basis

_ACTIVATIONS = {
    # name: (f, f' written in terms of x and y = f(x))
    "tanh": (torch.tanh, lambda x, y: 1 - y * y),
    "sigmoid": (torch.sigmoid, lambda x, y: y * (1 - y)),
    "softplus": (nn.functional.softplus, lambda x, y: torch.sigmoid(x)),
}


@BASES.register("mlp")
class MLPBasis(Basis):
    """An MLP whose last hidden layer is the feature vector: ``l = hidden[-1]``.

    Hidden weights are drawn once (seeded, scaled by ``1/sqrt(fan_in)``) and fixed by
    default; with ``trainable=True`` they are ``nn.Parameter`` s that the controller trains
    with a standard torch optimizer on the Bellman loss (they are then shared by all B
    learners of a batch).  The Jacobian is analytic (chain rule through the layers).
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int] = (32,),
        activation: str = "tanh",
        trainable: bool = False,
        scale: float = 1.0,
        seed: int = 0,
    ):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        if not (math.isfinite(float(scale)) and float(scale) > 0):
            raise ValueError(f"scale must be a finite number > 0, got {scale}")
        if not hidden or any(int(h) < 1 for h in hidden):
            raise ValueError(f"hidden must be a non-empty list of positive widths, got {hidden}")
        gen = torch.Generator().manual_seed(int(seed))
        self.act, self.dact = _ACTIVATIONS[activation]
        self.in_features = int(in_features)
        self.n_features = int(hidden[-1])
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        fan_in = self.in_features
        for h in hidden:
            W = torch.randn(int(h), fan_in, generator=gen, dtype=torch.float64)
            W *= float(scale) / math.sqrt(fan_in)
            b = torch.randn(int(h), generator=gen, dtype=torch.float64) * 0.1
            self.weights.append(nn.Parameter(W, requires_grad=trainable))
            self.biases.append(nn.Parameter(b, requires_grad=trainable))
            fan_in = int(h)

    def forward(self, G: Tensor) -> Tensor:
        y = G
        for W, b in zip(self.weights, self.biases):
            y = self.act(y @ W.T + b)
        return y

    def features_and_jacobian(self, G: Tensor) -> tuple[Tensor, Tensor]:
        y, J = G, None
        for W, b in zip(self.weights, self.biases):
            pre = y @ W.T + b
            y = self.act(pre)
            local = self.dact(pre, y).unsqueeze(-1) * W  # [B, h, fan_in]
            J = local if J is None else local @ J
        return y, J

    def plan(self, zpos: Sequence[int], dtype: torch.dtype, device) -> tuple:
        z = torch.tensor(list(zpos), dtype=torch.long, device=device)
        return (z,)

    def products(
        self, g: Tensor, plan: tuple, robots: int = 0
    ) -> tuple[Tensor, Callable, Callable]:
        """Closed forms by the chain rule through the layers: with ``D_k`` the
        activation's derivative at layer ``k`` and ``W_1z`` the first layer's z columns,
        ``J_z v = D_K W_K ... D_1 W_1z v`` (forward) and ``J_z^T w = W_1z^T D_1 W_2^T ...
        D_K w`` (backward).

        ``robots=-1``: the robots-innermost form of the rows step, ``g [d, B]`` -> ``phi
        [l, B]``, ``vjp(w [l, B]) [n, B]``, ``jvp(v [n, B]) [l, B]`` (each layer ``W y``
        with the robots as the columns)."""
        (z,) = plan
        Ws, rows = list(self.weights), robots != 0
        lin = (lambda W, y: W @ y) if rows else (lambda W, y: y @ W.T)  # noqa: E731
        # (rows: W^T y as (y^T W)^T: a view of a weight read in a compiled loop's body
        # is lifted as a second input aliasing the weight, which torch.while_loop refuses)
        lin_T = (lambda W, y: (y.T @ W).T) if rows else (lambda W, y: y @ W)  # noqa: E731
        y, ds = g, []
        for W, b in zip(Ws, self.biases):
            pre = lin(W, y) + (b.unsqueeze(-1) if rows else b)
            y = self.act(pre)
            ds.append(self.dact(pre, y))
        W1z = Ws[0].index_select(-1, z)  # [h_1, n]

        def jvp(v: Tensor) -> Tensor:
            t = ds[0] * lin(W1z, v)
            for W, d in zip(Ws[1:], ds[1:]):
                t = d * lin(W, t)
            return t

        def vjp(w: Tensor) -> Tensor:
            delta = w * ds[-1]
            for W, d in zip(reversed(Ws[1:]), reversed(ds[:-1])):
                delta = lin_T(W, delta) * d
            return lin_T(W1z, delta)

        return y, vjp, jvp
