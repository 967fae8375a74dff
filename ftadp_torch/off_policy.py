r"""Policy iteration from recorded data (``trainer.improve_by=off_policy``, beyond the
paper): the off-policy IRL of Jiang and Jiang (Automatica 2012), with constrained inputs
as in Modares, Lewis and Naghibi-Sistani (Automatica 2014), in the basis of the control
(62).

Along any trajectory, whatever input ``u`` was applied, the value ``L`` of the actor's
policy ``mu`` obeys the IRL equation (63) in its off-policy form (the replay's,
:func:`~ftadp_torch.replay.point_terms` and :func:`~ftadp_torch.replay.window_sums`)

    e^{-chi T} L(t) - L(t - T) = int e^{-chi(tau - t + T)} (-kappa r(Gamma, mu)
                                  + (dL/dz) G_hat (u - mu)) dtau.

The improvement step of policy iteration needs only ``(dL/dz) G_hat``, the value's
gradient in the inputs' directions: the greedy input is ``-eps tanh(R^-1 G_hat^T dL/dz /
(2 eps kappa))``.  The critic's improvement (``improve_by=critic``,
:func:`~ftadp_torch.episodes.improve_policy`) reads it from the critic's own gradient
``(dphi/dz)^T w_c``, fitted to the values along the trajectories and not across them.
Here it has weights of its own, identified from how the applied input's deviation
``u - mu`` (the probing noise) changed the value: in the class (62),

    dL/dz = (dphi_a/dz)^T w_a' + l1 sig(z)^{2b-1},

``phi_a`` the actor's basis, so that the policy of weights ``w_a'`` is the greedy input
of the value learned, finite-time term included.  The value itself is ``L = w_c^T
phi_c`` on the critic's basis, which need not be the actor's (``actor_basis``): the two
are separate approximations, of the value and of its gradient in the inputs'
directions, as in Jiang and Jiang, so the critic can be a basis that values the policy
well while the actor keeps its policy class.  Each window of the recorded episodes gives
one equation, linear in both unknowns ``[w_c, w_a']`` ``[l_c + l_a]``:

    kappa I + w_c^T Delta_phi (+ Delta V_ft) - w_a'^T Q - Q_ft = 0

(``Delta_phi`` on the critic's basis, ``Q`` on the actor's and ``kappa I`` of
:func:`window_sums`, ``Q_ft`` the finite-time gradient's input term, ``Delta V_ft`` the
finite-time value's share with ``controller.ft_value``).  They are solved in least
squares, Tikhonov towards the current weights (:func:`~ftadp_torch.optim.tikhonov`,
``controller.replay.rcond``): the critic takes ``w_c``, the actor ``w_a'``.  With
``critic_basis.nuisance`` the critic's monomials without a factor of ``z`` stay in
``w_c`` as nuisance regressors and leave its value (:class:`~ftadp_torch.networks.Critic`:
the solve is the whole basis's, the value its part that depends on ``z``).  Without
probing, ``u = mu`` and ``Q = 0``: nothing identifies ``w_a'``, and the actor stays
(the Tikhonov term).  The windows start every ``controller.replay.every`` steps of each
episode recorded at every step
(``trainer.record_every=1``); the episodes since the last improvement are kept in memory
(``(4n + m) (T / dt + 1) B`` numbers each: 1.2 MB for the default run), and with
``trainer.episode_memory`` up to that many earlier ones too: their equations are formed
for the policy being evaluated (``mu`` at their recorded states), so they hold for its
value whatever policy drove them.  The delay
estimate must lie on the grid (``t1hat / dt`` whole; the config says so before the run).

A robot's episode enters the solve only where it stayed in the tracking regime
(:func:`tracking_robots`, ``trainer.episode_guard``): the equations hold on any
trajectory, but the basis fits the value over the states its windows visit, and one
episode that a probed policy drove far off (its features, cubic in ``z``, a thousand
times the others') weighs more in the least squares than all the tracking ones together.
Leaving it out fits the value where the policy is used.  A robot with no episode kept
keeps its weights, and its greedy policy is not defined (``NaN``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .control import sig
from .episodes import damped
from .metrics import relative_gap
from .optim import tikhonov
from .replay import point_terms, window_sums
from .samples import Recorder


def episode_data(ctrl, rec: Recorder) -> tuple[Tensor, Tensor]:
    r"""Gamma (6)-(7) and the applied input of the episode ``rec`` holds, recorded at
    every step: ``([K, B, 4n], [K, B, m])``, the input at ``k`` the one held over
    ``[t_k, t_{k+1}]`` (the recorder's slot ``k + 1``; the last repeats).  The delayed
    ``psi(t - t1hat)`` is the recorded ``psi`` ``t1hat / dt`` steps back, before
    ``t1hat`` the first, as the controller's ring gives it on the grid.  Where each robot
    tracks a reference of its own (``trainer.reference_spread``: the recorder keeps robot
    0's), each robot's ``x_d`` is its reference's closed form at the recorded times."""
    if rec.every != 1 or rec.R != rec.B:
        raise ValueError("off-policy improvement needs every step of every robot recorded")
    n, K = ctrl.n, rec.k
    x, u = rec.data["x"][:K, :, :n], rec.data["u"][:K]
    if ctrl.reference.robots > 1:
        t = rec.data["t"][:K].to(device=x.device, dtype=x.dtype)
        xd = ctrl.reference(t[:, None, None])  # [K, B, n]
    else:
        xd = rec.data["xd"][:K, None, :]  # [K, 1, n]
    z = x - xd
    psi = torch.cat((z, xd.expand_as(z)), -1)  # [K, B, 2n]
    lag = round(ctrl.delay_estimate / ctrl.dt)
    if abs(ctrl.delay_estimate - lag * ctrl.dt) > 1e-9 * max(ctrl.dt, ctrl.delay_estimate):
        raise ValueError(f"the delay estimate {ctrl.delay_estimate} s is not on the dt grid")
    back = torch.clamp(torch.arange(K, device=psi.device) - lag, min=0)
    G = torch.cat((psi, psi[back]), -1)
    return G, torch.cat((u[1:], u[-1:]), 0)


def tracking_robots(err: Tensor, G: Tensor, u: Tensor, guard: float | None) -> Tensor:
    r"""Which robots' episodes enter the improvement, ``[B]`` (bool): those whose recorded
    data (:func:`episode_data`, ``G [K, B, 4n]``, ``u [K, B, m]``) is finite and, with
    ``guard``, whose tracking error ``err [K, B]`` (``|z|``, units of the error) stays at
    or below ``max(guard |z(0)|, 1)`` throughout (``trainer.episode_guard``; at 10 the
    ``large_transient`` rule of :func:`~ftadp_torch.run_metrics.judge`, the floor of 1
    for a robot started on the reference); ``None``: every finite one."""
    keep = torch.isfinite(G).all(-1).all(0) & torch.isfinite(u).all(-1).all(0)
    if guard is not None:
        err = err.to(keep.device)
        lim = torch.clamp(guard * err[0], min=1.0)
        keep &= (err <= lim).all(0)  # (a NaN error is not kept)
    return keep


def _windows(a: Tensor, M: int, every: int) -> Tensor:
    """The windows of ``M + 1`` points of a series ``a [K, B, ...]`` starting every
    ``every`` steps, ``[W, M + 1, B, ...]`` (a view)."""
    return a.unfold(0, M + 1, every).movedim(-1, 1)


def normal_equations(ctrl, data: list, every: int, chunk: int = 200) -> tuple[Tensor, Tensor]:
    r"""The normal equations ``(H [B, L, L], b [B, L])``, ``L = l_c + l_a``, of the
    windows' equations (module docstring) over the episodes ``data`` (:func:`episode_data`
    of each and the robots kept, :func:`tracking_robots`: ``(G, u, keep [B])``; a robot
    not kept adds nothing to its ``H, b``), for the current actor, in the convention of
    :func:`~ftadp_torch.optim.tikhonov`: unknowns
    ``[w_c, w_a']``, regressor ``[Delta_phi, -Q]``, target ``kappa I (+ Delta V_ft) -
    Q_ft``.  The pointwise terms (:func:`~ftadp_torch.replay.point_terms`) are computed
    once per point, over spans of ``chunk`` windows (their ``M`` overlapping points
    again), which bounds the memory."""
    M, la = ctrl.window_steps, ctrl.actor.n_features
    p = 2 * ctrl.b - 1
    ft = lambda G, z: sig(z, p) * ctrl.l1  # noqa: E731  (dV_ft/dz, the term of (62))
    grad = None if ctrl.share_basis else ctrl.actor  # the basis of w_a'
    H = b = None
    w_a = ctrl.actor.weight
    for G, u, keep in data:
        n_win = (G.shape[0] - M - 1) // every + 1
        for c0 in range(0, n_win, chunk):
            span = slice(c0 * every, (min(c0 + chunk, n_win) - 1) * every + M + 1)
            g = G[span]
            terms = point_terms(ctrl, g, u[span], w_a, ft, grad)
            dphi, q, target = window_sums(ctrl, *(_windows(v, M, every) for v in terms))
            target = target - q[..., la]
            if ctrl.ft_value:
                v = ctrl.ft_value_at(g.reshape(-1, g.shape[-1])).reshape(g.shape[:2])
                v = _windows(v, M, every)
                target = target + v[:, M] * ctrl.discount_T - v[:, 0]
            X = torch.cat((dphi, -q[..., :la]), -1).transpose(0, 1)  # [B, P, l_c + l_a]
            # (a where, not a product: a robot left out may have non-finite data)
            X = torch.where(keep.view(-1, 1, 1), X, 0.0)
            y = torch.where(keep.view(-1, 1), target.T, 0.0)  # [B, P]
            h, c = X.transpose(1, 2) @ X, (X * y.unsqueeze(-1)).sum(1)
            H, b = (h, c) if H is None else (H + h, b + c)
    return H, b


def nearest_solution(H: Tensor, b: Tensor, w: Tensor, rcond: float) -> tuple[Tensor, Tensor]:
    """The least-squares solution of the normal equations ``(H [B, L, L], b [B, L])``
    nearest ``w`` ``[B, L]`` (:func:`~ftadp_torch.optim.tikhonov` at ``rcond``), and the
    number of directions excited ``[B]``."""
    A, c, rank = tikhonov(H, b, rcond)
    return w - ((A @ w.unsqueeze(-1)).squeeze(-1) + c), rank


def greedy_step_noise(ctrl, data: list, H: Tensor, b: Tensor, rcond: float) -> float:
    r"""The sampling error of the shared greedy step (``trainer.improve_shared``), by
    split halves: the robots' equations ``H [B, L, L], b [B, L]`` (:func:`normal_equations`
    of ``data``) summed over the even robots and over the odd ones, each half solved as
    :func:`improve_off_policy` solves the batch (Tikhonov towards the current weights,
    robot 0's), and ``s = |w_a'^even - w_a'^odd| sqrt(n_e n_o) / (n_e + n_o) / |w_a|``,
    ``n_e, n_o`` the robot episodes each half keeps.  For halves of independent robots
    (own starts, own probing phases) the two estimates differ by noise of variance
    ``sigma^2 (1 / n_e + 1 / n_o)`` where the batch's has ``sigma^2 / (n_e + n_o)``, so
    ``s`` estimates the standard error of ``greedy_gap``'s step (relative to ``|w_a|``;
    with equal halves, half their distance).  A ``greedy_gap`` several times ``s`` is a
    step the data resolve, not noise.  ``NaN`` where a half keeps no episode.  Interleaved
    halves, so that a batch spread over the reference (``trainer.reference_spread``)
    gives both halves the whole spread.  Call it before the solve changes the
    weights.  Beyond the paper, which has no such solve: a measure of the off-policy
    step's evaluation error (split-half resampling), no equation of its own."""
    keep = torch.stack([k for *_, k in data])  # [E, B]
    lc = ctrl.critic.n_features
    with torch.no_grad():
        w = torch.cat((ctrl.critic.fit_weight(), ctrl.actor.weight), -1)[:1]
        g, n = [], []
        for half in (slice(0, None, 2), slice(1, None, 2)):
            s, _ = nearest_solution(
                H[half].sum(0, keepdim=True), b[half].sum(0, keepdim=True), w, rcond
            )
            g.append(s[0, lc:])
            n.append(int(keep[:, half].sum()))
        if min(n) == 0:
            return float("nan")
        d = torch.linalg.vector_norm(g[0] - g[1]) / torch.linalg.vector_norm(w[0, lc:])
        return float(d) * math.sqrt(n[0] * n[1]) / (n[0] + n[1])


def equations_and_noise(
    ctrl, data: list, every: int, rcond: float, equations: tuple[Tensor, Tensor] | None = None
) -> tuple[tuple[Tensor, Tensor], float]:
    """The normal equations ``(H [B, L, L], b [B, L])`` of ``data``
    (:func:`normal_equations`, formed here unless given) and the shared greedy step's
    split-half standard error from them (:func:`greedy_step_noise`, a float relative to
    ``|w_a|``, at the current weights: call it before the solve), so that the step that
    follows solves the same equations, formed once.  Beyond the paper, as
    :func:`greedy_step_noise`."""
    H, b = normal_equations(ctrl, data, every) if equations is None else equations
    return (H, b), greedy_step_noise(ctrl, data, H, b, rcond)


def shrinkage(move: float, noise: float) -> float:
    r"""The fraction of the greedy step taken with ``trainer.improve_shrink``:
    ``max(0, 1 - (s / m)^2)`` for the step's move ``m = |w_a' - w_a| / |w_a|`` and its
    standard error ``s`` (:func:`greedy_step_noise`), the positive-part James-Stein
    estimator of the step (James and Stein 1961; Baranchik 1964) in its form with the
    total variance ``(s |w_a|)^2``, shrunk towards the current policy: a step several
    times its error is taken nearly whole, one within its error not at all.  Beyond the
    paper, as a guard of approximate policy iteration against the evaluation's error.
    ``1`` where ``s`` is not known (``NaN``: a half kept no episode), ``0`` where there is
    no step (``m = 0`` or not finite)."""
    if not math.isfinite(move) or move <= 0:
        return 0.0
    if math.isnan(noise):
        return 1.0
    return max(0.0, 1.0 - (noise / move) ** 2)


def improve_shrunk(ctrl, data: list, every: int, rcond: float, step: float = 1.0):
    r""":func:`improve_off_policy` shared over the batch with the actor's step shrunk by
    its standard error (``trainer.improve_shrink``): the normal equations formed once,
    :func:`greedy_step_noise` from them before the solve, the critic and the greedy
    policy ``w_a'`` solved, and the actor moved :func:`shrinkage` times ``step`` of the
    way to ``w_a'``.  Returns ``(rank [B], w_a' [B, l_a], fraction, move, noise)``."""
    equations, noise = equations_and_noise(ctrl, data, every, rcond)
    w_a = ctrl.actor.weight.detach().clone()
    rank, greedy = improve_off_policy(ctrl, data, every, rcond, False, True, step, equations)
    move = float(relative_gap(greedy[:1], w_a[:1]))  # greedy_gap's measure, robot 0's
    fraction = shrinkage(move, noise)
    if fraction > 0:  # (no robot kept: greedy NaN, move NaN, the weights stay)
        with torch.no_grad():
            ctrl.actor.weight.copy_(damped(w_a, greedy, fraction * step))
    return rank, greedy, fraction, move, noise


def improve_off_policy(
    ctrl,
    data: list,
    every: int,
    rcond: float,
    actor: bool = True,
    shared: bool = False,
    step: float = 1.0,
    equations: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    r"""One policy-iteration step from the episodes ``data``: the least-squares solution
    nearest the current ``[w_c, w_a]`` (:func:`normal_equations`,
    :func:`~ftadp_torch.optim.tikhonov` at ``rcond``) into the critic and, with
    ``actor``, the actor, in place (``step < 1``: the actor moves that fraction of the
    way from ``w_a`` to ``w_a'``, :func:`~ftadp_torch.episodes.damped`; the critic takes
    ``w_c``, the value of the policy the data evaluated).  ``shared``: one policy for the
    batch, the robots' equations summed (robot 0's weights the current ones) and the one
    solution given to every robot (``trainer.improve_shared``: the batch as parallel
    data collection).  Returns the number of directions the windows excite, per robot
    ``[B]`` (of ``l_c + l_a``; with ``shared``, the batch's, repeated), and the greedy
    policy's weights ``w_a'`` ``[B, l_a]`` (taken by the actor with ``actor``; ``NaN``
    for a robot with no episode kept, with ``shared`` for all where no robot has one:
    its weights stay as they are).  ``equations``: the episodes' normal equations
    ``(H, b)`` where the caller has formed them (:func:`normal_equations` of ``data``)."""
    if not data:
        raise ValueError("no recorded episodes to improve the policy from")
    lc = ctrl.critic.n_features
    H, b = normal_equations(ctrl, data, every) if equations is None else equations
    used = torch.stack([keep for *_, keep in data]).any(0)  # [B]
    with torch.no_grad():
        w = torch.cat((ctrl.critic.fit_weight(), ctrl.actor.weight), -1)
        if shared:
            B = w.shape[0]
            H, b, w = H.sum(0, keepdim=True), b.sum(0, keepdim=True), w[:1]
        w, rank = nearest_solution(H, b, w, rcond)
        if shared:
            w, rank, used = w.expand(B, -1), rank.expand(B), used.any().expand(B)
        ctrl.critic.take_fit(w[:, :lc])  # (unchanged where no data: H = 0)
        if actor:
            ctrl.actor.weight.copy_(damped(ctrl.actor.weight, w[:, lc:], step))
        greedy = torch.where(used.unsqueeze(-1), w[:, lc:], float("nan"))
    return rank, greedy
