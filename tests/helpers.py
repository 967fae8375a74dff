"""Builders shared by the tests."""

from __future__ import annotations

import math

import torch

from ftadp_torch.bases import PolynomialBasis
from ftadp_torch.bench import CFG
from ftadp_torch.controller import FTADPController, ProbingNoise
from ftadp_torch.networks import Actor, Critic
from ftadp_torch.systems import (
    ConstantReference,
    LinearSystem,
    SinusoidReference,
    WheeledMobileRobot,
)

#: the linear plant of SPEC section 9's LQR check, ``x' = A x + B u``
LQR_A = [[0.0, 1.0], [-1.0, -2.0]]
LQR_B = [[0.0], [1.0]]


def wmr_controller(batch=1, seed=0, delay=0.5, basis_required=None, **kw):
    plant = WheeledMobileRobot(delay=delay)
    basis = PolynomialBasis(4, 2, required=basis_required)
    inputs = ("z", "z_delayed")
    critic = Critic(basis, 2, inputs=inputs, batch_size=batch, seed=seed)
    actor = Actor(basis, 2, inputs=inputs, batch_size=batch, seed=seed + 10_000)
    args = dict(CFG)  # the benchmark's default controller settings
    args.update(kw)
    ctrl = FTADPController(
        WheeledMobileRobot(delay=delay), SinusoidReference(), critic, actor, **args
    )
    return plant, ctrl


def linear_controller(dt: float, seed: int = 0, **kw):
    """``(plant, controller)`` of the LQR check: the linear plant, regulation, a quadratic
    basis on z, b = 1, eps = 100 (the penalty (9) is ``u^T R u`` to O(u^2 / eps^2)),
    chi = 0, kappa = 1, T = 0.5 s, no delay; ``kw`` sets the rest (rates, l1, probing)."""
    plant = LinearSystem(LQR_A, LQR_B)
    basis = PolynomialBasis(2, 2)
    critic = Critic(basis, 2, inputs=("z",), seed=seed)
    actor = Actor(basis, 2, inputs=("z",), seed=seed + 100)
    args = dict(eps=100.0, b=1.0, l1=0.0, chi=0.0, kappa=1.0, window=0.5, delay_estimate=0.0)
    args.update(kw)
    ctrl = FTADPController(plant, ConstantReference([0.0, 0.0]), critic, actor, dt=dt, **args)
    return plant, ctrl


def window_residual(plant, ctrl, dt: float, x0, t_end: float, t_skip: float = 0.0) -> float:
    """``sum |z_B| / sum (window reward)`` of (63) over a run of ``t_end`` s from the
    constant history ``x0 [1, n]`` with the controller as it is, the steps from
    ``t_skip`` on (each step once the window has filled)."""
    from ftadp_torch.sim import Simulator

    sim = Simulator(plant, dt, history=torch.as_tensor(x0), controller=ctrl)
    residual, reward = 0.0, 0.0
    for k in range(round(t_end / dt)):
        sim.step()
        if k >= round(t_skip / dt) and "z_B" in ctrl.last:
            slot = (ctrl.r_buf.count - 1) % (ctrl.window_steps + 1)
            reward += (ctrl.window_table[slot] @ ctrl.r_buf.values[..., 0]).item()
            residual += ctrl.last["z_B"].abs().item()
    return residual / reward


def noise(amplitude=1.0, decay=None, seed=0):
    return ProbingNoise(amplitude=amplitude, decay=decay, t_off=math.inf, seed=seed)


def zeros(n):
    return torch.zeros(1, n)


def assert_same_run(a, b, tol: float) -> None:
    """Two runs of the same (simulator, controller) agree to ``tol`` (absolute and
    relative): step counts, state, weights, history and controller buffers, the last
    input and ``controller.last``; compared on the CPU, so the runs may live on two
    devices."""
    ca, cb = a.controller, b.controller
    assert (a.n, a.buffer.count, ca.count, ca.r_buf.count) == (
        b.n,
        b.buffer.count,
        cb.count,
        cb.r_buf.count,
    )
    for x, y in (
        (a.x, b.x),
        (ca.critic.weight, cb.critic.weight),
        (ca.actor.weight, cb.actor.weight),
        (a.buffer.values, b.buffer.values),
        (a.buffer.rates, b.buffer.rates),
        (ca.psi_buf.values, cb.psi_buf.values),
        (ca.gamma_buf.values, cb.gamma_buf.values),
        (ca.r_buf.values, cb.r_buf.values),
        (a.u, b.u),
    ):
        torch.testing.assert_close(x.cpu(), y.cpu(), rtol=tol, atol=tol)
    assert set(ca.last) == set(cb.last)
    for key in ca.last:
        torch.testing.assert_close(ca.last[key].cpu(), cb.last[key].cpu(), rtol=tol, atol=tol)
    if getattr(ca, "u_buf", None) is not None:
        # the replay stack, its inputs' ring and its equations (their least-squares form
        # is one function of these, whose inverse amplifies rounding by up to 1/rcond:
        # its effect is in the weights above)
        assert (ca.u_buf.count, ca.rp_count) == (cb.u_buf.count, cb.rp_count)
        for x, y in (
            (ca.u_buf.values, cb.u_buf.values),
            (ca.rp_gamma, cb.rp_gamma),
            (ca.rp_u, cb.rp_u),
            (ca.rp_norm, cb.rp_norm),
            (ca.rp_phi, cb.rp_phi),
            (ca.rp_target, cb.rp_target),
        ):
            torch.testing.assert_close(x.cpu(), y.cpu(), rtol=tol, atol=tol)
        assert torch.equal(ca.rp_rank.cpu(), cb.rp_rank.cpu())
        assert torch.equal(ca.rp_spans.cpu(), cb.rp_spans.cpu())
