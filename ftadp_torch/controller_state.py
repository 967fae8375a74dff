"""What :class:`~ftadp_torch.controller.FTADPController` gives besides its step (mixins of
the controller): its checkpointed state beyond the weights (the rings, the step count,
the replay stack) and its diagnostics (the Lyapunov-Krasovskii term (70), the parts of
(69), the actor's input at recorded points)."""

from __future__ import annotations

import torch
from torch import Tensor

from .control import sig


class BuffersState:
    """``buffers_state()`` / ``load_buffers_state(state)``: what a checkpoint keeps of the
    controller's buffers, and its restoration into a controller of the same run."""

    def buffers_state(self) -> dict:
        return {
            "q": None if self.q_buf is None else self.q_buf.state_dict(),
            "count": self.count,
            "psi": self.psi_buf.state_dict(),
            "gamma": self.gamma_buf.state_dict(),
            "r": self.r_buf.state_dict(),
            "replay": None
            if not self.replay_size
            else {
                "gamma": self.rp_gamma.clone(),
                "u": self.rp_u.clone(),
                "norm": self.rp_norm.clone(),
                "phi": self.rp_phi.clone(),
                "target": self.rp_target.clone(),
                "ls": tuple(t.clone() for t in self.rp_ls),
                "count": self.rp_count,
                "spans": self.rp_spans.clone(),
                "rank": self.rp_rank.clone(),
                "u_buf": self.u_buf.state_dict(),
            },
        }

    def load_buffers_state(self, state: dict) -> None:
        self.count = int(state["count"])
        self.psi_buf.load_state_dict(state["psi"])
        self.gamma_buf.load_state_dict(state["gamma"])
        self.r_buf.load_state_dict(state["r"])
        rp = state["replay"]
        if rp is not None:
            for key in ("gamma", "u", "norm", "phi", "target"):
                setattr(self, f"rp_{key}", rp[key].to(self.R.device))
            self.rp_count = int(rp["count"])
            self.rp_spans = rp["spans"].to(self.R.device)
            self.rp_rank = rp["rank"].to(self.R.device)
            self.rp_ls = tuple(t.to(self.R.device) for t in rp["ls"])
            self.u_buf.load_state_dict(rp["u_buf"])
        if self.q_buf is not None:
            self.q_buf.load_state_dict(state["q"])


class Diagnostics:
    """The controller's diagnostics (a mixin: it reads the controller's buffers)."""

    def lkf(self) -> Tensor:
        r"""The Lyapunov-Krasovskii term (70): ``L2 = sum_theta dpsi^T Q3 dpsi``,
        ``dpsi_theta = psi(t - (theta-1) Dt) - psi(t - theta Dt)``, ``Dt = t1hat / n_LKF``;
        ``[B]`` (zero without a delay estimate)."""
        t = self.psi_buf.t_newest
        if self.delay_estimate == 0 or self.psi_buf.count == 0:
            return torch.zeros(self.batch, dtype=self.R.dtype, device=self.R.device)
        step = self.delay_estimate / self.n_lkf
        pts = [self.psi_buf(t - k * step) for k in range(self.n_lkf + 1)]
        return sum(((pts[k] - pts[k + 1]) ** 2).sum(-1) for k in range(self.n_lkf)) * self.Q3

    def actor_input(
        self, G: Tensor, w_a: Tensor, t: float | None = None, Jz: Tensor | None = None
    ) -> Tensor:
        """The actor's input (62) ``mu = -eps tanh(A(w_a))`` at Gamma points ``G [K, 4n]``
        with one weight row per point ``w_a [K, l]``; ``[K, m]``.  The same
        :meth:`preactivation` as the step; the input matrix at the points' states and
        the time ``t`` (s; default the newest recorded).  ``Jz``: the actor's ``d phi /
        d z`` ``[K, l, n]`` at ``G`` where the caller has it (else formed here)."""
        n = self.n
        z = G[:, :n]
        Xi = self.Xi_const
        if Xi is None:
            t = self.psi_buf.t_newest if t is None else t
            Xi = self._xi(self.nominal.input_matrix(t, z + G[:, n : 2 * n]))
        if Jz is None:
            Jz = self.actor.z_jacobian(self.actor.features_and_jacobian(G)[1])
        grad = torch.bmm(w_a.unsqueeze(1), Jz).squeeze(1)
        A = self.preactivation(Xi, grad, sig(z, 2 * self.b - 1) * self.l1)
        return torch.tanh(A) * (-self.eps)

    def diagnostics(self) -> dict[str, Tensor]:
        """The computable parts of (69): ``L_hat_1``, ``L2`` (70), ``|w_a - w_c|^2/alpha_a``
        (the last only where actor and critic weigh the same features: with a separate
        actor basis the difference of the weights has no meaning)."""
        out = {"L1_hat": self.last.get("value"), "L2": self.lkf()}
        if self.alpha_a > 0 and self.share_basis:
            dw = self.actor.weight - self.critic.weight
            out["L4"] = (dw * dw).sum(-1) / self.alpha_a
        return out
