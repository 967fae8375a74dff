r"""Activation bases ``phi : R^d -> R^l`` of the critic and actor, eq. (44), with their
Jacobians ``d phi / d Gamma`` (``[B, l, d]``) used by the control (62) and the law (68)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from .registry import Registry
from .systems.base import rowsum, small_matmul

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


@BASES.register("polynomial")
class PolynomialBasis(Basis):
    r"""All monomials of ``Gamma`` with total degree in ``[min_degree, degree]``.

    Within a degree the monomials are ``Gamma_i Gamma_j ...`` with ``i <= j <= ...`` in
    lexicographic order (SPEC section 9): for degree 2 on ``d`` inputs,
    ``x1^2, x1 x2, ..., x1 xd, x2^2, ..., xd^2`` (``l = d (d + 1) / 2``), so the weights
    map to a symmetric matrix ``P`` with ``w^T phi = x^T P x`` as
    ``P_ii = w_ii``, ``P_ij = w_ij / 2`` (see :meth:`weights_to_matrix`).
    """

    def __init__(self, in_features: int, degree: int = 2, min_degree: int | None = None):
        super().__init__()
        min_degree = degree if min_degree is None else min_degree
        if not (1 <= min_degree <= degree):
            raise ValueError(f"need 1 <= min_degree <= degree, got {min_degree}, {degree}")
        if in_features < 1:
            raise ValueError(f"in_features must be >= 1, got {in_features}")
        self.in_features, self.degree, self.min_degree = (
            int(in_features),
            int(degree),
            int(min_degree),
        )
        self.groups: list[tuple[int, Tensor]] = []
        offset = 0
        for k in range(min_degree, degree + 1):
            combos = list(itertools.combinations_with_replacement(range(in_features), k))
            idx = torch.tensor(combos, dtype=torch.long)
            self.register_buffer(f"idx{k}", idx, persistent=False)
            self.groups.append((k, offset))
            offset += len(combos)
        self.n_features = offset
        self.monomials = [
            c
            for k in range(min_degree, degree + 1)
            for c in itertools.combinations_with_replacement(range(in_features), k)
        ]

    def forward(self, G: Tensor) -> Tensor:
        parts = [G[:, getattr(self, f"idx{k}")].prod(-1) for k, _ in self.groups]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def features_and_jacobian(self, G: Tensor) -> tuple[Tensor, Tensor]:
        B, d = G.shape
        J = G.new_zeros(B, self.n_features, d)
        feats = []
        for k, offset in self.groups:
            idx = getattr(self, f"idx{k}")  # [l_k, k]
            sel = G[:, idx]  # [B, l_k, k]
            feats.append(sel.prod(-1))
            block = J[:, offset : offset + idx.shape[0]]
            for p in range(k):
                if k == 1:
                    others = torch.ones_like(sel[..., 0])
                else:
                    keep = [q for q in range(k) if q != p]
                    others = sel[..., keep].prod(-1)
                block.scatter_add_(2, idx[:, p].expand(B, -1).unsqueeze(-1), others.unsqueeze(-1))
        phi = feats[0] if len(feats) == 1 else torch.cat(feats, dim=-1)
        return phi, J

    def plan(
        self, zpos: Sequence[int], dtype: torch.dtype, device, cols: Sequence[int] | None = None
    ) -> tuple:
        """The constants of :meth:`products`.  ``cols``: the columns of a wider input that
        hold the basis's inputs (the critic's selection from Gamma), folded into the
        factors' indices so that :meth:`products` reads the wider input directly."""
        if not self.degree == self.min_degree == 2:
            if cols is not None:
                raise ValueError("a plan with cols needs the quadratic basis (degree 2)")
            return super().plan(zpos, dtype, device)
        a, b = self.idx2[:, 0].tolist(), self.idx2[:, 1].tolist()
        z = list(zpos)
        # the monomials whose first (second) factor is z_i, for each i (the rows' sums)
        ja = [[j for j, aj in enumerate(a) if aj == zi] for zi in z]
        jb = [[j for j, bj in enumerate(b) if bj == zi] for zi in z]
        Sa = torch.tensor([[float(aj == zi) for zi in z] for aj in a], dtype=dtype, device=device)
        Sb = torch.tensor([[float(bj == zi) for zi in z] for bj in b], dtype=dtype, device=device)
        if cols is not None:  # the factors' columns in the wider input
            cols = [int(c) for c in cols]
            a, b = [cols[i] for i in a], [cols[i] for i in b]
        ia = torch.tensor(a, dtype=torch.long, device=device)
        ib = torch.tensor(b, dtype=torch.long, device=device)
        rows = (a, b, ja, jb)  # Python lists: static rows of a compiled graph
        return (ia, ib, Sa, Sb, Sa.T.contiguous(), Sb.T.contiguous(), rows)

    def products(
        self, g: Tensor, plan: tuple, robots: int = 0
    ) -> tuple[Tensor, Callable, Callable]:
        """The quadratic basis's closed forms from the two factors of each monomial,
        ``phi_j = g_{a_j} g_{b_j}`` (48): with ``Pa_j = g_{b_j}`` (``d phi_j / d g_{a_j}``)
        and ``Pb_j = g_{a_j}``, ``J_z^T w = (w Pa) S_a + (w Pb) S_b`` and ``J_z v = Pa
        (S_a v) + Pb (S_b v)`` (``S_a [l, n]``: one where ``a_j`` is ``z_i``).  Other
        degrees: the Jacobian.

        ``robots=-1``: the robots-innermost form of the rows step, ``g [d, B]`` ->
        ``phi [l, B]``, ``vjp(w [l, B]) [n, B]`` as sums of rows over each ``z_i``'s
        monomials (static indices: one pointwise loop over the robots where compiled),
        ``jvp(v [n, B]) [l, B]`` by :func:`~ftadp_torch.systems.base.small_matmul`."""
        if not self.degree == self.min_degree == 2:
            if robots != 0:
                raise ValueError("the robots-innermost products need the quadratic basis")
            return super().products(g, plan)
        ia, ib, Sa, Sb, SaT, SbT, (a, b, ja, jb) = plan
        if robots == 0:
            Pa, Pb = g.index_select(-1, ib), g.index_select(-1, ia)
            return (
                Pb * Pa,
                lambda w: (w * Pa) @ Sa + (w * Pb) @ Sb,
                lambda v: Pa * (v @ SaT) + Pb * (v @ SbT),
            )
        rows = g.unbind(0)
        Pa_r, Pb_r = [rows[j] for j in b], [rows[j] for j in a]
        Pa, Pb = g.index_select(0, ib), g.index_select(0, ia)  # the same, [l, B]

        def vjp(w: Tensor) -> Tensor:
            wr = w.unbind(0)
            return torch.stack(
                [
                    rowsum([wr[j] * Pa_r[j] for j in ja[i]])
                    + rowsum([wr[j] * Pb_r[j] for j in jb[i]])
                    for i in range(len(ja))
                ]
            )

        return (
            Pa * Pb,
            vjp,
            lambda v: Pa * small_matmul(v, SaT, 0) + Pb * small_matmul(v, SbT, 0),
        )

    def weights_to_matrix(self, w: Tensor) -> Tensor:
        """``[..., l] -> [..., d, d]`` symmetric P with ``w^T phi(x) = x^T P x`` (degree 2 only)."""
        if not (self.degree == self.min_degree == 2):
            raise ValueError("weights_to_matrix needs a purely quadratic basis (degree 2)")
        d = self.in_features
        P = w.new_zeros(*w.shape[:-1], d, d)
        for j, (a, b) in enumerate(self.monomials):
            if a == b:
                P[..., a, a] = w[..., j]
            else:
                P[..., a, b] = w[..., j] / 2
                P[..., b, a] = w[..., j] / 2
        return P

    def matrix_to_weights(self, P: Tensor) -> Tensor:
        """The inverse of :meth:`weights_to_matrix` for a symmetric ``P``."""
        return torch.stack([P[..., a, b] * (1 if a == b else 2) for a, b in self.monomials], dim=-1)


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
        if isinstance(centers, str):
            if centers == "grid":
                if per_dim**d > 100_000:
                    raise ValueError(f"a grid of {per_dim}^{d} centres is too large; sample them")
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
        if not bool((sigma > 0).all()):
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

    def products(self, g: Tensor, plan: tuple) -> tuple[Tensor, Callable, Callable]:
        """Closed forms: ``J_z = -(phi inv_var) (g_z - c_z)`` per centre, so with ``a =
        phi inv_var``, ``J_z^T w = -(g_z sum_j w_j a_j - (w a) c_z)`` and ``J_z v =
        -a (g_z . v - c_z v)`` (``c_z [l, n]``: the centres' z coordinates)."""
        z, cz, czT = plan
        phi = self(g)
        a = phi * self.inv_var
        gz = g.index_select(-1, z)
        return (
            phi,
            lambda w: (w * a) @ cz - gz * (w * a).sum(-1, keepdim=True),
            lambda v: a * (v @ czT - (gz * v).sum(-1, keepdim=True)),
        )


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

    def products(self, g: Tensor, plan: tuple) -> tuple[Tensor, Callable, Callable]:
        """Closed forms by the chain rule through the layers: with ``D_k`` the
        activation's derivative at layer ``k`` and ``W_1z`` the first layer's z columns,
        ``J_z v = D_K W_K ... D_1 W_1z v`` (forward) and ``J_z^T w = W_1z^T D_1 W_2^T ...
        D_K w`` (backward)."""
        (z,) = plan
        Ws = list(self.weights)
        y, ds = g, []
        for W, b in zip(Ws, self.biases):
            pre = y @ W.T + b
            y = self.act(pre)
            ds.append(self.dact(pre, y))
        W1z = Ws[0].index_select(-1, z)  # [h_1, n]

        def jvp(v: Tensor) -> Tensor:
            t = ds[0] * (v @ W1z.T)
            for W, d in zip(Ws[1:], ds[1:]):
                t = d * (t @ W.T)
            return t

        def vjp(w: Tensor) -> Tensor:
            delta = w * ds[-1]
            for W, d in zip(reversed(Ws[1:]), reversed(ds[:-1])):
                delta = (delta @ W) * d
            return delta @ W1z

        return y, vjp, jvp


def make_basis(name: str, in_features: int, **kwargs) -> Basis:
    """A basis from the registry by name."""
    return BASES[name](in_features, **kwargs)
