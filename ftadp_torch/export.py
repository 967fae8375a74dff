"""A trained controller as a standalone program: :func:`export` writes a ``torch.export``
archive (``.pt2``) that ``torch.export.load(path).module()`` runs with torch alone.

``ExportedController(x, x_d, psi_delayed) -> u`` evaluates the control (62) of one robot
with its actor weights frozen: ``u = -eps tanh(Xi (dphi_a/dz^T w_a + l1 sig(z)^{2b-1}))``,
``Gamma = [x - x_d, x_d, psi_delayed]``.  Shapes: ``x, x_d`` ``[B, n]``, ``psi_delayed``
``[B, 2n]`` (= ``[z, x_d]`` at ``t - t1hat``), ``u`` ``[B, m]``.  The input matrix must be
constant (it is folded into ``Xi``).  Polynomial, RBF and tanh-MLP bases are supported.
The batch size is free in the exported program (``B >= 1``); the dtype is the weights'.
"""

from pathlib import Path

import torch
from torch import Tensor, nn

from .bases import MLPBasis, PolynomialBasis, RBFBasis
from .controller import FTADPController, max_preactivation


class ExportedController(nn.Module):
    kind: int  # 0 polynomial, 1 rbf, 2 mlp

    def __init__(self, controller: FTADPController, robot: int = 0):
        super().__init__()
        if controller.Xi_const is None:
            raise ValueError("export needs a plant with a constant input matrix (Xi folded in)")
        actor, basis = controller.actor, controller.actor.basis
        dtype = actor.weight.dtype
        self.register_buffer("w", actor.weight[robot].detach().clone())
        self.register_buffer("Xi", controller.Xi_const[0].detach().clone())
        self.register_buffer("l1", controller.l1.detach().clone())
        self.register_buffer("cols", actor.cols.clone())
        self.register_buffer("zpos", actor.zpos.clone())
        self.zpos_l: list[int] = [int(i) for i in actor.zpos]  # static columns of z in Gamma
        self.p = float(2 * controller.b - 1)
        self.eps = float(controller.eps)
        self.a_max = float(max_preactivation(dtype))
        self.n = int(controller.n)
        empty = torch.zeros(0, dtype=dtype)
        self.register_buffer("E", empty)  # polynomial exponents [l, d]
        self.register_buffer("centers", empty)
        self.register_buffer("inv_var", empty)
        self.Ws = nn.ParameterList()
        self.bs = nn.ParameterList()
        if isinstance(basis, PolynomialBasis):
            self.kind = 0
            E = torch.zeros(basis.n_features, basis.in_features, dtype=dtype)
            for j, mono in enumerate(basis.monomials):
                for i in mono:
                    E[j, i] += 1
            self.E = E
        elif isinstance(basis, RBFBasis):
            self.kind = 1
            self.centers, self.inv_var = basis.centers.clone(), basis.inv_var.clone()
        elif isinstance(basis, MLPBasis) and basis.act is torch.tanh:
            self.kind = 2
            for W, b in zip(basis.weights, basis.biases):
                self.Ws.append(nn.Parameter(W.detach().clone(), requires_grad=False))
                self.bs.append(nn.Parameter(b.detach().clone(), requires_grad=False))
        else:
            raise ValueError(f"cannot export a {type(basis).__name__}")

    def jacobian_z(self, G: Tensor) -> Tensor:
        """``d phi / d z`` ``[B, l, n]`` at the selected Gamma ``[B, d]``."""
        if self.kind == 0:
            Gp = G.unsqueeze(1) ** self.E  # [B, l, d]
            cols = []
            for i in self.zpos_l:
                e = self.E[:, i]
                base = G[:, i].unsqueeze(1)
                safe = torch.where(
                    e > 0, base ** (e - 1).clamp(min=0.0), torch.zeros_like(Gp[..., i])
                )
                others = torch.cat((Gp[..., :i], Gp[..., i + 1 :]), dim=-1).prod(-1)
                cols.append(e * safe * others)
            return torch.stack(cols, dim=-1)
        if self.kind == 1:
            diff = G.unsqueeze(1) - self.centers
            phi = torch.exp(-0.5 * (diff * diff).sum(-1) * self.inv_var)
            J = -(phi * self.inv_var).unsqueeze(-1) * diff
            return J.index_select(2, self.zpos)
        y = G
        J = torch.zeros(0)
        first = True
        for W, b in zip(self.Ws, self.bs):
            y = torch.tanh(y @ W.t() + b)
            local = (1 - y * y).unsqueeze(-1) * W
            J = local if first else local @ J
            first = False
        return J.index_select(2, self.zpos)

    def forward(self, x: Tensor, x_d: Tensor, psi_delayed: Tensor) -> Tensor:
        z = x - x_d
        G = torch.cat((z, x_d, psi_delayed), dim=-1)[:, self.cols]
        grad_z = torch.matmul(self.w, self.jacobian_z(G))  # [B, n]
        a = z.abs()
        nz = a > 0
        ft = torch.where(
            nz,
            torch.sign(z) * torch.where(nz, a, torch.ones_like(a)) ** self.p,
            torch.zeros_like(z),
        )
        if self.p == 1.0:
            ft = z
        A = (grad_z + ft * self.l1) @ self.Xi.t()
        return -self.eps * torch.tanh(A.clamp(-self.a_max, self.a_max))


def export(
    controller: FTADPController, path: str | Path | None = None, robot: int = 0
) -> torch.export.ExportedProgram:
    """Export robot ``robot``'s control law (62) as a ``torch.export`` program with a free
    batch dimension; save it to ``path`` if given (``torch.export.save``: a ``.pt2``
    archive that ``torch.export.load(path).module()`` reads back with no dependency on
    this package).  Returns the program; ``.module()`` is the callable
    ``(x [B, n], x_d [B, n], psi_delayed [B, 2n]) -> u [B, m]``."""
    module = ExportedController(controller, robot).eval()
    n = module.n
    like = module.w
    example = (like.new_zeros(2, n), like.new_zeros(2, n), like.new_zeros(2, 2 * n))
    # (a finite bound: with none, torch before 2.7 guards the batch against int64's
    # largest value and refuses the dimension as not free)
    batch = torch.export.Dim("batch", min=1, max=2**31 - 1)
    program = torch.export.export(
        module, example, dynamic_shapes=({0: batch}, {0: batch}, {0: batch})
    )
    if path is not None:
        torch.export.save(program, str(path))
    return program
