r"""The weight laws as ``torch.optim.Optimizer`` s: the critic's IRL law (52)/(65) and the
actor's law (68).  Both are continuous-time flows; ``step`` integrates them over ``dt``
(forward Euler).  The maths are the pure functions beside the classes."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import Tensor
from torch.optim import Optimizer

from .systems.base import linear_rows, rowsum


def critic_irl_rate(
    delta_phi: Tensor, residual: Tensor, alpha_c: float, robots: int = 0, sq: Tensor | None = None
) -> Tensor:
    r"""The critic flow (52)/(65), normalised gradient descent on ``Z_B = z_B^2 / 2`` (51):

    .. math::
        \dot w_c = -\alpha_c\,
        \frac{\Delta\varphi\, \hat z_B}{(1 + \Delta\varphi^T\Delta\varphi)^2}

    ``delta_phi [B, l]``, ``residual`` ``z_B [B]``; returns ``[B, l]``.  ``robots=-1``:
    the robots-innermost ``delta_phi [l, B]`` (then ``[l, B]``); ``sq [B]``:
    ``Delta_phi^T Delta_phi`` where the caller has it (the rows step sums it row by row).

    Deviation from the paper (SPEC section 4): (52) prints
    ``+alpha_c Delta_phi Delta_phi^T z_B / ||1 + Delta_phi^T Delta_phi||^2``, a matrix
    times a scalar with the ascent sign; the text says gradient descent on (51), and
    ``dZ_B/dw_c = z_B Delta_phi``, which is the form above.
    """
    f = -1 if robots == 0 else 0  # the features' axis
    norm = 1.0 + ((delta_phi * delta_phi).sum(f) if sq is None else sq)
    return (-alpha_c) * delta_phi * (residual / (norm * norm)).unsqueeze(f)


def critic_replay_rate(delta_phi: Tensor, target: Tensor, w_c: Tensor, alpha_c: float) -> Tensor:
    r"""The experience-replay term of the critic flow (concurrent learning; Modares, Lewis
    and Naghibi-Sistani, Automatica 2014): the law (52)/(65) summed over a stack of
    recorded windows ``j``, each residual taken with the *current* weights,

    .. math:: \dot w_c \mathrel{+}= -\frac{\alpha_c}{P} \sum_{j=1}^{P}
              \frac{\Delta\varphi_j\,(\kappa I_j + w_c^T\Delta\varphi_j)}
                   {(1 + \Delta\varphi_j^T\Delta\varphi_j)^2},

    so that the recorded regressors, once they span the features (the stack's rank
    condition), make the weights converge without persistent excitation.
    ``delta_phi [P, B, l]`` (the stack), ``target [P, B]`` (``kappa I_j``, the scaled
    reward integrals), ``w_c [B, l]``; returns ``[B, l]``.  Each term is
    :func:`critic_irl_rate` (one source of the law).  Empty slots hold zeros and add
    nothing.  The sum is divided by the stack's size ``P`` (Modares et al. sum it with a
    gain of their own): each term's gain is at most ``alpha_c / 4``, so the forward-Euler
    step of the law stays stable for ``alpha_c dt < 8`` whatever ``P``."""
    P, B, l = delta_phi.shape
    residual = target + (delta_phi * w_c).sum(-1)  # [P, B]
    rate = critic_irl_rate(delta_phi.reshape(P * B, l), residual.reshape(P * B), alpha_c)
    return rate.reshape(P, B, l).sum(0) / P


def replay_least_squares(
    delta_phi: Tensor, target: Tensor, rcond: float = 1e-6
) -> tuple[Tensor, Tensor, Tensor]:
    r"""The least-squares form of the replay term, set up once per stack: with
    ``H = Phi^T Phi / P`` and ``b = Phi^T (kappa I) / P`` over the stack ``Phi [P, l]`` of
    each robot and the Tikhonov term ``mu = rcond max eig(H)``,
    ``(A, c) = ((H + mu I)^{-1} H, (H + mu I)^{-1} b)``.  Then
    :func:`critic_replay_ls_rate` is ``-gain (w - w_LS)`` in the directions the stack
    excites well (eigenvalues ``lambda >> mu``), ``w_LS`` the least-squares solution of
    the stack's equations ``kappa I_j + w^T Delta_phi_j = 0``, slowed by
    ``lambda / (lambda + mu)`` in the weakly excited ones (which a plain inverse would
    fit to the equations' noise) and zero in the unexcited ones.  ``delta_phi
    [P, B, l]``, ``target [P, B]``; returns ``A [B, l, l]``, ``c [B, l]`` and the number
    of directions excited above ``mu`` ``[B]`` (the stack's rank at ``rcond``)."""
    P = delta_phi.shape[0]
    Phi = delta_phi.transpose(0, 1)  # [B, P, l]
    H = Phi.transpose(1, 2) @ Phi / P
    b = (Phi.transpose(1, 2) @ target.T.unsqueeze(-1)) / P  # [B, l, 1]
    return tikhonov(H, b.squeeze(-1), rcond)


def tikhonov(H: Tensor, b: Tensor, rcond: float) -> tuple[Tensor, Tensor, Tensor]:
    r"""The regularised normal equations of ``kappa I_j + w^T Delta_phi_j = 0``: from
    ``H = sum Delta_phi Delta_phi^T`` ``[B, l, l]`` and ``b = sum Delta_phi kappa I_j``
    ``[B, l]`` (any common scale), ``(A, c) = ((H + mu I)^{-1} H, (H + mu I)^{-1} b)``
    with ``mu = rcond max eig(H)``, and the number of eigenvalues above ``mu`` ``[B]``.
    ``w - (A w + c)`` is the least-squares solution nearest ``w`` (Tikhonov towards
    ``w``): the excited directions solved, the unexcited ones kept."""
    lam, V = torch.linalg.eigh(H)
    lam = lam.clamp(min=0.0)
    mu = rcond * lam[:, -1:] + torch.finfo(H.dtype).tiny  # [B, 1]
    A = (V * (lam / (lam + mu)).unsqueeze(1)) @ V.transpose(1, 2)
    c = ((V * (1.0 / (lam + mu)).unsqueeze(1)) @ (V.transpose(1, 2) @ b.unsqueeze(-1))).squeeze(-1)
    return A, c, (lam > mu).sum(-1)


def critic_replay_ls_rate(A: Tensor, c: Tensor, w_c: Tensor, gain: float) -> Tensor:
    r"""``w_c' += -gain (A w_c + c)`` (:func:`replay_least_squares`'s ``A, c``): the critic relaxes
    to the least-squares solution of the replayed IRL equations at the rate ``gain``
    (1/s) in every excited direction, whatever the stack's conditioning (the gradient
    form :func:`critic_replay_rate` moves each direction at its own eigenvalue's rate).
    Forward Euler is stable for ``gain dt < 2``.  ``A [B, l, l]``, ``c, w_c [B, l]``."""
    return (torch.bmm(A, w_c.unsqueeze(-1)).squeeze(-1) + c) * (-gain)


def apply_rate(p: Tensor, rate: Tensor, mask: Tensor | None, dt: float, robots: int = 0) -> None:
    """One forward-Euler step of a law, in place: ``p += dt * rate`` where ``mask [B]``
    (bool) is True (all robots for ``None``); a frozen robot keeps its weights exactly,
    even where its rate is not finite (a ``where``, not a product).  ``robots``: the axis
    of ``p`` and ``rate`` that holds the robots, ``0`` (``[B, l]``) or ``-1`` (the
    robots-innermost ``[l, B]``).  The laws' ``step`` and the fused steps
    (:mod:`ftadp_torch.step`, :mod:`ftadp_torch.rows`) all end in it."""
    if mask is not None:
        m = mask.unsqueeze(-1) if robots == 0 else mask
        rate = torch.where(m, rate, 0.0)
    p.add_(rate, alpha=dt)


def actor_gradient(
    Jz: Tensor | Callable[[Tensor], Tensor],
    Xi: Tensor,
    sech2: Tensor,
    R: Tensor,
    z_u: Tensor,
    eps: float,
    robots: int = 0,
) -> Tensor:
    r"""``d(Z_u / 2)/d w_a`` of (67), ``[B, l]``, written out:

    with ``A_a = Xi (Jz^T w_a + l1 sig(z)^{2b-1})`` and ``u_hat = -eps tanh(A_a)``,

    .. math:: \frac{\partial (\tfrac12 z_u^T R z_u)}{\partial w_a}
              = -\varepsilon\, J_z\, \Xi^T \big(\mathrm{sech}^2(A_a) \odot R z_u\big)

    ``Jz = d phi_a / d z`` ``[B, l, n]`` (or the product ``v -> J_z v`` as a function:
    a basis's closed form, :meth:`~ftadp_torch.bases.Basis.products`), ``Xi`` ``[B or 1,
    m, n]``, ``sech2 [B, m]``,
    ``R [m, m]``, ``z_u [B, m]``.  This is (68)'s ``Xi' dphi_a/dGamma sech^2(.) z_u``
    with ``Xi' = R Xi`` (SPEC section 5), with the factor ``-eps`` that the paper drops
    (the derivative of ``-eps tanh``; it also fixes the sign, as in (52)).

    ``robots=-1``: the robots-innermost form of the rows step, ``sech2`` and ``z_u [m,
    B]``, ``Xi [m, n]``, ``Jz`` the product ``[n, B] -> [l, B]``; ``[l, B]``.  The small
    products are sums of rows over the matrices' entries
    (:func:`~ftadp_torch.systems.base.linear_rows`): pointwise loops over the robots
    where compiled.
    """
    if robots != 0:
        zu, s2 = z_u.unbind(0), sech2.unbind(0)
        m = len(zu)
        v = [s2[k] * rowsum([R[k][i] * zu[i] for i in range(m)]) for k in range(m)]
        return Jz(torch.stack(linear_rows(v, Xi))) * (-eps)  # J_z Xi^T (sech^2 R z_u)
    v = sech2 * (z_u @ R.T)  # [B, m]
    xi_t_v = torch.matmul(v.unsqueeze(1), Xi).squeeze(1)  # [B, n] = (Xi^T v)^T
    if callable(Jz):
        return (-eps) * Jz(xi_t_v)
    return (-eps) * torch.bmm(Jz, xi_t_v.unsqueeze(-1)).squeeze(-1)


def actor_rate(
    grad: Tensor, w_a: Tensor, alpha_a: float, eta: float, target: Tensor | None = None
) -> Tensor:
    r"""The actor flow (68): ``w_a' = -alpha_a (d(Z_u/2)/d w_a + eta (w_a - target))``,
    ``[B, l]``.  ``target = None`` is the paper's leakage towards zero.  ``alpha_a`` and
    ``eta`` may be tensors (a compiled step's inputs): the leakage is then always in the
    sum (``eta = 0`` adds exact zeros), so a change of ``eta`` changes no graph."""
    if isinstance(eta, int | float) and not eta:
        return (-alpha_a) * grad
    leak = w_a if target is None else w_a - target
    return (-alpha_a) * (grad + eta * leak)


def _check(name: str, value: float, low: float = 0.0, strict: bool = False) -> float:
    value = float(value)
    ok = value > low if strict else value >= low
    if not ok or value != value or value == float("inf"):
        rel = ">" if strict else ">="
        raise ValueError(f"{name} must be a finite number {rel} {low}, got {value}")
    return value


def _one_weight(name: str, params: Iterable[Tensor]) -> list[Tensor]:
    """The single ``[B, l]`` weight tensor a law serves: the law's rate has the shape of
    ``Delta_phi``/``grad`` (one row per robot), so it cannot be shared by several tensors."""
    params = list(params)
    if params and isinstance(params[0], dict):
        raise ValueError(f"{name} takes one weight tensor, not parameter groups")
    if len(params) != 1:
        raise ValueError(
            f"{name} serves exactly one weight tensor [B, l] (its rate is one row per "
            f"robot), got {len(params)}; give each weight its own optimizer"
        )
    (p,) = params
    if not isinstance(p, Tensor) or p.ndim != 2:
        shape = list(p.shape) if isinstance(p, Tensor) else type(p).__name__
        raise ValueError(f"{name} needs a [B, l] weight tensor, got {shape}")
    return params


def _closure_loss(closure: Callable[[], Tensor] | None) -> Tensor | None:
    if closure is None:
        return None
    if not callable(closure):
        raise TypeError(
            "step's first argument is Optimizer.step's closure; give the law's data as "
            "keywords (step(delta_phi=..., residual=...), step(grad=...))"
        )
    with torch.enable_grad():
        return closure()


class _OneWeightLaw(Optimizer):
    """A law on one ``[B, l]`` weight tensor: its parameter list is checked
    (:func:`_one_weight`) and no second group can be added."""

    def __init__(self, params: Iterable[Tensor], defaults: dict):
        super().__init__(_one_weight(type(self).__name__, params), defaults)

    def add_param_group(self, param_group: dict) -> None:
        if self.param_groups:
            raise ValueError(
                f"{type(self).__name__} serves exactly one weight tensor; no second group"
            )
        super().add_param_group(param_group)


class CriticIRL(_OneWeightLaw):
    r"""The critic's IRL law (52)/(65):
    ``w_c <- w_c + dt * (-lr Delta_phi z_B / (1 + Delta_phi^T Delta_phi)^2)``.

    ``lr`` is ``alpha_c``; ``dt`` the span the flow is integrated over per ``step``: the
    simulation step in the sliding-window mode, the window T in the sampled mode.  It
    serves one weight tensor ``w_c [B, l]`` (the rate is one row per robot); another
    parameter list is refused.

    ``step(delta_phi=, residual=, mask=None, replay=None)`` takes ``Delta_phi [B, l]``
    (47) and ``z_B [B]`` (63); ``mask [B]`` (bool) freezes the learners where it is
    False; ``replay(w, group)`` the rate of a replay term at the weights ``w`` with the
    group's hyperparameters (:func:`critic_replay_rate`, :func:`critic_replay_ls_rate`).

    ``step(closure)`` (``torch.optim``'s form): the closure returns a loss after its
    ``backward()`` and the law follows ``-lr * w.grad``.  (52) is the gradient flow of
    the normalised Bellman loss ``sum_b z_B^2 / (2 (1 + |Delta_phi|^2)^2)`` with the
    normaliser held fixed, so a closure that returns that loss gives the same step.
    """

    def __init__(self, params: Iterable[Tensor], lr: float, dt: float):
        defaults = dict(lr=_check("alpha_c", lr), dt=_check("dt", dt, strict=True))
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(  # type: ignore[override]
        self,
        closure: Callable[[], Tensor] | None = None,
        *,
        delta_phi: Tensor | None = None,
        residual: Tensor | None = None,
        mask: Tensor | None = None,
        replay: Callable[[Tensor, dict], Tensor] | None = None,
    ) -> Tensor | None:
        loss = _closure_loss(closure)
        group = self.param_groups[0]
        (p,) = group["params"]
        if delta_phi is not None and residual is not None:
            if delta_phi.shape != p.shape:
                raise ValueError(
                    f"delta_phi is {list(delta_phi.shape)}, the weights {list(p.shape)}"
                )
            rate = critic_irl_rate(delta_phi, residual, group["lr"])
        elif delta_phi is None and residual is None and p.grad is not None:
            rate = -group["lr"] * p.grad
        else:
            raise ValueError(
                "CriticIRL.step needs delta_phi= and residual=, or a closure (or a "
                "backward()) that sets the weights' grad"
            )
        if replay is not None:  # the replay term's rate at these weights
            rate = rate + replay(p, group)
        apply_rate(p, rate, mask, group["dt"])
        return loss


class ActorLaw(_OneWeightLaw):
    r"""The actor's law (68): ``w_a <- w_a + dt * (-lr (grad + eta w_a))``.

    ``lr`` is ``alpha_a``, ``eta >= 0`` the leakage.  It serves one weight tensor
    ``w_a [B, l]``; another parameter list is refused.  ``step(grad=, mask=, target=)``:
    with ``target`` (e.g. the critic's weights) the leakage pulls towards it instead of
    towards zero (an option beyond the paper: (68) only moves the directions of w_a that
    change u, and its leakage to zero biases the fixed point; leaking to the critic makes
    ``w_a = w_c`` the fixed point and settles the directions that u does not see).
    ``grad`` is ``d(Z_u/2)/d w_a`` ``[B, l]``: given explicitly (the closed form
    :func:`actor_gradient`), or taken from ``w_a.grad`` after an autograd backward pass
    (``step(closure)``, ``torch.optim``'s form: the closure returns ``Z_u / 2`` after its
    ``backward()``; the loss is returned).
    """

    def __init__(self, params: Iterable[Tensor], lr: float, dt: float, eta: float = 0.0):
        defaults = dict(
            lr=_check("alpha_a", lr), dt=_check("dt", dt, strict=True), eta=_check("eta", eta)
        )
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(  # type: ignore[override]
        self,
        closure: Callable[[], Tensor] | None = None,
        *,
        grad: Tensor | None = None,
        mask: Tensor | None = None,
        target: Tensor | None = None,
    ) -> Tensor | None:
        loss = _closure_loss(closure)
        group = self.param_groups[0]
        (p,) = group["params"]
        g = grad if grad is not None else p.grad
        if g is None:
            raise ValueError(
                "ActorLaw.step needs grad=, or a closure (or a backward()) that sets w_a.grad"
            )
        rate = actor_rate(g, p, group["lr"], group["eta"], target)
        apply_rate(p, rate, mask, group["dt"])
        return loss
