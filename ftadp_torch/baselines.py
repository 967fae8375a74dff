"""Non-learning baselines on the same plant, reference and trainer: PI and LQR.

Both see what the ADP sees: the measured controlled state ``y [B, n]``, the reference
and the nominal model (the plant with ``controller.nominal`` applied); neither sees the
true delay.  Both saturate their input to ``|u_i| <= eps`` (a hard clip, as an actuator
limit does; the ADP's ``eps tanh`` keeps ``|u| < eps`` strictly).

A controller the trainer can run is anything with ``reset(batch, t_start)``,
``__call__(t, y) -> u [B, m]``, a ``reference``, ``eps``, a ``last`` dict holding at least
``z`` ``[B, n]``, ``u`` ``[B, m]`` and ``r`` ``[B]`` (the utility (8) of the applied input),
``diagnostics()`` and ``buffers_state()``/``load_buffers_state()``; ``critic``/``actor``
are ``None`` for a controller that does not learn.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from .cost import quadratic
from .systems.base import DelaySystem, as_matrix
from .systems.references import Reference


def _per_state(value: float | Sequence[float], n: int, name: str) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    if t.numel() not in (1, n) or not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
        raise ValueError(f"{name} must be >= 0, a scalar or one value per state ({n}), got {value}")
    return t.expand(n).clone()


class FixedController(nn.Module):
    """The shared part of the baselines: nominal model, reference, bound, cost weights.

    ``Q [n, n]`` and ``R [m, m]`` weight the utility ``r = z^T Q z + u^T R u`` that is logged
    as ``control/utility`` (the quadratic part of (8); the LQR also designs with them)."""

    critic = None
    actor = None
    critic_opt = actor_opt = basis_opt = None
    kappa = None
    b = None

    def __init__(
        self,
        nominal: DelaySystem,
        reference: Reference,
        *,
        dt: float,
        eps: float,
        Q: float | Sequence = 1.0,
        R: float | Sequence = 1.0,
    ):
        super().__init__()
        n, m = nominal.state_dim, nominal.input_dim
        if reference.dim != n:
            raise ValueError(f"reference has {reference.dim} states, the plant {n}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.nominal, self.reference = nominal, reference
        self.n, self.m, self.dt, self.eps = n, m, float(dt), float(eps)
        Q_m, R_m = as_matrix(Q, n, n, "Q"), as_matrix(R, m, m, "R")
        if not torch.allclose(Q_m, Q_m.T) or float(torch.linalg.eigvalsh(Q_m).min()) < -1e-12:
            raise ValueError(f"Q must be symmetric positive semidefinite, got {Q_m.tolist()}")
        if not torch.allclose(R_m, R_m.T) or float(torch.linalg.eigvalsh(R_m).min()) <= 0:
            raise ValueError(f"R must be symmetric positive definite, got {R_m.tolist()}")
        self.register_buffer("Q", Q_m)
        self.register_buffer("R", R_m)
        self.batch = 0
        self.diverged_mask: Tensor | None = None
        self.last: dict[str, Tensor] = {}

    def reset(self, batch: int, t_start: float = 0.0) -> None:
        self.batch, self.t_start = int(batch), float(t_start)
        self.diverged_mask = None
        self.last = {}

    def _finish(self, z: Tensor, u: Tensor) -> Tensor:
        self.last["z"], self.last["u"] = z, u
        self.last["r"] = quadratic(z, self.Q) + quadratic(u, self.R)
        return u

    def diagnostics(self) -> dict[str, Tensor]:
        return {}

    def buffers_state(self) -> dict:
        return {}

    def load_buffers_state(self, state: dict) -> None:
        pass


class PIController(FixedController):
    r"""A saturated PI speed controller with conditional-integration anti-windup.

    ``u = clip(G_hat^+ (-k_p z - k_i q), -eps, eps)``, ``q = int z dt``, ``z = y - x_d``:
    the PI law sets a desired rate per state (``k_p`` in 1/s, ``k_i`` in 1/s^2, a scalar or
    one per state) and the pseudo-inverse of the nominal input matrix ``G_hat [n, m]``
    turns it into inputs.  Without saturation each channel's error obeys
    ``z'' + k_p z' + k_i z = (drift)'``, so a constant drift (slope, rolling resistance)
    is rejected with no model of it.  A robot whose input is clipped does not integrate
    (anti-windup), decided per robot with ``torch.where`` (no host sync).
    """

    def __init__(
        self,
        nominal: DelaySystem,
        reference: Reference,
        *,
        dt: float,
        eps: float,
        kp: float | Sequence[float] = 20.0,
        ki: float | Sequence[float] = 100.0,
        Q: float | Sequence = 1.0,
        R: float | Sequence = 1.0,
    ):
        super().__init__(nominal, reference, dt=dt, eps=eps, Q=Q, R=R)
        self.register_buffer("kp", _per_state(kp, self.n, "kp"))
        self.register_buffer("ki", _per_state(ki, self.n, "ki"))

    def reset(self, batch: int, t_start: float = 0.0) -> None:
        super().reset(batch, t_start)
        ref = self.kp
        self.integral = torch.zeros(batch, self.n, dtype=ref.dtype, device=ref.device)
        if self.nominal.constant_input_matrix:
            G = self.nominal.input_matrix(t_start, torch.zeros(1, self.n, dtype=ref.dtype))
            self.Gpinv = torch.linalg.pinv(G.to(device=ref.device))  # [1, m, n]
        else:
            self.Gpinv = None

    def __call__(self, t: float, y: Tensor) -> Tensor:  # type: ignore[override]
        z = y - self.reference(t)
        rate = -(z * self.kp + self.integral * self.ki)  # [B, n]
        Gp = (
            self.Gpinv
            if self.Gpinv is not None
            else torch.linalg.pinv(self.nominal.input_matrix(t, y))
        )
        raw = torch.matmul(Gp, rate.unsqueeze(-1)).squeeze(-1)  # [B, m]
        u = raw.clamp(-self.eps, self.eps)
        free = (raw.abs() < self.eps).all(-1, keepdim=True)
        if self.diverged_mask is not None:
            free = free & self.diverged_mask.unsqueeze(-1)
        self.integral = torch.where(free, self.integral + z * self.dt, self.integral)
        return self._finish(z, u)

    def buffers_state(self) -> dict:
        return {"integral": self.integral.cpu()}

    def load_buffers_state(self, state: dict) -> None:
        self.integral = state["integral"].to(self.integral)


def linearize(
    system: DelaySystem, x_op: Tensor, u_op: Tensor | None = None, t: float = 0.0
) -> tuple[Tensor, Tensor, Tensor]:
    r"""The undelayed linearisation of a plant's controlled states at ``(x_op, u_op)``:
    ``x' ~ f0 + A (x - x_op) + B (u - u_op)`` with ``A = df/dx + df/dx_delayed`` (the delay
    set to zero: the delayed state equals the current one at an equilibrium) and
    ``B = df/du``; the auxiliary states at the plant's initial values.  Returns
    ``(f0 [n], A [n, n], B [n, m])`` in float64, by autograd."""
    n, m = system.state_dim, system.input_dim
    x_op = torch.as_tensor(x_op, dtype=torch.float64).reshape(1, n)
    u_op = torch.zeros(1, m, dtype=torch.float64) if u_op is None else u_op.reshape(1, m)
    aux = system.initial_aux(1, torch.float64, torch.device("cpu"))

    def fc(x: Tensor, u: Tensor) -> Tensor:
        return system.f(t, torch.cat((x, aux), -1), x, u)[0, :n]

    A, B = torch.autograd.functional.jacobian(fc, (x_op, u_op))
    return fc(x_op, u_op).detach(), A.reshape(n, n), B.reshape(n, m)


class LQRController(FixedController):
    r"""LQR on the nominal robot linearised without its delay, saturated.

    The design model is :func:`linearize` at ``operating_point`` (default: the reference
    at the start): ``x' = f0 + A (x - x_op) + B u``.  The gain ``K = R^-1 B^T P`` comes from
    scipy's continuous algebraic Riccati equation ``A^T P + P A - P B R^-1 B^T P + Q = 0``.
    The input is ``u = clip(u_ff - K z, -eps, eps)`` with the model feed-forward
    ``u_ff = B^+ (x_d' - f0 - A (x_d - x_op))`` that makes ``x_d`` a trajectory of the
    linear model; then ``z' = (A - B K) z`` on the model.  The plant's delayed coupling,
    its nonlinear drag and any mismatch of the nominal parameters are what this design
    does not see.
    """

    def __init__(
        self,
        nominal: DelaySystem,
        reference: Reference,
        *,
        dt: float,
        eps: float,
        Q: float | Sequence = 100.0,
        R: float | Sequence = 1.0,
        operating_point: Sequence[float] | None = None,
        feedforward: bool = True,
    ):
        super().__init__(nominal, reference, dt=dt, eps=eps, Q=Q, R=R)
        from scipy.linalg import solve_continuous_are

        if operating_point is None:
            x_op = reference(0.0).detach().to(torch.float64).reshape(-1)
        else:
            x_op = torch.as_tensor(operating_point, dtype=torch.float64).reshape(-1)
            if x_op.numel() != self.n:
                raise ValueError(
                    f"operating_point needs {self.n} values, got {list(operating_point)}"
                )
        f0, A, B = linearize(nominal, x_op)
        Qn, Rn = self.Q.numpy(), self.R.numpy()
        try:
            P = solve_continuous_are(A.numpy(), B.numpy(), Qn, Rn)
        except (np.linalg.LinAlgError, ValueError) as e:
            raise ValueError(f"Q gives no stabilising Riccati solution here ({e})") from None
        K = np.linalg.solve(Rn, B.numpy().T @ P)
        self.register_buffer("K", torch.from_numpy(K))  # [m, n]
        self.register_buffer("A_lin", A)
        self.register_buffer("B_pinv", torch.linalg.pinv(B))  # [m, n]
        self.register_buffer("f0", f0)
        self.register_buffer("x_op", x_op)
        self.register_buffer("P", torch.from_numpy(P))
        self.feedforward = bool(feedforward)

    def __call__(self, t: float, y: Tensor) -> Tensor:  # type: ignore[override]
        xd = self.reference(t)
        z = y - xd
        u = -(z @ self.K.T)
        if self.feedforward:
            want = self.reference.rate(t) - self.f0 - (xd - self.x_op) @ self.A_lin.T
            u = u + want @ self.B_pinv.T
        return self._finish(z, u.clamp(-self.eps, self.eps))
