"""The polynomial basis of (48): monomials of Gamma, the quadratic one in closed form."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from ..systems.base import rowsum, small_matmul
from .base import BASES, Basis


@BASES.register("polynomial")
class PolynomialBasis(Basis):
    r"""All monomials of ``Gamma`` with total degree in ``[min_degree, degree]``.

    Within a degree the monomials are ``Gamma_i Gamma_j ...`` with ``i <= j <= ...`` in
    lexicographic order (SPEC section 9): for degree 2 on ``d`` inputs,
    ``x1^2, x1 x2, ..., x1 xd, x2^2, ..., xd^2`` (``l = d (d + 1) / 2``), so the weights
    map to a symmetric matrix ``P`` with ``w^T phi = x^T P x`` as
    ``P_ii = w_ii``, ``P_ij = w_ij / 2`` (see :meth:`weights_to_matrix`).

    ``required`` (input positions): only the monomials with at least one factor among
    them, in the same order (the config's ``z_factor: true`` gives the positions of
    ``z``: the monomials whose z-gradient is not identically zero, the only ones that
    move the control (62); the others, functions of ``x_d`` and the delayed blocks
    alone, are nearly constant along a run, and in a critic they let the least squares
    trade the value's level for the transient's fit).

    ``level`` (beyond the paper, whose (48) has the monomials alone; default off): the
    constant ``1`` as a first feature (the config's ``level: true``), the value's level.
    Its gradient is zero, so it moves no input; in a critic it holds the cost-to-go of
    tracking itself (of the torque that holds the reference, a function of ``x_d`` that
    varies little along a run), which without it the least squares spread over the
    other monomials.
    """

    def __init__(
        self,
        in_features: int,
        degree: int = 2,
        min_degree: int | None = None,
        required: Sequence[int] | None = None,
        level: bool = False,
    ):
        super().__init__()
        min_degree = degree if min_degree is None else min_degree
        if degree < 1:
            raise ValueError(f"degree must be >= 1, got {degree}")
        if not (1 <= min_degree <= degree):
            raise ValueError(f"min_degree must be in [1, degree = {degree}], got {min_degree}")
        if in_features < 1:
            raise ValueError(f"in_features must be >= 1, got {in_features}")
        req = None if required is None else {int(i) for i in required}
        if req is not None and (not req or not all(0 <= i < in_features for i in req)):
            raise ValueError(
                f"required must be input positions in [0, {in_features}), got {required}"
            )

        def keep(c: tuple) -> bool:
            return req is None or not c or any(i in req for i in c)

        self.required = None if req is None else sorted(req)
        self.in_features, self.degree, self.min_degree = (
            int(in_features),
            int(degree),
            int(min_degree),
        )
        self.level = bool(level)
        self.groups: list[tuple[int, Tensor]] = []
        offset = 0
        for k in ([0] if level else []) + list(range(min_degree, degree + 1)):
            combos = [
                c for c in itertools.combinations_with_replacement(range(in_features), k) if keep(c)
            ]
            if not combos:
                continue
            idx = torch.tensor(combos, dtype=torch.long)
            self.register_buffer(f"idx{k}", idx, persistent=False)
            self.groups.append((k, offset))
            offset += len(combos)
        self.n_features = offset
        self.monomials = [()] * self.level + [
            c
            for k in range(min_degree, degree + 1)
            for c in itertools.combinations_with_replacement(range(in_features), k)
            if keep(c)
        ]

    @property
    def quadratic(self) -> bool:
        """The quadratic monomials alone (degree 2, no level): the closed forms apply."""
        return self.degree == self.min_degree == 2 and not self.level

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
        if not self.quadratic:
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
        if not self.quadratic:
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
        if not self.quadratic:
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
        """The inverse of :meth:`weights_to_matrix` for a symmetric ``P [..., d, d]``:
        ``[..., l]`` weights with ``w^T phi(x) = x^T P x``.  In a basis with monomials of
        other degrees too (``min_degree <= 2 <= degree``) those get zero weights.  With
        ``required``, a ``P`` with an entry on a quadratic monomial the basis lacks has
        no such weights: an error, not a silently different form."""
        if self.required is not None:
            kept = {mn for mn in self.monomials if len(mn) == 2}
            d = P.shape[-1]
            lost = [(a, b) for a in range(d) for b in range(a, d) if (a, b) not in kept]
            if any(bool((P[..., a, b] != 0).any()) for a, b in lost):
                raise ValueError(
                    "P has entries on quadratic monomials without a required factor "
                    f"(positions {self.required}): this basis cannot hold x^T P x"
                )
        zero = P.new_zeros(P.shape[:-2])
        return torch.stack(
            [
                (P[..., mn[0], mn[1]] * (1 if mn[0] == mn[1] else 2)) if len(mn) == 2 else zero
                for mn in self.monomials
            ],
            dim=-1,
        )
