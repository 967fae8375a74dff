r"""Model-based Bellman-error extrapolation of the critic (beyond the paper): the
Bellman error of the critic's value evaluated on the controller's nominal model at
chosen points about the measured state, a term of the critic's law from the first step
on (Kamalapurkar, Walters and Dixon, *Model-based reinforcement learning for approximate
optimal regulation*, Automatica 64, 2016: the extrapolated errors replace persistent
excitation; here in the discounted, delayed form of (8)-(9) and (43)).

Along any trajectory of the actor's policy ``mu`` the value ``L`` of ``mu`` obeys the
differential form of the IRL equation (63) (its window ``T -> 0``):

    ``kappa r(Gamma, mu) + dL/dGamma . Gamma' - chi L = 0``.

For ``L = w^T phi_c(Gamma)`` this is one linear equation in the weights at each point,
``kappa r_k + w^T omega_k = 0`` with ``omega_k = (dphi_c/dGamma) Gamma'_k - chi phi_c``.
At time ``t`` the points are ``Gamma_k = [z + delta_k, x_d(t + s_j), psi(t + s_j - t1hat)]``:
the current error moved by offsets ``delta_k`` (``extrapolation_points`` of them,
drawn once, seeded; fixed, or with ``extrapolation_follow`` scaled by the error's norm
``max(|z|, floor)`` at each step, so that the points stay about the state as the error
shrinks: the state-following points of Kamalapurkar, Rosenfeld and Dixon, *Efficient
model-based reinforcement learning for approximate online optimal control*, Automatica
74, 2016), at ``extrapolation_times`` times ``s_j`` ahead, evenly over
``[0, extrapolation_horizon]`` (the reference's course ahead; the delayed block is
recorded up to ``t1hat`` ahead, so the horizon is at most ``t1hat - dt``).  Their rates
are exact where the model is:

- ``z_k' = f_hat(x_k, x_del, mu_k) - x_d'`` with ``x_k = z_k + x_d`` and the input
  ``mu_k`` the actor's (62) at ``Gamma_k``: the nominal model's drift and input matrix
  (``f_hat`` of ``nominal``; a plant's auxiliary states, which the controller does not
  measure, at zero);
- ``x_d'``: the reference's own rate;
- the delayed block ``psi(t - t1hat)'``: it does not depend on the current error or
  input, so it is the measured one, the central difference of the controller's psi
  history at ``t - t1hat`` (zero before ``t1hat`` has passed, where the delayed block is
  the first psi).  With ``t1hat = 0`` the delayed block is the point's own psi.

So the controller needs no excitation to evaluate its policy near the state it is in,
and no window: the term acts from ``t = 0``, before the first window (63) has closed.
The critic relaxes to the equations' least-squares solution
(:func:`~ftadp_torch.optim.tikhonov`, :func:`~ftadp_torch.optim.critic_replay_ls_rate`:
``w' += -gain (w - w_LS)`` in the directions the points excite, the others kept).

What the points can determine: they vary ``z`` and, over the horizon, the reference and
the recorded delayed block, so their equations fix only the combinations of the weights
through which the value depends on ``z`` along that course, not the value at other
reference values or delayed states, whose rates the controller cannot know (they depend on
the history).  Where the basis is on ``z`` alone (the LQR check) that is every weight;
on the robot with the paper's Gamma (36 quadratic features of ``[z, x_d, z_del,
x_d_del]``) it is 2 to 8 of the 36 (``extrapolation_rank``), badly conditioned, and the
value of a saturated finite-time policy is far from quadratic over the points: the
greedy policy of such a local evaluation need not be a better policy (docs/learning.md,
"Bellman-error extrapolation", has the figures).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .control import sig
from .cost import saturation_cost
from .optim import critic_replay_ls_rate, tikhonov


class ExtrapolationMixin:
    """The extrapolation's methods for :class:`~ftadp_torch.controller.FTADPController`;
    the options (``extrapolation_*``) are checked and kept by :meth:`_init_extrapolation`,
    the state (``ex_*``) set by :meth:`_reset_extrapolation` from
    :meth:`~ftadp_torch.controller.FTADPController.reset`."""

    def _init_extrapolation(
        self, points, spread, gain, rcond, seed, times, horizon, dt: float, follow=False,
        floor=1e-3,
    ) -> None:  # fmt: skip
        """Check and keep the options: ``points`` (``>= 0``, 0 = off), ``spread`` (the
        offsets' scale per state, units of the states: a scalar or ``n`` values, > 0; with
        ``follow`` per unit of the error's norm), ``follow`` (bool: the offsets scaled by
        ``max(|z|, floor)`` at each step), ``floor`` (units of the states, finite, > 0),
        ``gain`` (1/s, ``0 < gain dt < 2``), ``rcond`` (``(0, 1)``), ``seed``, ``times``
        (``>= 1``) and ``horizon`` (s, ``[0, t1hat - dt]``: the delayed block is known
        that far ahead; any with ``t1hat = 0``)."""
        if int(points) < 0 or int(points) != points:
            raise ValueError(f"extrapolation_points must be an integer >= 0, got {points}")
        if int(points) and self.mode != "sliding":
            raise ValueError(
                "extrapolation_points > 0 needs mode='sliding' (the term acts every step), "
                f"got mode={self.mode!r}"
            )
        try:
            spread_t = torch.as_tensor(spread, dtype=torch.float64).reshape(-1)
        except (TypeError, ValueError):
            spread_t = torch.full((0,), math.nan, dtype=torch.float64)  # refused below
        ok = bool((spread_t > 0).all()) and bool(torch.isfinite(spread_t).all())
        if spread_t.numel() not in (1, self.n) or not ok:
            raise ValueError(
                f"extrapolation_spread must be finite and > 0, a scalar or {self.n} values "
                f"(units of the states), got {spread}"
            )
        if not 0 < float(gain) * float(dt) < 2:
            raise ValueError(
                f"extrapolation_gain must be in (0, 2/dt) = (0, {2 / dt:g}) 1/s, got {gain}"
            )
        if not 0 < float(rcond) < 1:
            raise ValueError(f"extrapolation_rcond must be in (0, 1), got {rcond}")
        if int(times) < 1 or int(times) != times:
            raise ValueError(f"extrapolation_times must be an integer >= 1, got {times}")
        if int(points) and 0 < self.delay_estimate < float(dt):
            raise ValueError(
                "extrapolation_points > 0 needs t1hat = 0 or t1hat >= dt (the delayed block's "
                f"rate is a difference of recorded psi), got t1hat = {self.delay_estimate}"
            )
        tau = self.delay_estimate
        top = max(tau - float(dt), 0.0) if tau > 0 else float("inf")
        if not 0 <= float(horizon) <= top + 1e-12:
            raise ValueError(
                f"extrapolation_horizon must be in [0, t1hat - dt] = [0, {top:g}] s (the "
                f"delayed block is known that far ahead), got {horizon}"
            )
        if int(times) > 1 and float(horizon) <= 0:
            raise ValueError(
                f"extrapolation_times > 1 needs extrapolation_horizon > 0, got {horizon}"
            )
        if not isinstance(follow, bool):
            raise ValueError(f"extrapolation_follow must be true or false, got {follow!r}")
        try:
            floor_ok = math.isfinite(float(floor)) and float(floor) > 0
        except (TypeError, ValueError):
            floor_ok = False
        if not floor_ok:
            raise ValueError(
                f"extrapolation_floor must be finite and > 0 (units of the states), got {floor}"
            )
        self.ex_follow, self.ex_floor = follow, float(floor)
        self.ex_times, self.ex_horizon = int(times), float(horizon)
        self.ex_points, self.ex_gain, self.ex_rcond = int(points), float(gain), float(rcond)
        self.ex_seed = int(seed)
        self.ex_spread = spread_t.expand(self.n).clone()  # [n], float64 on the CPU

    def _reset_extrapolation(self, batch: int, dtype, device) -> None:
        """Draw the offsets ``delta [N, n]`` (the same for each robot and each reset:
        a generator seeded with ``extrapolation_seed``) and clear the solve."""
        N, lc = self.ex_points, self.critic.n_features
        gen = torch.Generator().manual_seed(self.ex_seed)
        xi = torch.randn(N, self.n, generator=gen, dtype=torch.float64)
        self.ex_delta = (xi * self.ex_spread).to(dtype=dtype, device=device)
        self.ex_ls = (
            torch.zeros(batch, lc, lc, dtype=dtype, device=device),
            torch.zeros(batch, lc, dtype=dtype, device=device),
        )
        self.ex_rank = torch.zeros(batch, dtype=torch.long, device=device)

    def delayed_rate(self, t: float) -> Tensor:
        """``d/dt psi(t - t1hat)`` ``[B, 2n]``: the central difference of the psi history
        at ``t - t1hat`` (zero where it is the first psi, before ``t1hat`` has passed)."""
        s, dt = t - self.delay_estimate, self.dt
        if s - dt < self.t_start - 1e-9 * dt:
            if s + dt <= self.t_start + 1e-9 * dt:
                return torch.zeros_like(self.psi_buf.lag(0))
            return (self.psi_buf(s + dt) - self.psi_buf(self.t_start)) / (s + dt - self.t_start)
        return (self.psi_buf(s + dt) - self.psi_buf(s - dt)) / (2 * dt)

    def extrapolation_times(self) -> list[float]:
        """The points' times ahead of ``t``, s: ``extrapolation_times`` of them evenly over
        ``[0, extrapolation_horizon]``, each on the grid."""
        J, H, dt = self.ex_times, self.ex_horizon, self.dt
        if J == 1:
            return [0.0]
        # floored onto the grid: never past the horizon (the delayed block's record)
        return [math.floor(j * H / (J - 1) / dt + 1e-9) * dt for j in range(J)]

    def rest_at(self, t: float, G: Tensor) -> tuple[Tensor, Tensor]:
        """Gamma's blocks after ``z`` at time ``t`` (up to ``t1hat - dt`` ahead of the
        newest psi) and their rates, ``([B, 3n], [B, 3n])``: ``[x_d(t), psi(t - t1hat)]``
        and ``[x_d'(t), d/dt psi(t - t1hat)]`` (:meth:`delayed_rate`).  With ``t1hat = 0``
        the delayed block is the point's own psi, zeros here.  ``G [B, 4n]`` gives the
        batch, dtype and device."""
        B, n = G.shape[0], self.n
        xd = self.reference(t).to(G).expand(B, n)
        xd_rate = self.reference.rate(t).to(G).expand(B, n)
        if self.delay_estimate == 0:
            psi_del = psi_rate = G.new_zeros(B, 2 * n)
        else:
            psi_del, psi_rate = self.psi_buf(t - self.delay_estimate), self.delayed_rate(t)
        return torch.cat((xd, psi_del), -1), torch.cat((xd_rate, psi_rate), -1)

    def extrapolation_equations(self, t: float, G: Tensor, w_a: Tensor) -> tuple[Tensor, Tensor]:
        r"""The extrapolated Bellman equations at ``t`` about Gamma ``G [B, 4n]`` for the
        actor of weights ``w_a [B, l_a]`` (the module docstring): ``omega [K, B, l]`` and
        the targets ``kappa r_k`` (plus the finite-time value's rate with ``ft_value``)
        ``[K, B]``, ``K`` = times x points, so that ``kappa r_k + w^T omega_k = 0`` for
        the value ``w`` of the actor's policy."""
        n, N = self.n, self.ex_points
        B = G.shape[0]
        blocks, rates = zip(*(self.rest_at(t + s, G) for s in self.extrapolation_times()))
        nt = len(blocks)
        rest = torch.stack(blocks).unsqueeze(1).expand(nt, N, B, 3 * n)
        rest_rate = torch.stack(rates).unsqueeze(1).expand(nt, N, B, 3 * n)
        delta = self.ex_delta.unsqueeze(1)  # [N, 1, n]
        if self.ex_follow:  # about the state at the error's own scale, [N, B, n]
            scale = torch.linalg.vector_norm(G[:, :n], dim=-1).clamp(min=self.ex_floor)
            delta = delta * scale.unsqueeze(-1)
        z = (G[:, :n].unsqueeze(0) + delta).expand(nt, N, B, n)
        Gk = torch.cat((z, rest), -1).reshape(nt * N * B, 4 * n)
        K = nt * N
        if self.delay_estimate == 0:  # Gamma's delayed block is the point's own psi
            Gk[:, 2 * n :] = Gk[:, : 2 * n]
        z, xd, z_del, xd_del = Gk.split(n, dim=-1)
        mu = self.actor_input(Gk, w_a.repeat(K, 1))
        x = z + xd
        x_del = x if self.delay_estimate == 0 else z_del + xd_del
        rest_rate = rest_rate.reshape(K * B, 3 * n)
        xd_rate = rest_rate[:, :n]
        # the model at t for every point (no shipped nominal model's drift depends on time:
        # the disturbance is the plant's alone)
        full = torch.cat((x, x.new_zeros(K * B, self.nominal.integrated_dim - n)), -1)
        z_rate = self.nominal.f(t, full, x_del, mu)[:, :n] - xd_rate
        if self.delay_estimate == 0:
            G_rate = torch.cat((z_rate, xd_rate, z_rate, xd_rate), -1)
        else:
            G_rate = torch.cat((z_rate, rest_rate), -1)  # [KB, 4n]
        phi, J = self.critic.features_and_jacobian(Gk)
        omega = torch.bmm(J, self.critic.select(G_rate).unsqueeze(-1)).squeeze(-1)
        omega = omega - self.chi * phi
        r = self.state_cost(z, z_del) + saturation_cost(mu, self.eps, self.R)
        target = r * self.kappa
        if self.ft_value:  # the finite-time value's flow: kappa r + dV/dt - chi V + w^T omega
            p = 2 * self.b - 1
            ft = sig(z, p) * self.l1
            target = target + (ft * z_rate).sum(-1) - self.chi * self.ft_value_at(Gk)
        return omega.reshape(K, B, -1), target.reshape(K, B)

    def extrapolate(self, t: float, G: Tensor) -> None:
        """Form the equations at ``t`` for the current actor and their least-squares
        solve (``ex_ls``, ``ex_rank``: the directions the points excite)."""
        omega, target = self.extrapolation_equations(t, G, self.actor.weight)
        Phi = omega.transpose(0, 1)  # [B, N, l]
        K = Phi.shape[1]
        H = Phi.transpose(1, 2) @ Phi / K
        b = (Phi.transpose(1, 2) @ target.T.unsqueeze(-1)).squeeze(-1) / K
        A, c, rank = tikhonov(H, b, self.ex_rcond)
        self.ex_ls, self.ex_rank = (A, c), rank

    def _extrapolation_term(self, w: Tensor, group: dict) -> Tensor:
        """The extrapolation's rate at the critic's weights ``w [B, l]`` (for
        :meth:`~ftadp_torch.optim.CriticIRL.step`): ``-gain (A w + c)``."""
        return critic_replay_ls_rate(*self.ex_ls, w, self.ex_gain)

    def extrapolation_rank(self) -> Tensor | None:
        """How many directions of the critic's weights the points excite, per robot
        (``[B]``, float; None without extrapolation)."""
        if not self.ex_points:
            return None
        return self.ex_rank.to(self.ex_ls[1].dtype)
