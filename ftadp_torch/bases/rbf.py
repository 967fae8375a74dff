"""Gaussian radial basis functions, with their closed-form products."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from .base import BASES, Basis


@BASES.register("rbf")
class RBFBasis(Basis):
    r"""Gaussian radial basis ``phi_j = exp(-|G - c_j|^2 / (2 sigma_j^2))``.

    Centres on a grid (``centers="grid"``, ``per_dim`` points per input in
    ``[low, high]``), sampled uniformly there (``centers="sample"``, ``n_centers`` of them,
    seeded), or given as an ``[l, d]`` list.  ``width`` is sigma (a scalar or one per
    centre), in the units of Gamma.
    """

    def __init__(
        self,
        in_features: int,
        centers: str | Sequence = "grid",
        per_dim: int = 3,
        n_centers: int = 32,
        low: float | Sequence[float] = -1.0,
        high: float | Sequence[float] = 1.0,
        width: float | Sequence[float] = 1.0,
        seed: int = 0,
    ):
        super().__init__()
        d = int(in_features)
        lo = torch.as_tensor(low, dtype=torch.float64).expand(d)
        hi = torch.as_tensor(high, dtype=torch.float64).expand(d)
        if not bool(torch.isfinite(lo).all()):
            raise ValueError(f"low must be finite (units of Gamma), got {low}")
        if not bool(torch.isfinite(hi).all() and (hi > lo).all()):
            raise ValueError(f"high must be finite and above low = {low}, got {high}")
        if isinstance(centers, str) and centers == "sample" and int(n_centers) < 1:
            raise ValueError(f"n_centers must be >= 1, got {n_centers}")
        if isinstance(centers, str):
            if centers == "grid":
                if per_dim**d > 100_000:
                    raise ValueError(
                        f"per_dim must give a grid of at most 100000 centres in {d} inputs, got "
                        f"{per_dim} ({per_dim}^{d} centres); sample them (centers: sample)"
                    )
                axes = [
                    torch.linspace(float(lo[i]), float(hi[i]), per_dim, dtype=torch.float64)
                    for i in range(d)
                ]
                c = torch.cartesian_prod(*axes).reshape(-1, d)
            elif centers == "sample":
                gen = torch.Generator().manual_seed(int(seed))
                c = lo + (hi - lo) * torch.rand(
                    int(n_centers), d, generator=gen, dtype=torch.float64
                )
            else:
                raise ValueError(f"centers must be 'grid', 'sample' or a list, got {centers!r}")
        else:
            c = torch.as_tensor(centers, dtype=torch.float64).reshape(-1, d)
        sigma = torch.as_tensor(width, dtype=torch.float64).expand(c.shape[0]).clone()
        if not bool((sigma > 0).all() and torch.isfinite(sigma).all()):
            raise ValueError(f"width must be > 0, got {width}")
        self.in_features, self.n_features = d, c.shape[0]
        self.register_buffer("centers", c)
        self.register_buffer("inv_var", 1.0 / sigma**2)

    def forward(self, G: Tensor) -> Tensor:
        diff = G.unsqueeze(1) - self.centers  # [B, l, d]
        return torch.exp(-0.5 * (diff * diff).sum(-1) * self.inv_var)

    def features_and_jacobian(self, G: Tensor) -> tuple[Tensor, Tensor]:
        diff = G.unsqueeze(1) - self.centers
        phi = torch.exp(-0.5 * (diff * diff).sum(-1) * self.inv_var)
        J = -(phi * self.inv_var).unsqueeze(-1) * diff
        return phi, J

    def plan(self, zpos: Sequence[int], dtype: torch.dtype, device) -> tuple:
        z = torch.tensor(list(zpos), dtype=torch.long, device=device)
        return (z, self.centers.index_select(-1, z).to(dtype), self.centers.T[z].to(dtype))

    def products(
        self, g: Tensor, plan: tuple, robots: int = 0
    ) -> tuple[Tensor, Callable, Callable]:
        """Closed forms: ``J_z = -(phi inv_var) (g_z - c_z)`` per centre, so with ``a =
        phi inv_var``, ``J_z^T w = -(g_z sum_j w_j a_j - (w a) c_z)`` and ``J_z v =
        -a (g_z . v - c_z v)`` (``c_z [l, n]``: the centres' z coordinates).

        ``robots=-1``: the robots-innermost form of the rows step, ``g [d, B]`` -> ``phi
        [l, B]``, ``vjp(w [l, B]) [n, B]``, ``jvp(v [n, B]) [l, B]`` (the same sums, the
        robots last)."""
        z, cz, czT = plan
        if robots == 0:
            phi = self(g)
            a = phi * self.inv_var
            gz = g.index_select(-1, z)
            return (
                phi,
                lambda w: (w * a) @ cz - gz * (w * a).sum(-1, keepdim=True),
                lambda v: a * (v @ czT - (gz * v).sum(-1, keepdim=True)),
            )
        diff = g.unsqueeze(0) - self.centers.to(g.dtype).unsqueeze(-1)  # [l, d, B]
        iv = self.inv_var.to(g.dtype).unsqueeze(-1)  # [l, 1]
        phi = torch.exp(-0.5 * (diff * diff).sum(1) * iv)
        a = phi * iv
        gz = g.index_select(0, z)  # [n, B]
        return (
            phi,
            lambda w: czT @ (w * a) - gz * (w * a).sum(0),
            lambda v: a * (cz @ v - (gz * v).sum(0)),
        )
