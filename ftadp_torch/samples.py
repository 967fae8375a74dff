"""The decimated trajectory of a run: what it keeps every ``every`` steps.

:class:`Recorder` holds, on the run's device, slot ``k`` for the step count ``k * every``
(slot 0 is the initial state): the tracking error norm ``|y - y_d|`` of every robot and
the full detail (state, input, weights) of the first ``R`` robots.  The memory is
``(K + 1) (B + R (N + m + l_c + l_a) + n + 1)`` numbers for ``K = steps // every + 1``
slots and one scratch row: linear in the run length only through the decimated
samples.  The trainer writes a slot with :meth:`Recorder.record` after the step that
ends on it, or lets :class:`~ftadp_torch.fused.FusedLoop` write the slots inside its
compiled loop (:meth:`~ftadp_torch.fused.FusedLoop.advance` with ``rec=``), so that one
call runs a whole logging interval.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

#: the recorded series, ``K + 1`` rows each (the last: scratch): ``t [K+1]`` (s, on the
#: host), ``err [K+1, B]`` (units of y), ``x [K+1, R, N]``, ``xd [K+1, n]``,
#: ``u [K+1, R, m]``, ``w_c [K+1, R, l_c]``, ``w_a [K+1, R, l_a]``
SERIES = ("t", "err", "x", "xd", "u", "w_c", "w_a")


@dataclass
class Recorder:
    """Decimated samples (every ``every`` steps) kept on the run's device: the tracking
    error norm of every robot and the full detail of the first ``R`` robots.  ``k`` is
    the number of slots written (the next slot); slot ``k`` holds step ``k * every``;
    ``data`` holds the series, ``K + 1`` rows each (the last: scratch).

    ``wraps``: a scratch recorder of the same shapes as a run's (:meth:`scratch_like`),
    whose slots wrap around (step count ``c`` to slot ``(c // every) % K``) and whose
    times and count are not kept: it lets a caller run the compiled loop graph that a run
    compiled with its recorder past that recorder's last slot (the value check does), its
    samples never read."""

    every: int
    K: int
    B: int
    R: int
    N: int
    n: int
    m: int
    lc: int
    la: int
    dtype: torch.dtype
    device: torch.device
    k: int = 0
    data: dict = field(default_factory=dict)
    wraps: bool = False

    def __post_init__(self) -> None:
        # one row more than the slots: row K is scratch, which the compiled loop writes
        # at the steps between samples (a store with no branch); never read
        z = lambda *s: torch.full(s, float("nan"), dtype=self.dtype, device=self.device)  # noqa: E731
        K = self.K + 1
        self.data = {
            "t": torch.full((K,), float("nan"), dtype=torch.float64),
            "err": z(K, self.B),
            "x": z(K, self.R, self.N),
            "xd": z(K, self.n),
            "u": z(K, self.R, self.m),
            "w_c": z(K, self.R, self.lc),
            "w_a": z(K, self.R, self.la),
        }

    def record(self, *sample) -> None:
        """Write slot ``k`` (:meth:`write` of ``t, x, xd, u, w_c, w_a, n``) and move on
        to the next."""
        self.write(self.k, *sample)
        self.k += 1

    def write(
        self,
        k: int,
        t: float,
        x: torch.Tensor,
        xd: torch.Tensor,
        u: torch.Tensor,
        w_c: torch.Tensor,
        w_a: torch.Tensor,
        n: int,
    ) -> None:
        """Write slot ``k``: time ``t`` (s), the state ``x [B, N]``, the reference
        ``xd [B or 1, n]``, the last step's input ``u [B, m]``, the weights ``[B, l]``;
        ``n`` is the number of controlled states (the error is ``|x[:, :n] - xd|``)."""
        d, R = self.data, self.R
        d["t"][k] = t
        d["err"][k] = (x[:, :n] - xd).norm(dim=-1)
        d["x"][k] = x[:R]
        d["xd"][k] = xd[0]
        d["u"][k] = u[:R]
        d["w_c"][k] = w_c[:R]
        d["w_a"][k] = w_a[:R]

    def scratch_like(self) -> Recorder:
        """A recorder of the same shapes, dtype and device whose slots wrap (``wraps``)."""
        return Recorder(
            self.every, self.K, self.B, self.R, self.N, self.n, self.m, self.lc, self.la,
            self.dtype, self.device, wraps=True,
        )  # fmt: skip

    def slots(self, steps_before: int, steps_after: int) -> range:
        """The slots whose step counts lie in ``(steps_before, steps_after]``."""
        e = self.every
        return range(steps_before // e + 1, steps_after // e + 1)

    def numpy(self) -> dict:
        return {key: v[: self.k].cpu().numpy() for key, v in self.data.items()}

    def state(self) -> dict:
        return {"k": self.k, "data": {key: v.cpu() for key, v in self.data.items()}}

    def load(self, state: dict) -> None:
        """Take a :meth:`state` back (one saved without the scratch row too: its ``K``
        rows are the slots)."""
        self.k = int(state["k"])
        for key, v in state["data"].items():
            self.data[key][: v.shape[0]].copy_(v)


class LoopSamples:
    """A loop's writing of its run's :class:`Recorder` (a mixin of
    :class:`~ftadp_torch.fused.FusedLoop`: it reads the loop's ``sim`` and ``ctrl`` and
    calls its ``advance``)."""

    def _check_rec(self, rec: Recorder, k: int) -> None:
        n, B = self.sim.n, self.sim.x.shape[0]
        if rec.B != B or rec.device != self.sim.x.device or rec.dtype != self.sim.x.dtype:
            raise ValueError(
                f"the recorder holds {rec.B} robots of {rec.dtype} on {rec.device}; "
                f"this run has {B} of {self.sim.x.dtype} on {self.sim.x.device}"
            )
        if rec.wraps:  # a scratch recorder: any step count
            return
        if rec.k != n // rec.every + 1:
            raise ValueError(
                f"the recorder has {rec.k} samples; after {n} steps, every {rec.every}, "
                f"it should have {n // rec.every + 1}"
            )
        if (n + k) // rec.every >= rec.K:
            raise ValueError(
                f"{k} more steps reach step {n + k}, past the recorder's last slot "
                f"({rec.K - 1} x {rec.every} steps)"
            )

    def _write_sample(self, rec: Recorder, c: int, x: torch.Tensor, u: torch.Tensor) -> None:
        """:meth:`Recorder.write` of slot ``c // every`` after step count ``c``, from the
        state ``x [B, N]`` and the last input ``u [B, m]``."""
        sim, ctrl = self.sim, self.ctrl
        t = sim.t_start + c * sim.dt
        w = (ctrl.critic.weight, ctrl.actor.weight)
        slot = c // rec.every
        rec.write(slot % rec.K if rec.wraps else slot, t, x, ctrl.reference(t), u, *w, ctrl.n)

    def _advance_in_pieces(self, k: int, energy, max_u, rec: Recorder):
        """``k`` steps in pieces that end on the recorder's samples, each recorded after
        its piece (:meth:`Recorder.record`)."""
        sim, e = self.sim, rec.every
        end, u = sim.n + k, None
        while sim.n < end:
            c = min(end, (sim.n // e + 1) * e)
            u = self.advance(c - sim.n, energy, max_u)
            if c % e == 0:
                self._write_sample(rec, c, sim.x, u)
                rec.k = rec.k if rec.wraps else c // e + 1
        return u
