"""The checkpointed state of :class:`~ftadp_torch.controller.FTADPController` beyond its
weights: the rings, the step count and the replay stack (a mixin of the controller)."""

from __future__ import annotations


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
