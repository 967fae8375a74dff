r"""Critic and actor: a basis and a weight vector per learner, eqs. (44)-(48) and (62).

``Gamma = [z, x_d, z(t - t1hat), x_d(t - t1hat)]`` (``[B, 4n]``, SPEC section 3).  A
network reads the blocks of Gamma named in ``inputs`` (its basis sees only those
columns); its weights are ``[B, l]``: B independent learners in one tensor.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .bases import Basis

GAMMA_BLOCKS = ("z", "xd", "z_delayed", "xd_delayed")


def gamma_columns(inputs: Sequence[str], n: int) -> list[int]:
    """Columns of Gamma ``[B, 4n]`` that the blocks ``inputs`` occupy, in order."""
    cols: list[int] = []
    for name in inputs:
        if name not in GAMMA_BLOCKS:
            raise ValueError(f"unknown Gamma block {name!r}; valid: {', '.join(GAMMA_BLOCKS)}")
        start = GAMMA_BLOCKS.index(name) * n
        cols.extend(range(start, start + n))
    if len(set(cols)) != len(cols):
        raise ValueError(f"Gamma blocks repeated in {list(inputs)}")
    return cols


class _BasisNetwork(nn.Module):
    weight: nn.Parameter

    def __init__(
        self,
        basis: Basis,
        state_dim: int,
        inputs: Sequence[str] = GAMMA_BLOCKS,
        batch_size: int = 1,
        init: str | Sequence[float] = "uniform",
        init_low: float = 0.0,
        init_high: float = 1.0,
        seed: int = 0,
    ):
        super().__init__()
        inputs = tuple(inputs)
        if "z" not in inputs:
            raise ValueError(f"inputs must include 'z' (the control acts on dL/dz), got {inputs}")
        cols = gamma_columns(inputs, state_dim)
        if basis.in_features != len(cols):
            raise ValueError(
                f"basis takes {basis.in_features} inputs but the blocks {list(inputs)} have "
                f"{len(cols)}"
            )
        self.basis, self.state_dim, self.inputs = basis, int(state_dim), inputs
        self.register_buffer("cols", torch.tensor(cols, dtype=torch.long), persistent=False)
        self.select_all = cols == list(range(4 * state_dim))
        zpos = [cols.index(c) for c in range(state_dim)]  # where z sits among the inputs
        self.register_buffer("zpos", torch.tensor(zpos, dtype=torch.long), persistent=False)
        self.z_leading = zpos == list(range(state_dim))
        w = initial_weights(basis.n_features, batch_size, init, init_low, init_high, seed)
        self.weight = nn.Parameter(w, requires_grad=False)

    @property
    def n_features(self) -> int:
        return self.basis.n_features

    def select(self, G: Tensor) -> Tensor:
        """The basis input ``[B, d]`` from the full Gamma ``[B, 4n]``."""
        return G if self.select_all else G[:, self.cols]

    def features(self, G: Tensor) -> Tensor:
        return self.basis(self.select(G))

    def features_and_jacobian(self, G: Tensor) -> tuple[Tensor, Tensor]:
        """``phi [B, l]`` and ``d phi / d(selected Gamma)`` ``[B, l, d]``."""
        return self.basis.features_and_jacobian(self.select(G))

    def z_jacobian(self, J: Tensor) -> Tensor:
        """The z(t) block ``d phi / d z`` ``[B, l, n]`` of a Jacobian from
        :meth:`features_and_jacobian` (the block the input acts on, SPEC section 5)."""
        return J[..., : self.state_dim] if self.z_leading else J[..., self.zpos]

    def value(self, G: Tensor) -> Tensor:
        """``L = w^T phi(Gamma)``, eq. (48); ``[B]``."""
        return (self.weight * self.features(G)).sum(-1)

    def grad_z(self, G: Tensor, J: Tensor | None = None) -> Tensor:
        """``grad_z L = (d phi/d z)^T w``, ``[B, n]``."""
        if J is None:
            J = self.features_and_jacobian(G)[1]
        return torch.bmm(self.weight.unsqueeze(1), self.z_jacobian(J)).squeeze(1)

    def grad(self, G: Tensor) -> Tensor:
        """``dL/dGamma`` over the whole Gamma ``[B, 4n]`` (zero on unread blocks), eq. (45)."""
        J = self.features_and_jacobian(G)[1]
        g_sel = torch.bmm(self.weight.unsqueeze(1), J).squeeze(1)
        out = G.new_zeros(G.shape)
        out[:, self.cols] = g_sel
        return out


class Critic(_BasisNetwork):
    r"""The critic ``L_hat_1(Gamma) = w_c^T phi_c(Gamma)`` of (48), weights ``[B, l]``.

    :meth:`set_nuisance` (``[l]`` bools, the config's ``critic_basis.nuisance``; beyond
    the paper): features that enter the off-policy least squares
    (:mod:`~ftadp_torch.off_policy`) as nuisance regressors and not the value.  Their
    weights are held apart, in the buffer ``nuisance`` ``[B, l]`` (zero elsewhere; the
    ``weight`` zero at those features), so that the value ``w_c^T phi_c`` that the step,
    the value check and the logs read is the rest.  :meth:`fit_weight` is the two
    together, the unknowns of the solve, and :meth:`take_fit` splits a solution again:
    the solve is the one on the whole basis, bitwise (each position holds one non-zero).
    For the monomials without a factor of ``z``: they move no input (their z-gradient is
    zero) and their level along a run enters each window only through the discount
    (``1 - e^{-chi T}``), so the least squares give them what the transient's fit leaves
    over, not a value."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register_buffer("nuisance_mask", None, persistent=False)  # [l] bool
        self.register_buffer("nuisance", None)  # [B, l], in the state (a checkpoint)

    def set_nuisance(self, nuisance: Sequence[bool]) -> None:
        """Hold the features ``nuisance`` (``[l]`` bools) apart, their current weights
        moved into the buffer ``nuisance`` (so :meth:`fit_weight` is the weights as they
        were)."""
        mask = torch.tensor([bool(v) for v in nuisance], dtype=torch.bool)
        mask = mask.to(self.weight.device)
        if mask.numel() != self.n_features:
            raise ValueError(
                f"nuisance must have one entry per feature ({self.n_features}), got {mask.numel()}"
            )
        self.nuisance_mask = mask
        self.nuisance = torch.where(mask, self.weight.detach(), 0.0)
        with torch.no_grad():
            self.weight.copy_(torch.where(mask, 0.0, self.weight))

    def fit_weight(self) -> Tensor:
        """The weights of the off-policy solve ``[B, l]``: the value's and, with
        ``nuisance``, the nuisance features' (a new tensor there, else ``weight``)."""
        return self.weight if self.nuisance_mask is None else self.weight + self.nuisance

    def take_fit(self, w: Tensor) -> None:
        """Set the weights from a solution ``w`` ``[B, l]`` of the solve: the value's
        into ``weight``, the nuisance features' into ``nuisance``."""
        with torch.no_grad():
            if self.nuisance_mask is None:
                self.weight.copy_(w)
                return
            self.weight.copy_(torch.where(self.nuisance_mask, 0.0, w))
            self.nuisance.copy_(torch.where(self.nuisance_mask, w, 0.0))


class Actor(_BasisNetwork):
    r"""The actor of (62): weights ``w_a [B, l]`` on the basis ``phi_a``; it defines
    ``u_hat = -eps tanh(Xi (grad_z (w_a^T phi_a) + l1 sig(z)^{2b-1}))``."""


def initial_weights(
    l: int, batch: int, init: str | Sequence[float], low: float, high: float, seed: int
) -> Tensor:
    """Initial weights ``[B, l]``.

    ``"uniform"``: U(low, high), as the paper's ``rand(1, l)``; robot ``i`` draws from its
    own generator seeded ``seed + i``, so a batch equals the same robots run one by one.
    ``"zeros"``, or a list of ``l`` values given to every robot.
    """
    if batch < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch}")
    if isinstance(init, str):
        if init == "zeros":
            return torch.zeros(batch, l, dtype=torch.float64)
        if init != "uniform":
            raise ValueError(f"init must be 'uniform', 'zeros' or a list, got {init!r}")
        if not high >= low:
            raise ValueError(f"init_high must be >= init_low, got {low}, {high}")
        rows = []
        for i in range(batch):
            gen = torch.Generator().manual_seed(int(seed) + i)
            rows.append(low + (high - low) * torch.rand(l, generator=gen, dtype=torch.float64))
        return torch.stack(rows)
    w = torch.as_tensor(list(init), dtype=torch.float64)
    if w.numel() != l:
        raise ValueError(f"init has {w.numel()} values, the basis has {l} features")
    return w.expand(batch, l).clone()
