import math

import pytest
import torch

from ftadp_torch.optim import ActorLaw, CriticIRL, actor_gradient, actor_rate, critic_irl_rate


def test_critic_rate_closed_form_and_autograd():
    B, l = 4, 6
    dphi = torch.randn(B, l)
    w = torch.randn(B, l, requires_grad=True)
    integral = torch.randn(B)
    kappa, alpha = 0.7, 0.13
    z_B = kappa * integral + (w * dphi).sum(-1)
    # by hand, robot by robot: -alpha * dphi * z_B / (1 + |dphi|^2)^2
    hand = torch.stack(
        [-alpha * dphi[i] * z_B[i] / (1 + float(dphi[i] @ dphi[i])) ** 2 for i in range(B)]
    )
    rate = critic_irl_rate(dphi, z_B.detach(), alpha)
    assert torch.allclose(rate, hand, rtol=1e-14, atol=0)
    # autograd: the rate is minus alpha times grad(Z_B) / (1 + |dphi|^2)^2, Z_B = z_B^2 / 2
    (g,) = torch.autograd.grad((0.5 * z_B**2).sum(), w)
    norm = (1 + (dphi * dphi).sum(-1, keepdim=True)) ** 2
    assert torch.allclose(rate, -alpha * g / norm, rtol=1e-13)


def test_critic_optimizer_step_and_mask():
    w = torch.randn(3, 5)
    w0 = w.clone()
    opt = CriticIRL([w], lr=0.5, dt=0.01)
    dphi, zb = torch.randn(3, 5), torch.randn(3)
    opt.step(delta_phi=dphi, residual=zb, mask=torch.tensor([True, False, True]))
    expected = w0 + 0.01 * critic_irl_rate(dphi, zb, 0.5)
    assert torch.allclose(w[[0, 2]], expected[[0, 2]], rtol=1e-15)
    assert torch.equal(w[1], w0[1])


def actor_chain(w_a, Jz, Xi, ft, eps, a_c):
    A = torch.matmul(Xi, (torch.bmm(w_a.unsqueeze(1), Jz).squeeze(1) + ft).unsqueeze(-1))
    A = A.squeeze(-1)
    u_hat = -eps * torch.tanh(A)
    u1 = -eps * torch.tanh(a_c)
    return A, u_hat - u1


def test_actor_gradient_closed_form_and_autograd():
    B, l, n, m, eps = 3, 7, 2, 2, 2.5
    Jz = torch.randn(B, l, n)
    Xi = torch.randn(1, m, n)
    ft = torch.randn(B, n)
    a_c = torch.randn(B, m)
    R = torch.diag(torch.tensor([1.0, 2.5]))
    w_a = torch.randn(B, l, requires_grad=True)
    A, z_u = actor_chain(w_a, Jz, Xi, ft, eps, a_c)
    half_Zu = 0.5 * torch.einsum("bi,ij,bj->b", z_u, R, z_u)
    (auto,) = torch.autograd.grad(half_Zu.sum(), w_a)
    sech2 = 1 / torch.cosh(A.detach()) ** 2
    closed = actor_gradient(Jz, Xi, sech2, R, z_u.detach(), eps)
    assert torch.allclose(closed, auto, rtol=1e-12, atol=1e-14)
    # by hand for robot 0: -eps * Jz Xi^T (sech^2 * R z_u)
    hand0 = -eps * Jz[0] @ Xi[0].T @ (sech2[0] * (R @ z_u[0].detach()))
    assert torch.allclose(closed[0], hand0, rtol=1e-13)


def test_actor_law_from_p_grad_equals_explicit():
    B, l, n, m, eps = 2, 4, 2, 1, 1.3
    Jz, Xi, ft, a_c = (
        torch.randn(B, l, n),
        torch.randn(1, m, n),
        torch.randn(B, n),
        torch.randn(B, m),
    )
    R = torch.eye(m)
    w1 = torch.randn(B, l, requires_grad=True)
    w2 = w1.detach().clone()
    A, z_u = actor_chain(w1, Jz, Xi, ft, eps, a_c)
    (0.5 * (z_u * z_u).sum()).backward()
    ActorLaw([w1], lr=0.12, dt=1e-3, eta=0.3).step()
    grad = actor_gradient(Jz, Xi, 1 - torch.tanh(A.detach()) ** 2, R, z_u.detach(), eps)
    ActorLaw([w2], lr=0.12, dt=1e-3, eta=0.3).step(grad=grad)
    assert torch.allclose(w1.detach(), w2, rtol=1e-13)
    # the leakage target
    t = torch.randn(B, l)
    assert torch.allclose(
        actor_rate(grad, w2, 0.1, 0.5, t), -0.1 * (grad + 0.5 * (w2 - t)), rtol=1e-14, atol=1e-15
    )


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda w: CriticIRL([w], lr=-1.0, dt=0.1), "alpha_c must be"),
        (lambda w: CriticIRL([w], lr=1.0, dt=0.0), "dt must be"),
        (lambda w: ActorLaw([w], lr=math.nan, dt=0.1), "alpha_a must be"),
        (lambda w: ActorLaw([w], lr=1.0, dt=0.1, eta=-2), "eta must be"),
    ],
)
def test_hyperparameters_validated(make, match):
    with pytest.raises(ValueError, match=match):
        make(torch.zeros(1, 2))


def test_state_dict_round_trip():
    w = torch.zeros(1, 3)
    opt = ActorLaw([w], lr=0.12, dt=1e-3, eta=0.05)
    sd = opt.state_dict()
    other = ActorLaw([torch.zeros(1, 3)], lr=9.0, dt=1.0, eta=1.0)
    other.load_state_dict(sd)
    g = other.param_groups[0]
    assert (g["lr"], g["dt"], g["eta"]) == (0.12, 1e-3, 0.05)
    c = CriticIRL([w], lr=0.13, dt=0.05)
    c2 = CriticIRL([torch.zeros(1, 3)], lr=1.0, dt=1.0)
    c2.load_state_dict(c.state_dict())
    assert (c2.param_groups[0]["lr"], c2.param_groups[0]["dt"]) == (0.13, 0.05)


def test_critic_step_with_a_closure_is_the_law():
    # (52) is the gradient flow of sum_b z_B^2 / (2 (1 + |dphi|^2)^2), the normaliser held
    # fixed: Optimizer.step(closure) with that loss gives the explicit step to rounding
    B, l = 4, 6
    torch.manual_seed(1)
    dphi, reward = torch.randn(B, l, dtype=torch.float64), torch.randn(B, dtype=torch.float64)
    w1 = torch.randn(B, l, dtype=torch.float64, requires_grad=True)
    w2 = w1.detach().clone()
    opt1 = CriticIRL([w1], lr=0.7, dt=0.01)
    norm = (1 + (dphi * dphi).sum(-1)) ** 2

    def closure():
        opt1.zero_grad()
        z_B = (w1 * dphi).sum(-1) + reward
        loss = (0.5 * z_B * z_B / norm).sum()
        loss.backward()
        return loss

    loss = opt1.step(closure)
    z_B2 = (w2 * dphi).sum(-1) + reward
    assert torch.allclose(loss, (0.5 * z_B2 * z_B2 / norm).sum(), rtol=1e-14)
    CriticIRL([w2], lr=0.7, dt=0.01).step(delta_phi=dphi, residual=z_B2)
    assert torch.allclose(w1.detach(), w2, rtol=1e-13, atol=0)


def test_actor_step_with_a_closure_returns_its_loss():
    w = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    target = torch.randn(2, 3, dtype=torch.float64)
    w0 = w.detach().clone()
    opt = ActorLaw([w], lr=0.5, dt=0.1)

    def closure():
        opt.zero_grad()
        loss = 0.5 * ((w - target) ** 2).sum()
        loss.backward()
        return loss

    loss = opt.step(closure)
    assert torch.allclose(loss, 0.5 * ((w0 - target) ** 2).sum(), rtol=1e-14, atol=0)
    assert torch.allclose(w.detach(), w0 - 0.1 * 0.5 * (w0 - target), rtol=1e-14)


@pytest.mark.parametrize("law", [CriticIRL, ActorLaw])
def test_laws_refuse_what_they_cannot_serve(law):
    kw = dict(lr=0.1, dt=0.01)
    with pytest.raises(ValueError, match="exactly one weight tensor"):
        law([torch.zeros(1, 2), torch.zeros(1, 3)], **kw)
    with pytest.raises(ValueError, match=r"\[B, l\] weight tensor, got \[3\]"):
        law([torch.zeros(3)], **kw)
    with pytest.raises(ValueError, match="not parameter groups"):
        law([{"params": [torch.zeros(1, 2)]}], **kw)
    opt = law([torch.zeros(1, 2)], **kw)
    with pytest.raises(ValueError, match="no second group"):
        opt.add_param_group({"params": [torch.zeros(1, 2)]})
    with pytest.raises(TypeError, match="closure"):
        opt.step(torch.zeros(1, 2))  # data given positionally, where the closure goes


def test_critic_step_checks_the_shape():
    opt = CriticIRL([torch.zeros(2, 3)], lr=0.1, dt=0.01)
    with pytest.raises(ValueError, match=r"delta_phi is \[2, 4\], the weights \[2, 3\]"):
        opt.step(delta_phi=torch.zeros(2, 4), residual=torch.zeros(2))
