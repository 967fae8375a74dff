import math

import numpy as np
import pytest
import torch
from helpers import LQR_A, LQR_B, linear_controller, window_residual, wmr_controller
from scipy.linalg import solve_continuous_are

from ftadp_torch.controller import ProbingNoise, sig
from ftadp_torch.cost import saturation_cost
from ftadp_torch.networks import Critic
from ftadp_torch.sim import Simulator, simulate


def test_sig_finite_at_zero():
    z = torch.tensor([-2.0, -1e-300, 0.0, 1e-300, 3.0], requires_grad=True)
    y = sig(z, 0.5)
    assert torch.equal(y[2], torch.tensor(0.0))
    assert torch.allclose(
        y[[0, 4]], torch.tensor([-math.sqrt(2), math.sqrt(3)]), rtol=1e-15, atol=0
    )
    (g,) = torch.autograd.grad(y.sum(), z)
    assert torch.isfinite(g).all() and g[2] == 0


def test_sig_equals_the_power_to_its_rounding():
    """``sig(z, p)`` (taken as ``exp(p log|z|)``) against ``math.pow`` over thirty decades
    of ``|z|`` either side of 1 and exponents in (0, 1], as a float and as a tensor.  The
    bound: ``log`` and ``exp`` within an ulp each, so ``p log|z|`` carries an absolute
    error of about ``|p log|z|| 2^-52`` (plus its own rounding), which ``exp`` turns into
    a relative one; ``math.pow`` within an ulp: ``(|p ln|z|| + 5) 2^-52``."""
    z = torch.cat([torch.logspace(-30, 30, 241, dtype=torch.float64), torch.tensor([0.7])])
    z = torch.cat([z, -z])
    for p in (0.5, 0.3, 0.8, 0.999, 1 / 3):
        for pp in (p, torch.tensor(p, dtype=torch.float64)):
            y = sig(z, pp)
            ref = torch.tensor([math.copysign(math.pow(abs(v), p), v) for v in z.tolist()],
                               dtype=torch.float64)  # fmt: skip
            bound = (p * z.abs().log().abs() + 5) * 2.0**-52
            assert ((y - ref).abs() / ref.abs() <= bound).all(), p


def test_zero_error_and_huge_error_are_finite_and_bounded():
    plant, ctrl = wmr_controller(batch=3)
    ctrl.reset(3, 0.0)
    xd = ctrl.reference(0.0)
    for y in (xd.expand(3, 2).clone(), torch.full((3, 2), 1e6), torch.full((3, 2), -1e9)):
        for _ in range(60):  # past the IRL window: both laws act
            u = ctrl(0.0, y)
            assert torch.isfinite(u).all() and (u.abs() < ctrl.eps).all()
            assert torch.isfinite(ctrl.critic.weight).all()
            assert torch.isfinite(ctrl.actor.weight).all()
        # 60 calls > the window's 50 steps: the critic's law ran, its residual is there
        assert ctrl.count >= ctrl.window_steps and torch.isfinite(ctrl.last["z_B"]).all()


def test_batch_of_learners_equals_learners_one_by_one():
    B = 4
    x0 = torch.tensor([[0.0, 0.0], [0.3, -0.2], [1.0, 0.4], [-0.2, 0.1]])
    plant, ctrl = wmr_controller(batch=B, seed=3)
    batched = simulate(plant, 0.3, 1e-3, history=x0, controller=ctrl, record_every=10)
    wc, wa = ctrl.critic.weight.clone(), ctrl.actor.weight.clone()
    for i in range(B):
        plant, c1 = wmr_controller(batch=1, seed=3 + i)
        single = simulate(plant, 0.3, 1e-3, history=x0[i : i + 1], controller=c1, record_every=10)
        assert torch.allclose(batched.x[:, i], single.x[:, 0], rtol=1e-11, atol=1e-12)
        assert torch.allclose(wc[i], c1.critic.weight[0], rtol=1e-11, atol=1e-12)
        assert torch.allclose(wa[i], c1.actor.weight[0], rtol=1e-11, atol=1e-12)


def test_residual_and_window_bookkeeping_by_hand():
    # record Gamma, u_hat and the weights each step with learning off, then rebuild z_B (63)
    plant, ctrl = wmr_controller(batch=2, alpha_c=0.0, alpha_a=0.0, delay=0.013)
    sim = Simulator(plant, 1e-3, history=torch.tensor([[0.1, 0.0], [0.5, 0.2]]), controller=ctrl)
    Gs, rs = [], []
    for _ in range(120):
        sim.step()
        G = ctrl.gamma_buf.lag(0).clone()
        z = G[:, :2]
        Gs.append(G)
        rs.append((z * z).sum(-1) + saturation_cost(ctrl.last["u"], ctrl.eps, 1.0))
        assert torch.allclose(rs[-1], ctrl.last["r"], rtol=1e-15, atol=0)
    M, dt, chi, kappa = ctrl.window_steps, ctrl.dt, ctrl.chi, ctrl.kappa
    assert M == 50
    c = dt * torch.exp(-chi * dt * torch.arange(M + 1.0))
    c[0] /= 2
    c[-1] /= 2
    r_win = torch.stack(rs[-M - 1 :])  # oldest first
    integral = (c.unsqueeze(-1) * r_win).sum(0)
    w = ctrl.critic.weight
    dphi = math.exp(-chi * M * dt) * ctrl.critic.features(Gs[-1]) - ctrl.critic.features(Gs[-M - 1])
    z_B = kappa * integral + (w * dphi).sum(-1)
    assert torch.allclose(ctrl.last["z_B"], z_B, rtol=1e-12)
    # the delayed block is psi(t - t1hat), interpolated from the controller's own buffer
    lag = 0.013 / dt  # 13 steps exactly
    assert torch.allclose(Gs[-1][:, 4:8], Gs[-1 - round(lag)][:, 0:4], rtol=1e-15, atol=1e-15)


def lqr_setup(
    alpha_c=500.0, alpha_a=20.0, amplitude=2.0, decay=30.0, seed=0, dt=0.01, correction=True
):
    plant, ctrl = linear_controller(
        dt,
        seed,
        alpha_c=alpha_c,
        alpha_a=alpha_a,
        eta=1.0,
        actor_leak_target="critic",
        probing_correction=correction,
        probing=ProbingNoise(amplitude=amplitude, decay=decay, seed=seed),
    )
    P = solve_continuous_are(np.array(LQR_A), np.array(LQR_B), np.eye(2), np.eye(1))
    return plant, ctrl, torch.tensor([P[0, 0], 2 * P[0, 1], P[1, 1]])


def mean_relative_residual(dt, correction):
    """sum |z_B| / sum (window reward) at the optimal weights under strong probing noise."""
    plant, ctrl, w_star = lqr_setup(
        alpha_c=0.0, alpha_a=0.0, decay=None, dt=dt, correction=correction
    )
    ctrl.critic.weight.data[:] = w_star
    ctrl.actor.weight.data[:] = w_star
    return window_residual(plant, ctrl, dt, [[1.0, -1.0]], 15.0, t_skip=2.0)


def test_probing_correction_leaves_the_true_value_unbiased():
    # With the noise term, z_B = 0 holds for the value of the actor's policy up to the
    # zero-order hold and trapezoid errors, which are first order in dt: halving dt
    # halves the residual.  Without it the residual carries int e^T R e, of the order
    # of the reward itself.
    coarse, fine = mean_relative_residual(0.01, True), mean_relative_residual(0.005, True)
    assert coarse < 0.05
    assert 0.4 < fine / coarse < 0.6, (coarse, fine)
    assert mean_relative_residual(0.01, False) > 0.5


@pytest.mark.slow
def test_linear_case_learns_the_riccati_solution():
    plant, ctrl, w_star = lqr_setup()
    simulate(
        plant, 100.0, 0.01, history=torch.tensor([[1.0, -1.0]]), controller=ctrl, record_every=100
    )
    for w in (ctrl.critic.weight[0], ctrl.actor.weight[0]):
        rel = (w - w_star).norm() / w_star.norm()
        assert rel < 0.02, (w, w_star, rel)


def test_sampled_mode_updates_once_per_window():
    plant, ctrl = wmr_controller(mode="sampled", alpha_a=0.0)
    sim = Simulator(plant, 1e-3, history=torch.zeros(1, 2), controller=ctrl)
    M = ctrl.window_steps
    changes = []
    for k in range(4 * M + 1):
        before = ctrl.critic.weight.clone()
        sim.step()
        if not torch.equal(before, ctrl.critic.weight):
            changes.append(k)
    assert changes == [M, 2 * M, 3 * M, 4 * M]
    assert ctrl.critic_opt.param_groups[0]["dt"] == pytest.approx(ctrl.window)


def _trainable_mlp_run(batch=2, steps=60):
    """The robot's controller with a trainable MLP critic basis; each basis step's inputs,
    parameters before it and gradients are captured."""
    from ftadp_torch.bases import MLPBasis

    plant, ctrl = wmr_controller(batch=batch)
    basis = MLPBasis(4, hidden=(8,), trainable=True, seed=1)
    ctrl.critic = Critic(basis, 2, inputs=("z", "z_delayed"), batch_size=batch, seed=0)
    ctrl.share_basis = False
    ctrl.critic_opt.param_groups[0]["params"] = [ctrl.critic.weight]
    ctrl.set_basis_optimizer(torch.optim.Adam(basis.parameters(), lr=1e-2))
    captured, real = [], ctrl._train_basis

    def spy(G_now, G_old, integral, dV_ft=None):
        assert dV_ft is None  # (ft_value off)
        before = [p.detach().clone() for p in basis.parameters()]
        w_c = ctrl.critic.weight.detach().clone()
        real(G_now, G_old, integral)
        grads = [p.grad.detach().clone() for p in basis.parameters()]
        captured.append((G_now.clone(), G_old.clone(), integral.clone(), w_c, before, grads))

    ctrl._train_basis = spy
    x0 = torch.rand(batch, 2, generator=torch.Generator().manual_seed(3)) * 0.4
    sim = Simulator(plant, 1e-3, history=x0, controller=ctrl)
    for _ in range(steps):
        sim.step()
    ctrl._train_basis = real
    return ctrl, basis, captured


def _bellman_loss(ctrl, basis, params, G_now, G_old, integral, w_c):
    """(51) written out: ``mean(z_B^2) / 2``, ``z_B = kappa int r + w_c' (e^{-chi T}
    phi(now) - phi(T ago))``, the critic's weights held, at the basis parameters given."""
    with torch.no_grad():
        for p, v in zip(basis.parameters(), params):
            p.copy_(v)
        dphi = ctrl.critic.features(G_now) * math.exp(-ctrl.chi * ctrl.window)
        dphi = dphi - ctrl.critic.features(G_old)
        z_B = integral * ctrl.kappa + (w_c * dphi).sum(-1)
        return float(0.5 * (z_B * z_B).mean())


def test_trainable_mlp_basis_gradient_is_that_of_the_bellman_loss():
    """The gradient the basis optimizer steps on equals central finite differences of the
    Bellman loss (51), written out here: h = 1e-6 in float64 leaves a truncation error
    ~h^2 |L'''| and a rounding error ~1e-16 |L| / h, both far below 1e-6 of the
    gradient's largest entry, the tolerance."""
    ctrl, basis, captured = _trainable_mlp_run()
    M = ctrl.window_steps
    assert len(captured) == 60 - M  # one basis step per critic step from the M-th on
    G_now, G_old, integral, w_c, before, grads = captured[-1]
    gen = torch.Generator().manual_seed(0)
    h = 1e-6
    for k, (p0, g) in enumerate(zip(before, grads)):
        scale = float(g.abs().max())
        assert scale > 0  # the gradient reaches every layer
        for _ in range(4):
            i = int(torch.randint(p0.numel(), (1,), generator=gen))
            plus = [q.clone() for q in before]
            minus = [q.clone() for q in before]
            plus[k].view(-1)[i] += h
            minus[k].view(-1)[i] -= h
            fd = (
                _bellman_loss(ctrl, basis, plus, G_now, G_old, integral, w_c)
                - _bellman_loss(ctrl, basis, minus, G_now, G_old, integral, w_c)
            ) / (2 * h)
            assert abs(fd - float(g.view(-1)[i])) <= 1e-6 * scale, (k, i, fd, g.view(-1)[i])


def test_trainable_mlp_basis_lowers_the_bellman_loss():
    """A basis step descends the Bellman loss by what its gradient predicts: Adam's first
    step is ``lr g / (|g| + eps)``, so the loss falls by ``lr sum g^2 / (|g| + eps)`` to
    first order.  At lr = 1e-9 the second-order rest is ~lr |H| n / |g| of it and the
    rounding of L ~ 30 (3e-15 against a fall of ~1e-8) ~3e-7: 1e-4 holds both."""
    ctrl, basis, captured = _trainable_mlp_run(steps=55)
    G_now, G_old, integral, w_c, _, _ = captured[-1]
    start = [p.detach().clone() for p in basis.parameters()]
    loss0 = _bellman_loss(ctrl, basis, start, G_now, G_old, integral, w_c)
    lr, eps = 1e-9, 1e-12
    ctrl.set_basis_optimizer(torch.optim.Adam(basis.parameters(), lr=lr, eps=eps))
    with torch.no_grad():
        ctrl.critic.weight.copy_(w_c)  # the critic's law moved it after the capture
    ctrl._train_basis(G_now, G_old, integral)
    grads = [p.grad.detach().clone() for p in basis.parameters()]
    after = [p.detach().clone() for p in basis.parameters()]
    loss1 = _bellman_loss(ctrl, basis, after, G_now, G_old, integral, w_c)
    predicted = lr * sum(float((g * g / (g.abs() + eps)).sum()) for g in grads)
    assert loss0 > 0 and predicted > 0
    assert loss0 - loss1 == pytest.approx(predicted, rel=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_inputs_stay_strictly_below_eps_in_float32_and_float64(dtype):
    """tanh rounds to 1 beyond a few units in float32 (9.1) and float64 (19.1): the clamp
    of the argument at max_preactivation keeps |u| < eps strictly at any error, so the
    saturation cost atanh(u/eps) stays finite, also with probing noise on top."""
    assert torch.tanh(torch.tensor(10.0, dtype=torch.float32)) == 1.0  # what the clamp is for
    plant, ctrl = wmr_controller(batch=3)
    plant.to(dtype)
    ctrl.to(dtype)
    ctrl.probing = ProbingNoise(amplitude=5.0, seed=1).to(dtype)
    ctrl.reset(3, 0.0)
    y = torch.tensor([[1e6, -1e6], [-3e4, 2e4], [50.0, -80.0]], dtype=dtype)
    for k in range(60):
        u = ctrl(k * 1e-3, y)
        assert u.dtype == dtype and (u.abs() < ctrl.eps).all()
        assert torch.isfinite(saturation_cost(u, ctrl.eps)).all()
