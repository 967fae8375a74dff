r"""Nonlinear model-predictive control: the baseline a control engineer would pick instead
of the learning controller (``controller=nmpc``; extra ``[opt]``, CasADi).

Every ``interval`` seconds, for each robot, the optimal control problem of (8)-(9) over a
receding horizon is solved on the controller's nominal model (its parameters, not the
plant's) with the estimated delay ``t1hat`` in the prediction, ``|u| < eps``, by direct
multiple shooting with IPOPT (the stage of :func:`~ftadp_torch.optimum.stage_function`,
the one source it shares with the numerical optimum ``J*``), warm-started from the
previous solution shifted by one interval; the first input is applied, held, until the
next solve.  The delayed states inside the prediction come from the controller's own
record of the measured states where they lie in the past and from the prediction where
they do not.  The model's auxiliary states (the robot's heading, position and wheel
angles, which it does not measure) are dead-reckoned from the measured states and the
applied inputs through the nominal model.  No discount inside the horizon (``chi`` only
scales the measured cost); no terminal cost.

Each robot has its own problem (a loop over the robots at each solve: NMPC is per
plant).  ``solve_s`` (the mean wall time of a solve) is in :meth:`diagnostics`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from .baselines import FixedController
from .optimum import _casadi, _whole, stage_function
from .systems.base import DelaySystem
from .systems.references import Reference


class NMPCController(FixedController):
    r"""Receding-horizon optimal control on the nominal model (see the module docstring).

    ``horizon`` and ``interval`` in seconds (the horizon a multiple of the interval, the
    interval a multiple of ``dt``, the delay estimate a multiple of the interval);
    ``Q [n, n]``, diagonal ``R [m, m]`` and ``eps`` the cost (8)-(9); ``max_iter`` IPOPT's
    iterations per solve.  Shapes: ``y [B, n]``, ``u [B, m]``.
    """

    def __init__(
        self,
        nominal: DelaySystem,
        reference: Reference,
        *,
        dt: float,
        eps: float,
        Q: float | Sequence = 1.0,
        R: float | Sequence = 1.0,
        horizon: float = 1.0,
        interval: float = 0.05,
        delay_estimate: float | None = None,
        max_iter: int = 100,
    ):
        super().__init__(nominal, reference, dt=dt, eps=eps, Q=Q, R=R)
        for name, v in (("interval", interval), ("horizon", horizon)):
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise ValueError(f"{name} must be a finite number > 0 (s), got {v}")
        self.every = _whole(interval, dt, "interval")
        if self.every < 1:
            raise ValueError(f"interval must be at least dt = {dt} s, got {interval}")
        self.K = _whole(horizon, interval, "horizon")
        t1 = nominal.delay if delay_estimate is None else float(delay_estimate)
        if t1 < 0:
            raise ValueError(f"delay_estimate must be >= 0, got {delay_estimate}")
        self.D = _whole(t1, interval, "delay_estimate")
        self.h, self.max_iter = float(interval), int(max_iter)
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {max_iter}")
        model = nominal.to(torch.float64)
        self._model = model
        self._F = stage_function(
            model, Q1=self.Q.numpy(), R=self.R.numpy(), eps=self.eps, chi=0.0, h=self.h
        )
        self._solver = self._build()

    # ------------------------------------------------------------------ the NLP
    def _build(self):
        """The parametric NLP of one solve: variables the nodes ``1..K`` and the inputs;
        parameters the initial state, the delayed states that lie in the past, the
        reference at the stage times."""
        ca = _casadi()
        n, m, N, K, D = self.n, self.m, self._model.integrated_dim, self.K, self.D
        X, U = ca.MX.sym("X", N, K), ca.MX.sym("U", m, K)
        x0 = ca.MX.sym("x0", N)
        past = ca.MX.sym("past", n, min(D + 1, K + 1))  # delayed states of nodes 0..D
        ref = ca.MX.sym("ref", n, 2 * K + 1)
        Y = ca.horzcat(x0, X)[:n, :]
        lag = past if D + 1 >= K + 1 else ca.horzcat(past, Y[:, 1 : K + 1 - D])
        d0, d1 = lag[:, :K], lag[:, 1:]
        zero = ca.DM.zeros(n, K)
        Xn, q = self._F.map(K)(
            ca.horzcat(x0, X)[:, :K], U, ca.DM.zeros(1, K), d0, (d0 + d1) / 2, d1,
            ref[:, 0:-1:2], ref[:, 1::2], ref[:, 2::2], zero, zero, zero,
        )  # fmt: skip
        ub = self.eps * (1 - 1e-7)
        self._lbw = np.concatenate((np.full(N * K, -np.inf), np.full(m * K, -ub)))
        opts = {
            "expand": True,
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": self.max_iter,
            "ipopt.bound_relax_factor": 0.0,
            "ipopt.warm_start_init_point": "yes",
        }
        nlp = {
            "x": ca.vertcat(ca.vec(X), ca.vec(U)),
            "p": ca.vertcat(x0, ca.vec(past), ca.vec(ref)),
            "f": ca.sum2(q),
            "g": ca.vec(Xn - X),
        }
        return ca.nlpsol("nmpc", "ipopt", nlp, opts)

    # ------------------------------------------------------------------ the loop
    def reset(self, batch: int, t_start: float = 0.0) -> None:
        super().reset(batch, t_start)
        ref = self.Q
        self.count = 0
        self.aux = self._model.initial_aux(batch, torch.float64, torch.device("cpu"))
        self.history: list[np.ndarray] = []  # measured states at the solve times [B, n]
        self.u_held = torch.zeros(batch, self.m, dtype=ref.dtype, device=ref.device)
        self.warm: list[np.ndarray | None] = [None] * batch
        self.solve_time, self.solves = 0.0, 0

    def __call__(self, t: float, y: Tensor) -> Tensor:  # type: ignore[override]
        z = y - self.reference(t)
        if self.count % self.every == 0:
            self.u_held = self._solve(t, y.detach().cpu().to(torch.float64)).to(self.u_held)
        u = self.u_held
        # dead reckoning of the model's unmeasured states over the step (forward Euler)
        yc = y.detach().cpu().to(torch.float64)
        full = torch.cat((yc, self.aux), -1)
        rate = self._model.f(t, full, yc, u.detach().cpu().to(torch.float64))
        self.aux = self.aux + self.dt * rate[:, self.n :]
        self.count += 1
        return self._finish(z, u)

    def _solve(self, t: float, y: Tensor) -> Tensor:
        K, D, h = self.K, self.D, self.h
        self.history.append(y.numpy())
        ts = t + np.arange(2 * K + 1) * (h / 2)
        ref = np.stack([self.reference(float(s)).detach().cpu().double().numpy()[0] for s in ts])
        out = np.zeros((y.shape[0], self.m))
        t0 = time.perf_counter()
        for b in range(y.shape[0]):
            # delayed states of nodes j = 0..D: measured at t + (j - D) h (constant before 0)
            past = [self.history[max(0, len(self.history) - 1 - (D - j))][b] for j in range(
                min(D + 1, K + 1))]  # fmt: skip
            p = np.concatenate((y[b].numpy(), self.aux[b].numpy(), np.stack(past, 1).T.ravel(),
                                ref.ravel()))  # fmt: skip
            w0 = self.warm[b] if self.warm[b] is not None else self._guess(y[b], self.aux[b])
            sol = self._solver(x0=w0, p=p, lbx=self._lbw, ubx=-self._lbw, lbg=0.0, ubg=0.0)
            w = np.asarray(sol["x"]).reshape(-1)
            N, m = self._model.integrated_dim, self.m
            Xs, Us = w[: N * K].reshape(K, N), w[N * K :].reshape(K, m)
            out[b] = Us[0]
            # the warm start of the next solve: the plan shifted by one interval
            Xs = np.concatenate((Xs[1:], Xs[-1:]), 0)
            Us = np.concatenate((Us[1:], Us[-1:]), 0)
            self.warm[b] = np.concatenate((Xs.ravel(), Us.ravel()))
        self.solve_time += time.perf_counter() - t0
        self.solves += 1
        return torch.from_numpy(out)

    def _guess(self, y: Tensor, aux: Tensor) -> np.ndarray:
        m, K = self.m, self.K
        x = np.concatenate((y.numpy(), aux.numpy()))
        return np.concatenate((np.tile(x, K), np.zeros(m * K)))

    def diagnostics(self) -> dict[str, Tensor]:
        """``solve_s``: the mean wall time of one solve of all robots so far (s), ``[B]``."""
        mean = self.solve_time / max(1, self.solves)
        return {"solve_s": torch.full((self.batch,), mean, dtype=self.Q.dtype)}

    def buffers_state(self) -> dict:
        return {
            "count": self.count,
            "aux": self.aux.clone(),
            "history": list(self.history),
            "u_held": self.u_held.cpu(),
            "warm": list(self.warm),
        }

    def load_buffers_state(self, state: dict) -> None:
        self.count = int(state["count"])
        self.aux = state["aux"].clone()
        self.history = list(state["history"])
        self.u_held = state["u_held"].to(self.u_held)
        self.warm = list(state["warm"])
