"""A trained controller as a standalone program: :func:`export` writes a ``torch.export``
archive (``.pt2``) that ``torch.export.load(path).module()`` runs with torch alone.

``ExportedController(x, x_d, psi_delayed) -> u`` evaluates the control (62) of one robot
with its actor weights frozen: ``u = -eps tanh(Xi (dphi_a/dz^T w_a + l1 sig(z)^{2b-1}))``,
``Gamma = [x - x_d, x_d, psi_delayed]``.  Shapes: ``x, x_d`` ``[B, n]``, ``psi_delayed``
``[B, 2n]`` (= ``[z, x_d]`` at ``t - t1hat``), ``u`` ``[B, m]``.  The input matrix must be
constant (it is folded into ``Xi``).  The law is the step's own: the actor basis's
closed-form ``J_z^T w`` (:meth:`~ftadp_torch.bases.Basis.products`, any of the three
bases) and the controller's :func:`~ftadp_torch.controller.preactivation`, traced.  The
batch size is free in the exported program (``B >= 1``); the dtype is the weights'.
"""

import copy
from pathlib import Path

import torch
from torch import Tensor, nn

from .control import max_preactivation, preactivation, sig
from .controller import FTADPController


class ExportedController(nn.Module):
    def __init__(self, controller: FTADPController, robot: int = 0):
        super().__init__()
        if controller.Xi_const is None:
            raise ValueError("export needs a plant with a constant input matrix (Xi folded in)")
        actor = controller.actor
        dtype = actor.weight.dtype
        self.basis = copy.deepcopy(actor.basis).requires_grad_(False)  # frozen
        self.register_buffer("w", actor.weight[robot].detach().clone())
        self.register_buffer("Xi", controller.Xi_const.detach().clone())  # [1, m, n]
        self.register_buffer("l1", controller.l1.detach().clone())
        self.register_buffer("cols", actor.cols.clone())
        plan = actor.basis.plan(actor.zpos.tolist(), dtype, actor.weight.device)
        # the plan's tensors as buffers (they follow .to()), its static indices as they are
        self.plan_static = {i: v for i, v in enumerate(plan) if not isinstance(v, Tensor)}
        self.n_plan = len(plan)
        for i, t in enumerate(plan):
            if isinstance(t, Tensor):
                self.register_buffer(f"plan{i}", t.clone())
        self.p = float(2 * controller.b - 1)
        self.eps = float(controller.eps)
        self.a_max = float(max_preactivation(dtype))
        self.n = int(controller.n)

    def forward(self, x: Tensor, x_d: Tensor, psi_delayed: Tensor) -> Tensor:
        z = x - x_d
        G = torch.cat((z, x_d, psi_delayed), dim=-1).index_select(-1, self.cols)
        plan = tuple(
            self.plan_static[i] if i in self.plan_static else getattr(self, f"plan{i}")
            for i in range(self.n_plan)
        )
        _, vjp, _ = self.basis.products(G, plan)
        A = preactivation(
            self.Xi, vjp(self.w.expand(G.shape[0], -1)), sig(z, self.p) * self.l1, self.a_max
        )
        return torch.tanh(A) * (-self.eps)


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
