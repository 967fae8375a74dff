"""Builders shared by the tests."""

from __future__ import annotations

import math

import torch

from ftadp_torch.bases import PolynomialBasis
from ftadp_torch.bench import CFG
from ftadp_torch.controller import FTADPController, ProbingNoise
from ftadp_torch.networks import Actor, Critic
from ftadp_torch.systems import SinusoidReference, WheeledMobileRobot


def wmr_controller(batch=1, seed=0, delay=0.5, **kw):
    plant = WheeledMobileRobot(delay=delay)
    basis = PolynomialBasis(4, 2)
    inputs = ("z", "z_delayed")
    critic = Critic(basis, 2, inputs=inputs, batch_size=batch, seed=seed)
    actor = Actor(basis, 2, inputs=inputs, batch_size=batch, seed=seed + 10_000)
    args = dict(CFG)  # the benchmark's default controller settings
    args.update(kw)
    ctrl = FTADPController(
        WheeledMobileRobot(delay=delay), SinusoidReference(), critic, actor, **args
    )
    return plant, ctrl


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
